"""Write-then-rename: the one rule every file the toolkit writes follows.

A file is written under a hidden temporary sibling name (``.<name>.tmp-<pid><suffix>``) and renamed
onto its real name only when complete, so readers never see half a file; a failed write removes
its temporary. The build's clean-up of interrupted runs recognises that name pattern.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["TEMP_MARK", "temp_path", "replacing"]

#: Every temporary name holds this mark (the build removes stale ones).
TEMP_MARK = ".tmp-"


def temp_path(path: str | os.PathLike, suffix: str = "") -> Path:
    """The temporary sibling of ``path``; ``suffix`` keeps an extension a writer needs (``.nii.gz``)."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}{suffix}")


@contextmanager
def replacing(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path``, on any error it is removed.

    >>> import tempfile
    >>> target = Path(tempfile.mkdtemp()) / "x.txt"
    >>> with replacing(target) as tmp:
    ...     _ = tmp.write_text("done")
    >>> target.read_text(), sorted(p.name for p in target.parent.iterdir())
    ('done', ['x.txt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
