"""Small helpers shared by the sub-commands: usage errors, JSON output, closed pipes, paths."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

_closed_streams: set[int] = set()


class UsageError(Exception):
    """Bad arguments or unusable inputs named on the command line (exit status 2)."""


def existing_path(value: str) -> Path:
    p = Path(value)
    if not p.exists():
        raise UsageError(f"{value}: no such file or directory")
    return p


def output_closed(*streams) -> None:
    """After a BrokenPipeError: send whatever ``streams`` still get (default stdout) to /dev/null.

    The reader went away (``alcpp-data ... | head``); later writes and the
    interpreter's final flush then go nowhere instead of raising, and
    :func:`pipe_was_closed` tells ``main`` to exit with status 141.
    """
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for stream in streams or (sys.stdout,):
            _closed_streams.add(id(stream))
            try:
                os.dup2(devnull, stream.fileno())
            except (OSError, ValueError, AttributeError):  # no descriptor (a test's capture): nothing to redirect
                pass
    finally:
        os.close(devnull)


def pipe_was_closed(*, reset: bool = False) -> bool:
    """Whether a reader of this command's output closed its pipe (see :func:`output_closed`); ``reset`` forgets it."""
    closed = bool(_closed_streams)
    if reset:
        _closed_streams.clear()
    return closed


def emit_json(obj, target: str | None) -> None:
    """Write ``obj`` as JSON to ``target`` ('-' = stdout), atomically for files.

    A closed stdout (``--json - | head``) is not an error: the rest of the JSON is dropped quietly.
    """
    if target is None:
        return
    if target == "-":
        try:
            json.dump(obj, sys.stdout, indent=2, allow_nan=False)
            sys.stdout.write("\n")
            sys.stdout.flush()
        except BrokenPipeError:
            output_closed(sys.stdout)
        return
    from alcpp_data.io.markups import write_json_atomic

    write_json_atomic(target, obj)


def parse_vertebra_list(value: str | None) -> list[str] | None:
    """``"L1,L2"`` -> ``["L1", "L2"]`` (canonical names); None passes through."""
    if value is None:
        return None
    from alcpp_data.anatomy.vertebrae import normalise_name

    out = []
    for item in value.split(","):
        item = item.strip()
        if not item:
            continue
        name = normalise_name(item)
        if name is None:
            raise UsageError(f"{item!r} is not a vertebra name (C1-C7, T1-T13, L1-L6)")
        out.append(name)
    return out


def add_label_map(parser, help: str) -> None:
    """The ``--label-map`` option every command that reads vertebra masks takes: the numberings of
    :data:`alcpp_data.anatomy.vertebrae.LABEL_MAPS`, VerSe's by default. ``help`` says what it numbers."""
    from alcpp_data.anatomy.vertebrae import LABEL_MAPS

    parser.add_argument("--label-map", choices=list(LABEL_MAPS), default="verse", help=f"{help} (default verse)")
