"""The end of a build (or merge): per-scan records -> ``index.parquet`` and, last, ``manifest.json``."""

from __future__ import annotations

import platform
from pathlib import Path
from typing import Callable

import numpy as np

from alcpp_data import __version__
from alcpp_data.anatomy.vertebrae import sort_key
from alcpp_data.build.config import BuildConfig, assign_split, sop_digest
from alcpp_data.build.state import written_files
from alcpp_data.shards.format import FORMAT_VERSION
from alcpp_data.shards.index import write_index, write_manifest

__all__ = ["collect", "finalize"]

_SPLITS = ("train", "val", "test")


def _versions() -> dict:
    import nibabel
    import pyarrow
    import scipy

    return {
        "alcpp_data": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "nibabel": nibabel.__version__,
        "pyarrow": pyarrow.__version__,
        "numba": _dist_version("numba"),  # compiles the resampling loops that write every sample
    }


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def collect(records: list[dict], cfg: BuildConfig) -> tuple[list, list, list, dict, list]:
    """(index rows with their split, in index order; skips; notes; files; findings) of records sorted by scan."""
    rows, skipped, notes, files, findings = [], [], [], {}, []
    for r in records:
        for row in r["rows"]:
            row = dict(row)
            row["split"] = assign_split(row["subject"], cfg.seed, cfg.split)
            rows.append(row)
        skipped.extend(r["skipped"])
        notes.extend(r["notes"])
        findings.extend(r.get("findings", []))
        files.update(r["files"])
    rows.sort(key=lambda row: (row["scan_id"], sort_key(row["vertebra_label"])))
    return rows, skipped, notes, files, findings


def _delete_orphans(out: Path, keep: set[str], records: list[dict]) -> list[str]:
    """Remove each file in ``shards/`` that no record names now but the build wrote earlier (a scan since
    changed, skipped or gone); return the names of the files there that the build never wrote (left alone)."""
    shard_dir = out / "shards"
    foreign = []
    if shard_dir.is_dir():
        ours = written_files(out, records)
        for p in sorted(shard_dir.iterdir()):
            rel = f"shards/{p.name}"
            if rel in keep or p.name.startswith("."):
                continue
            if rel in ours and p.is_file() and not p.is_symlink():
                p.unlink()
            else:
                foreign.append(rel)
    return foreign


def _counts(records: list[dict], rows: list[dict], skipped: list) -> dict:
    return {
        "scans": len(records),
        "scans_with_samples": sum(1 for r in records if r["rows"]),
        "samples": len(rows),
        "labelled_samples": sum(1 for r in rows if r["has_landmarks"]),
        "samples_per_split": {s: sum(1 for r in rows if r["split"] == s) for s in _SPLITS},
        "subjects_per_split": {s: len({r["subject"] for r in rows if r["split"] == s}) for s in _SPLITS},
        "skipped": len(skipped),
    }


def finalize(
    out: Path,
    records: list[dict],
    cfg: BuildConfig,
    *,
    source_root: Path | str,
    discovery_id: str,
    problems: list[tuple[str, str]],
    part: tuple[int, int] | None,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Write ``index.parquet`` and, last, ``manifest.json`` from per-scan records; delete the orphan shards
    the build wrote (files it did not write are logged and left).

    Used by the build and by :func:`alcpp_data.build.merge.merge_parts`, so a merged dataset has the
    same bytes as a single-machine build.
    """
    out = Path(out)
    records = sorted(records, key=lambda r: r["scan_id"])
    rows, skipped, notes, files, findings = collect(records, cfg)
    foreign = _delete_orphans(out, set(files), records)
    if foreign and log is not None:
        log(f"{out / 'shards'}: {len(foreign)} file(s) this build did not write, left in place "
            f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); verify reports them")
    index_digest, index_bytes = write_index(out / "index.parquet", rows)
    files = dict(sorted(files.items()))
    files["index.parquet"] = {"sha256": index_digest, "bytes": index_bytes}
    manifest = {
        "format": "alcpp-data",
        "format_version": FORMAT_VERSION,
        "config_hash": cfg.digest(),
        "config": cfg.to_dict(),
        "sop_digest": sop_digest(),
        "versions": _versions(),
        "source": {"root": str(source_root), "scans_found_id": discovery_id},
        "part": None if part is None else {"index": part[0], "count": part[1]},
        "counts": _counts(records, rows, skipped),
        "scans": [r["scan_id"] for r in records],
        "files": files,
        "skipped": skipped,
        "problems": [{"file": p, "reason": r} for p, r in sorted(problems)],
        "notes": notes,
        "findings": findings,
    }
    write_manifest(out, manifest)
    return manifest
