"""The SOP distances of every vertebra against the SOP's per-level bounds, and their plot.

The columns are those of ``[levels]`` in ``sop/landmarks.toml`` (read through
:func:`alcpp_data.labels.sop.load_sop`): ``A-B`` the body's depth, ``B-G`` half its posterior height,
``C-F`` the interpedicular distance, ``pedicle`` C-D (left) and F-E (right), and ``next-B`` from B of a
level to B of the next caudal level of the same scan (only when no level lies between them; the
transitional T13 and L6 may be absent). Distances are Euclidean, in mm, from RAS mm points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from alcpp_data.anatomy.landmarks import LETTERS
from alcpp_data.anatomy.vertebrae import sort_key
from alcpp_data.labels.geometry_rules import DISTANCE_PAIRS
from alcpp_data.labels.sop import Sop

__all__ = ["COLUMNS", "PAIRS", "Measure", "vertebra_measures", "next_b_measures", "measure_all", "plot_distances",
           "level_summary"]

#: Columns in the order the report shows them (the issue's order).
COLUMNS: tuple[str, ...] = ("A-B", "C-F", "B-G", "pedicle", "next-B")
#: The landmark pairs of each within-vertebra column, in the report's order (the SOP's, from its rules).
PAIRS: dict[str, tuple[tuple[str, str], ...]] = {c: DISTANCE_PAIRS[c] for c in COLUMNS if c in DISTANCE_PAIRS}
_TRANSITIONAL = ("T13", "L6")


@dataclass(frozen=True)
class Measure:
    """One distance of one vertebra: ``item`` (a sample id or a tree entry id), its ``level``, the ``column``,
    the ``pair`` measured ("C-D", "B(L3)-B(L4)"), ``value`` mm and the SOP's ``bounds`` (None: the SOP gives none)."""

    item: str
    level: str
    column: str
    pair: str
    value: float
    bounds: tuple[float, float] | None

    @property
    def outside(self) -> bool:
        return self.bounds is not None and not (self.bounds[0] <= self.value <= self.bounds[1])

    def to_dict(self) -> dict:
        return {"item": self.item, "level": self.level, "column": self.column, "pair": self.pair,
                "value": round(self.value, 2), "min": None if self.bounds is None else self.bounds[0],
                "max": None if self.bounds is None else self.bounds[1], "outside": self.outside}


def _point(points_ras_mm: np.ndarray, letter: str) -> np.ndarray | None:
    p = points_ras_mm[LETTERS.index(letter)]
    return p if np.all(np.isfinite(p)) else None


def vertebra_measures(item: str, level: str, points_ras_mm: np.ndarray, sop: Sop) -> list[Measure]:
    """The within-vertebra distances (A-B, C-F, B-G, pedicle) of one vertebra's (7, 3) RAS mm points;
    a pair with a missing (NaN) point is left out."""
    pts = np.asarray(points_ras_mm, dtype=np.float64).reshape(7, 3)
    out = []
    for column, pairs in PAIRS.items():
        for p, q in pairs:
            a, b = _point(pts, p), _point(pts, q)
            if a is None or b is None:
                continue
            out.append(Measure(item, level, column, f"{p}-{q}", float(np.linalg.norm(a - b)), sop.bounds(level, column)))
    return out


def _next_level(sop: Sop, level: str, present: set[str]) -> str | None:
    """The next caudal level of ``present`` when only absent transitional levels lie between, else None."""
    order = list(sop.levels)
    if level not in order:
        return None
    for name in order[order.index(level) + 1:]:
        if name in present:
            return name
        if name not in _TRANSITIONAL:
            return None
    return None


def next_b_measures(scan: Mapping[str, tuple[str, np.ndarray]], sop: Sop) -> list[Measure]:
    """``next-B`` of one scan: ``scan`` maps level -> (item id, (7, 3) RAS mm points); the measure belongs
    to the upper level and is compared with its ``next-B`` bounds."""
    present = {lv for lv, (_, pts) in scan.items() if _point(np.asarray(pts).reshape(7, 3), "B") is not None}
    out = []
    for level in sorted(present, key=sort_key):
        nxt = _next_level(sop, level, present)
        if nxt is None:
            continue
        item, pts = scan[level]
        b_up = _point(np.asarray(pts).reshape(7, 3), "B")
        b_low = _point(np.asarray(scan[nxt][1]).reshape(7, 3), "B")
        out.append(Measure(item, level, "next-B", f"B({level})-B({nxt})", float(np.linalg.norm(b_up - b_low)),
                           sop.bounds(level, "next-B")))
    return out


def measure_all(entries: Iterable[tuple[str, str, str, np.ndarray]], sop: Sop) -> list[Measure]:
    """Every distance of ``entries`` = (item id, scan id, level, (7, 3) RAS mm points), levels the SOP
    defines only; next-B within each scan."""
    out: list[Measure] = []
    scans: dict[str, dict[str, tuple[str, np.ndarray]]] = {}
    for item, scan, level, pts in entries:
        if level not in sop.levels or pts is None:
            continue
        out.extend(vertebra_measures(item, level, pts, sop))
        scans.setdefault(scan, {})[level] = (item, pts)
    for scan in scans.values():
        out.extend(next_b_measures(scan, sop))
    return out


def level_summary(measures: list[Measure]) -> list[dict]:
    """Per (column, level): count, min, median, max, the SOP's bounds and how many lie outside them."""
    groups: dict[tuple[str, str], list[Measure]] = {}
    for m in measures:
        groups.setdefault((m.column, m.level), []).append(m)
    rows = []
    for column in COLUMNS:
        for level in sorted({lv for c, lv in groups if c == column}, key=sort_key):
            ms = groups[(column, level)]
            v = np.array([m.value for m in ms])
            b = ms[0].bounds
            rows.append({"column": column, "level": level, "n": len(ms), "min": round(float(v.min()), 1),
                         "median": round(float(np.median(v)), 1), "max": round(float(v.max()), 1),
                         "lo": None if b is None else b[0], "hi": None if b is None else b[1],
                         "outside": sum(m.outside for m in ms)})
    return rows


def plot_distances(measures: list[Measure], sop: Sop, png_path: str | Path) -> Path | None:
    """One panel per column: each vertebra's distance (dots; red outside the bounds) per level, the SOP's
    bounds as a grey band. Returns the PNG path, or None when there is nothing to plot."""
    if not measures:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from alcpp_data.qc.draw import save_figure

    levels = sorted({m.level for m in measures}, key=sort_key)
    x_of = {lv: i for i, lv in enumerate(levels)}
    rng = np.random.default_rng(0)
    columns = [c for c in COLUMNS if any(m.column == c for m in measures)]
    width = max(6.5, 0.42 * len(levels) + 2.5)
    fig, axes = plt.subplots(len(columns), 1, figsize=(width, 1.9 * len(columns) + 0.6), squeeze=False, dpi=90)
    for ax, column in zip(axes[:, 0], columns):
        _panel(ax, [m for m in measures if m.column == column], levels, x_of, sop, column, rng)
    axes[-1, 0].set_xticks(range(len(levels)))
    axes[-1, 0].set_xticklabels(levels, fontsize=8)
    fig.suptitle("SOP distances per level (mm): grey = the SOP's bounds, red = outside them", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return save_figure(fig, png_path, dpi=90)


def _panel(ax, ms: list[Measure], levels: list[str], x_of: dict, sop: Sop, column: str, rng) -> None:
    for lv in levels:
        b = sop.bounds(lv, column)
        if b is not None:
            ax.fill_between([x_of[lv] - 0.38, x_of[lv] + 0.38], b[0], b[1], color="0.85", lw=0)
    xs = np.array([x_of[m.level] for m in ms], dtype=np.float64) + rng.uniform(-0.25, 0.25, len(ms))
    vs = np.array([m.value for m in ms])
    out = np.array([m.outside for m in ms], dtype=bool)
    ax.scatter(xs[~out], vs[~out], s=9, color="tab:blue", alpha=0.7, lw=0)
    if out.any():
        ax.scatter(xs[out], vs[out], s=16, color="tab:red", lw=0)
    n_out = int(out.sum())
    ax.set_ylabel(f"{column}\n(mm)", fontsize=8)
    ax.set_xlim(-0.6, len(levels) - 0.4)
    ax.set_xticks(range(len(levels)))
    ax.set_xticklabels([])
    ax.tick_params(labelsize=7)
    ax.grid(axis="y", color="0.92", lw=0.6)
    note = f"{len(ms)} measured, {n_out} outside"
    ax.text(0.995, 0.96, note, transform=ax.transAxes, ha="right", va="top", fontsize=7,
            color="tab:red" if n_out else "0.3")
