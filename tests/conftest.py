"""Shared test fixtures. Real-data fixtures come from ../shared/data and skip when it is absent."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path | None:
    env = os.environ.get("ALCPP_SHARED_DATA")
    for cand in ([Path(env)] if env else []) + [REPO.parent / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` (or $ALCPP_SHARED_DATA); skips the test when it is absent."""
    d = shared_data_dir()
    if d is None:
        pytest.skip("../shared/data is absent (set ALCPP_SHARED_DATA to the fixtures folder to run real-data tests)")
    return d


@pytest.fixture(autouse=True, scope="session")
def _quiet_threads():
    # Two cores, two xdist workers: one thread each keeps the suite from oversubscribing.
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    yield
