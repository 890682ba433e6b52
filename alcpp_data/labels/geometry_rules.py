"""The geometry rules: one vertebra's points in its check frame, and neighbouring vertebrae's B points.

Per vertebra (:func:`geometry_rules`): ``degenerate-frame``, ``left-right``,
``anterior-posterior``, ``superior-inferior``, ``implausible-distance`` and
``asymmetric``; between vertebrae (:func:`neighbour_rules`): ``vertebra-order``
and ``vertebra-spacing``. Every threshold is the SOP's.
"""

from __future__ import annotations

import math

import numpy as np

from alcpp_data.anatomy.landmarks import NAMES
from alcpp_data.anatomy.vertebrae import sort_key
from alcpp_data.labels.findings import Emitter, bound_range, mm_text
from alcpp_data.labels.frame import (
    ANTERIOR_WORLD,
    EXPECTED_SIDE,
    LEFT_WORLD,
    SUPERIOR_WORLD,
    CheckFrame,
    VertebraPoints,
    check_frame,
)
from alcpp_data.labels.sop import Sop

__all__ = ["DISTANCE_PAIRS", "geometry_rules", "neighbour_rules"]

_PARTNER = {"C": "F", "F": "C", "D": "E", "E": "D"}
_TRANSITIONAL = ("T13", "L6")


def _side_word(lateral: float) -> str:
    return "left" if lateral > 0 else "right"


def geometry_rules(v: VertebraPoints, emit: Emitter, sop: Sop) -> None:
    name = v.name
    frame: CheckFrame | None = None
    # degenerate-frame, part 1: the check frame from A, B, G.
    if v.has("A", "B"):
        ab = float(np.linalg.norm(v.p("A") - v.p("B")))
        min_ab = sop.param("degenerate-frame", "min_ab_mm", name)
        if ab < min_ab:
            emit(
                "degenerate-frame",
                f"A and B are {ab:.2f} mm apart (at least {min_ab:g} mm): A lies on B, so the vertebra has no "
                "antero-posterior axis",
                vertebra=name,
                landmark="A,B",
                value=ab,
                bound=bound_range(min_ab, None),
                unit="mm",
                position=v.p("B"),
            )
            v.blamed.update("AB")
        elif v.has("G"):
            frame = _frame_checks(v, emit, sop, ab)
    if frame is not None:
        _left_right(v, frame, emit, sop)
    _planner_frame(v, emit, sop)
    flipped = False
    if v.usable("A", "B"):
        flipped = not _anterior_a(v, emit, sop)
    if frame is not None and not flipped:
        _pedicles_behind_b(v, frame, emit, sop)
        _superior_inferior(v, frame, emit, sop)
    _distances(v, emit, sop)
    if frame is not None and not flipped:
        _asymmetric(v, frame, emit, sop)


def _frame_checks(v: VertebraPoints, emit: Emitter, sop: Sop, ab: float) -> CheckFrame | None:
    name = v.name
    a_pt, b_pt, g_pt = v.p("A"), v.p("B"), v.p("G")
    axis = (a_pt - b_pt) / ab
    g_rel = g_pt - b_pt
    g_off = float(np.linalg.norm(g_rel - (g_rel @ axis) * axis))
    min_g = sop.param("degenerate-frame", "min_g_offset_mm", name)
    if g_off < min_g:
        emit(
            "degenerate-frame",
            f"G is {g_off:.1f} mm from the line through A and B (at least {min_g:g} mm): A, B and G are nearly "
            "collinear, so they give no midsagittal plane",
            vertebra=name,
            landmark="A,B,G",
            value=g_off,
            bound=bound_range(min_g, None),
            unit="mm",
            position=g_pt,
        )
        v.blamed.add("G")
        return None
    frame = check_frame(v.table)
    if frame is None:  # pragma: no cover - excluded by the two tests above
        return None
    tilt = math.degrees(math.acos(min(1.0, abs(float(frame.l @ LEFT_WORLD)))))
    max_tilt = sop.param("degenerate-frame", "max_tilt_deg", name)
    if tilt > max_tilt:
        emit(
            "degenerate-frame",
            f"the plane through A, B and G is tilted {tilt:.0f} deg from the patient's sagittal plane (at most "
            f"{max_tilt:g} deg): one of them is off the midline, so left and right cannot be told",
            vertebra=name,
            landmark="A,B,G",
            value=tilt,
            bound=bound_range(None, max_tilt),
            unit="deg",
            position=b_pt,
        )
        return None
    return frame


def _left_right(v: VertebraPoints, frame: CheckFrame, emit: Emitter, sop: Sop) -> None:
    min_off = sop.param("left-right", "min_offset_mm", v.name)
    lat = {c: frame.lateral(v.p(c)) for c in "CDEF" if v.usable(c)}
    wrong = {c for c, x in lat.items() if x * EXPECTED_SIDE[c] < 0}
    if wrong >= set("CDEF"):
        each = ", ".join(f"{c} {mm_text(lat[c])} {_side_word(lat[c])}" for c in "CDEF")
        emit(
            "left-right",
            f"C, D, E and F are all on the wrong side of the midline ({each}): the left and right letters are "
            "swapped (C<->F, D<->E) or the points are mirrored",
            vertebra=v.name,
            landmark="C,D,E,F",
            value=max(lat[c] * EXPECTED_SIDE[c] for c in "CDEF"),
            bound=bound_range(min_off, None),
            unit="mm",
            hint=f"swap the letters {v.name_of('C')}<->{v.name_of('F')} and {v.name_of('D')}<->{v.name_of('E')}",
            position=np.mean([v.p(c) for c in "CDEF"], axis=0),
        )
        v.blamed.update("CDEF")
        return
    for c in "CDEF":
        if c not in lat:
            continue
        x = lat[c]
        toward = x * EXPECTED_SIDE[c]
        if toward >= min_off:
            continue
        want = "left" if EXPECTED_SIDE[c] > 0 else "right"
        if toward < 0:
            msg = f"{c} is {mm_text(x)} on the patient's {_side_word(x)} of the midline; it belongs on the {want}"
            if _PARTNER[c] in wrong:
                msg += f": {c} and {_PARTNER[c]} look swapped"
                hint = f"swap the labels {v.name_of(c)} and {v.name_of(_PARTNER[c])}"
            else:
                hint = f"move {v.name_of(c)} onto the patient's {want} pedicle ({NAMES[c]})"
        else:
            msg = (
                f"{c} is only {mm_text(x)} {_side_word(x) if x != 0 else 'off'} of the midline (at least {min_off:g} mm to "
                f"the patient's {want} expected): it should sit on the {want} pedicle, clear of the midline"
            )
            hint = f"move {v.name_of(c)} onto the {NAMES[c]}"
        emit(
            "left-right",
            msg,
            vertebra=v.name,
            landmark=c,
            value=toward,
            bound=bound_range(min_off, None),
            unit="mm",
            hint=hint,
            **v.ref(c),
            position=v.p(c),
        )
        v.blamed.add(c)


def _planner_frame(v: VertebraPoints, emit: Emitter, sop: Sop) -> None:
    """degenerate-frame, part 2: the planner's y axis I'H' (skipped where left-right already blamed a point)."""
    if not v.usable(*"ABCDEF"):
        return
    a_pt, b_pt = v.p("A"), v.p("B")
    z = b_pt - a_pt
    z = z / np.linalg.norm(z)

    def proj(p):
        return p - ((p - b_pt) @ z) * z

    h = 0.5 * (proj(v.p("C")) + proj(v.p("D")))
    i = 0.5 * (proj(v.p("E")) + proj(v.p("F")))
    width = float(np.linalg.norm(h - i))
    min_ih = sop.param("degenerate-frame", "min_ih_mm", v.name)
    if width < min_ih:
        emit(
            "degenerate-frame",
            f"H' (mid C'D') and I' (mid E'F') are {width:.2f} mm apart (at least {min_ih:g} mm): seen along AB the "
            "two pedicles' midpoints coincide, so the planner has no left-right axis",
            vertebra=v.name,
            landmark="C,D,E,F",
            value=width,
            bound=bound_range(min_ih, None),
            unit="mm",
            position=0.5 * (h + i),
        )
        v.blamed.update("CDEF")


def _anterior_a(v: VertebraPoints, emit: Emitter, sop: Sop) -> bool:
    """anterior-posterior for A; False when A is not convincingly in front of B (the frame is then unusable)."""
    min_depth = sop.param("anterior-posterior", "a_min_depth_mm", v.name)
    depth = float((v.p("A") - v.p("B")) @ ANTERIOR_WORLD)
    if depth >= min_depth:
        return True
    if depth < 0:
        msg = f"A is {mm_text(depth)} posterior of B (A at least {min_depth:g} mm in front of B expected): A and B look swapped"
        hint = f"swap the labels {v.name_of('A')} and {v.name_of('B')} (A: front of the body, B: back)"
        v.blamed.update("AB")
    else:
        msg = f"A is only {mm_text(depth)} in front of B (at least {min_depth:g} mm at {v.name}): A belongs on the front of the body"
        hint = f"move {v.name_of('A')} to the anterior edge of the body, on B's axial slice"
        v.blamed.add("A")
    emit(
        "anterior-posterior",
        msg + "; the height and pedicle-depth checks are skipped for this vertebra until it is fixed",
        vertebra=v.name,
        landmark="A",
        value=depth,
        bound=bound_range(min_depth, None),
        unit="mm",
        hint=hint,
        **v.ref("A"),
        position=v.p("A"),
    )
    return False


def _pedicles_behind_b(v: VertebraPoints, frame: CheckFrame, emit: Emitter, sop: Sop) -> None:
    max_ant = sop.param("anterior-posterior", "pedicle_max_anterior_mm", v.name)
    max_post = sop.param("anterior-posterior", "pedicle_max_posterior_mm", v.name)
    for c in "CDEF":
        if not v.usable(c):
            continue
        depth = frame.depth(v.p(c))
        if -max_post <= depth <= max_ant:
            continue
        if depth > max_ant:
            msg = (
                f"{c} is {mm_text(depth)} in front of B, inside the vertebral body (at most {max_ant:g} mm): the "
                "pedicles lie behind the body"
            )
        else:
            msg = f"{c} is {mm_text(depth)} behind B (at most {max_post:g} mm at {v.name}): that is past the pedicle, on the lamina or beyond"
        emit(
            "anterior-posterior",
            msg,
            vertebra=v.name,
            landmark=c,
            value=depth,
            bound=bound_range(-max_post, max_ant),
            unit="mm",
            hint=f"move {v.name_of(c)} onto the {NAMES[c]}",
            **v.ref(c),
            position=v.p(c),
        )
        v.blamed.add(c)


def _superior_inferior(v: VertebraPoints, frame: CheckFrame, emit: Emitter, sop: Sop) -> None:
    name = v.name
    g_min = sop.param("superior-inferior", "g_min_below_b_mm", name)
    if v.usable("G"):
        hg = frame.height(v.p("G"))
        if hg > -g_min:
            where = f"{mm_text(hg)} above B" if hg > 0 else f"only {mm_text(hg)} below B"
            emit(
                "superior-inferior",
                f"G is {where} (at least {g_min:g} mm below B expected): G belongs on the lower endplate",
                vertebra=name,
                landmark="G",
                value=hg,
                bound=bound_range(None, -g_min),
                unit="mm",
                hint=f"move {v.name_of('G')} to the posterior corner of the LOWER endplate (not the upper one)",
                **v.ref("G"),
                position=v.p("G"),
            )
            v.blamed.add("G")
    drop = sop.param("superior-inferior", "pedicle_min_drop_mm", name)
    for low, mid in (("D", "C"), ("E", "F")):
        if not v.usable(low, mid):
            continue
        dh = frame.height(v.p(low)) - frame.height(v.p(mid))
        if dh > -drop:
            where = f"{mm_text(dh)} above" if dh > 0 else f"only {mm_text(dh)} below"
            emit(
                "superior-inferior",
                f"{low} (lower edge of the pedicle) is {where} {mid} (its mid-height medial point; at least "
                f"{drop:g} mm below expected)",
                vertebra=name,
                landmark=low,
                value=dh,
                bound=bound_range(None, -drop),
                unit="mm",
                hint=f"move {v.name_of(low)} to the pedicle's LOWER edge on its mid-sagittal slice; {mid} stays half-way up",
                **v.ref(low),
                position=v.p(low),
            )
            v.blamed.add(low)
    g_ped = sop.param("superior-inferior", "g_min_below_pedicle_mm", name)
    if v.usable("G"):
        for low in "DE":
            if not v.usable(low) or "G" in v.blamed:
                continue
            dh = frame.height(v.p("G")) - frame.height(v.p(low))
            if dh > -g_ped:
                where = f"{mm_text(dh)} above" if dh > 0 else f"only {mm_text(dh)} below"
                emit(
                    "superior-inferior",
                    f"G is {where} {low} (the pedicle's lower edge; at least {g_ped:g} mm below expected): the lower "
                    "endplate lies below the pedicles, and plane 3 needs room between them",
                    vertebra=name,
                    landmark="G",
                    value=dh,
                    bound=bound_range(None, -g_ped),
                    unit="mm",
                    hint=f"check {v.name_of('G')} (lower endplate) and {v.name_of(low)} (pedicle's lower edge)",
                    **v.ref("G"),
                    position=v.p("G"),
                )
                v.blamed.add("G")


#: The SOP's per-level distance columns (``[levels]`` of sop/landmarks.toml) and the landmark pairs each
#: one measures; the report plots the same distances.
DISTANCE_PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    "A-B": (("A", "B"),),
    "B-G": (("B", "G"),),
    "C-F": (("C", "F"),),
    "pedicle": (("C", "D"), ("F", "E")),
}
_PAIRS = tuple((p, q, column) for column, pairs in DISTANCE_PAIRS.items() for p, q in pairs)
_PAIR_WORDS = {
    "A-B": "the body's antero-posterior depth",
    "B-G": "about half the body's posterior height",
    "C-F": "the interpedicular distance",
    "pedicle": "the span within one pedicle",
}


def _distances(v: VertebraPoints, emit: Emitter, sop: Sop) -> None:
    for p, q, column in _PAIRS:
        if not v.usable(p, q):
            continue
        lo, hi = sop.bounds(v.name, column)  # type: ignore[misc]
        d = float(np.linalg.norm(v.p(p) - v.p(q)))
        if lo <= d <= hi:
            continue
        side = "below" if d < lo else "above"
        msg = f"|{p}-{q}| = {d:.1f} mm is {side} the {v.name} range {lo:g}-{hi:g} mm ({_PAIR_WORDS[column]})"
        if d < 1.0:
            msg += f": {p} and {q} sit on one spot, one of them was placed twice"
        emit(
            "implausible-distance",
            msg,
            vertebra=v.name,
            landmark=f"{p}-{q}",
            value=d,
            bound=bound_range(lo, hi),
            unit="mm",
            hint=f"check the vertebra's name, then re-place {v.name_of(p)} and {v.name_of(q)}",
            position=0.5 * (v.p(p) + v.p(q)),
        )


def _asymmetric(v: VertebraPoints, frame: CheckFrame, emit: Emitter, sop: Sop) -> None:
    max_lat = sop.param("asymmetric", "max_lateral_difference_mm", v.name)
    max_h = sop.param("asymmetric", "max_height_difference_mm", v.name)
    for left, right in (("C", "F"), ("D", "E")):
        if not v.usable(left, right):
            continue
        pl, pr = v.p(left), v.p(right)
        ll, lr = frame.lateral(pl), frame.lateral(pr)
        diff = abs(ll) - abs(lr)
        if abs(diff) > max_lat:
            far, near = (left, right) if diff > 0 else (right, left)
            emit(
                "asymmetric",
                f"{left} is {mm_text(ll)} left of the midline but {right} {mm_text(lr)} right of it (difference "
                f"{abs(diff):.1f} mm, at most {max_lat:g}): {far} sits further out than {near}",
                vertebra=v.name,
                landmark=f"{left},{right}",
                value=abs(diff),
                bound=bound_range(None, max_lat),
                unit="mm",
                position=v.p(far),
            )
        dh = frame.height(pl) - frame.height(pr)
        if abs(dh) > max_h:
            hi_, lo_ = (left, right) if dh > 0 else (right, left)
            emit(
                "asymmetric",
                f"{hi_} is {abs(dh):.1f} mm higher than {lo_} (at most {max_h:g} mm): both should be on the same kind "
                "of slice of their pedicle",
                vertebra=v.name,
                landmark=f"{left},{right}",
                value=abs(dh),
                bound=bound_range(None, max_h),
                unit="mm",
                position=v.p(hi_),
            )


# ----------------------------------------------------------------------------- neighbours


def _levels_between(sop: Sop, upper: str, lower: str, present: set[str]) -> list[str]:
    """Levels from ``upper`` (included) to ``lower`` (excluded) whose next-B spacings add up to upper->lower."""
    order = [n for n in sop.levels if sort_key(upper) <= sort_key(n) < sort_key(lower)]
    return [n for n in order if n not in _TRANSITIONAL or n in present or n == upper]


def neighbour_rules(verts: dict[str, VertebraPoints], emit: Emitter, sop: Sop) -> None:
    names = [n for n in sorted(verts, key=sort_key) if verts[n].usable("B")]
    pairs = list(zip(names, names[1:]))
    suspects: set[str] = set()
    for upper, lower in pairs:
        bu, bl = verts[upper].p("B"), verts[lower].p("B")
        drop = float((bu - bl) @ SUPERIOR_WORLD)
        min_drop = sop.param("vertebra-order", "min_drop_mm", lower)
        if drop >= min_drop:
            continue
        if drop < 0:
            msg = f"B of {lower} lies {mm_text(drop)} above B of {upper}; {lower} must be below {upper}"
        else:
            msg = f"B of {lower} is only {mm_text(drop)} below B of {upper} (at least {min_drop:g} mm expected)"
        emit(
            "vertebra-order",
            msg,
            vertebra=lower,
            landmark="B",
            value=drop,
            bound=bound_range(min_drop, None),
            unit="mm",
            hint=f"check the names {upper} and {lower} (swapped?), counting the levels from a known one",
            position=bl,
        )
        suspects.update((upper, lower))
    for upper, lower in pairs:  # spacing only between vertebrae whose order is right
        if upper in suspects or lower in suspects:
            continue
        chain = _levels_between(sop, upper, lower, set(verts))
        spans = [sop.bounds(n, "next-B") for n in chain]
        if not chain or any(s is None for s in spans):
            continue
        lo = sum(s[0] for s in spans)  # type: ignore[index]
        hi = sum(s[1] for s in spans)  # type: ignore[index]
        bu, bl = verts[upper].p("B"), verts[lower].p("B")
        dist = float(np.linalg.norm(bu - bl))
        if lo <= dist <= hi:
            continue
        steps = len(chain)
        what = "next to each other" if steps == 1 else f"{steps} levels apart"
        emit(
            "vertebra-spacing",
            f"B of {upper} and B of {lower} are {dist:.1f} mm apart; {what} they are expected {lo:g}-{hi:g} mm apart",
            vertebra=lower,
            landmark="B",
            value=dist,
            bound=bound_range(lo, hi),
            unit="mm",
            position=bl,
        )
