"""Shard files: the bytes are np.save's, the checksum is the file's, quantisation is round(x * 65535)."""

from __future__ import annotations

import hashlib
import io

import numpy as np
import pytest

from alcpp_data.shards.format import dequantize, npy_header, quantize, sha256_file, write_npy_atomic


@pytest.mark.parametrize(
    "array",
    [
        np.arange(2 * 3 * 4 * 5, dtype=np.uint16).reshape(2, 3, 4, 5),
        np.asfortranarray(np.arange(60, dtype=np.float32).reshape(3, 4, 5)),  # written in C order
        np.arange(120, dtype=np.float64).reshape(2, 3, 4, 5)[:, ::2],  # a non-contiguous view
        np.zeros((0, 7, 3), dtype=np.float32),
        np.array(3.5, dtype=">f8"),  # big-endian 0-d
    ],
    ids=["uint16", "fortran", "strided", "empty", "big-endian-0d"],
)
def test_written_bytes_are_np_save_and_checksum_is_the_files(tmp_path, array):
    path = tmp_path / "s.npy"
    digest, size = write_npy_atomic(path, array)
    ref = io.BytesIO()
    np.save(ref, np.require(array, requirements="C"), allow_pickle=False)
    assert path.read_bytes() == ref.getvalue()
    assert size == path.stat().st_size
    assert digest == sha256_file(path) == hashlib.sha256(ref.getvalue()).hexdigest()
    back = np.load(path)
    assert back.dtype == array.dtype and np.array_equal(back, array)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_header_is_npy_format_with_aligned_data():
    h = npy_header(np.zeros((7, 72, 128, 128), np.uint16))
    assert h.startswith(b"\x93NUMPY\x01\x00") and len(h) % 64 == 0


def test_object_arrays_are_refused(tmp_path):
    with pytest.raises(TypeError, match="object"):
        write_npy_atomic(tmp_path / "o.npy", np.array([{"a": 1}], dtype=object))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_quantize_is_round_of_scaled_clipped_values(dtype):
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.2, 1.2, size=10_000).astype(dtype)
    x[:4] = [0.0, 1.0, 0.5 / 65535, 1.5 / 65535]  # ends and ties
    q = quantize(x)
    assert q.dtype == np.uint16
    expect = np.rint(np.clip(x.astype(np.float64), 0, 1) * 65535)
    assert np.abs(q.astype(np.float64) - expect).max() <= 1  # float32 rounding may move a tie by one step
    inside = (x >= 0) & (x <= 1)
    assert np.abs(dequantize(q)[inside] - x[inside]).max() <= 0.5 / 65535 + 1e-7
    assert x.min() < 0 and q.min() == 0 and q.max() == 65535


def test_row_writer_writes_what_write_npy_atomic_writes(tmp_path):
    """Rows put in any order, from threads, give the same file and sha256 as writing the array whole."""
    from concurrent.futures import ThreadPoolExecutor

    from alcpp_data.shards.format import RowWriter, sha256_file, write_npy_atomic

    rng = np.random.default_rng(0)
    array = rng.integers(0, 65535, size=(6, 5, 7, 3), dtype=np.uint16)
    expected = write_npy_atomic(tmp_path / "whole.npy", array)
    target = np.zeros_like(array)
    w = RowWriter(tmp_path / "rows.npy", target)
    assert not (tmp_path / "rows.npy").exists()

    def fill(i):
        target[i] = array[i]
        w.put(i)

    with ThreadPoolExecutor(2) as pool:
        list(pool.map(fill, [4, 1, 5, 0, 3, 2]))
    assert w.commit() == expected
    assert (tmp_path / "rows.npy").read_bytes() == (tmp_path / "whole.npy").read_bytes()
    assert sha256_file(tmp_path / "rows.npy") == expected[0]
    assert np.array_equal(np.load(tmp_path / "rows.npy"), array)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rows.npy", "whole.npy"]


def test_row_writer_abort_leaves_nothing(tmp_path):
    from alcpp_data.shards.format import RowWriter

    array = np.arange(4 * 3 * 2, dtype=np.uint16).reshape(4, 3, 2)
    (tmp_path / "t.npy").write_bytes(b"an earlier shard")
    w2 = RowWriter(tmp_path / "t.npy", array)
    w2.put(0)
    w2.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npy"]
    assert (tmp_path / "t.npy").read_bytes() == b"an earlier shard"  # the real name is never touched


def test_row_writer_a_failed_write_surfaces_at_commit_and_leaves_nothing(tmp_path, monkeypatch):
    import os

    from alcpp_data.shards.format import RowWriter

    array = np.ones((3, 4, 4), np.uint16)
    w = RowWriter(tmp_path / "s.npy", array)
    real = os.pwrite

    def full(fd, data, offset):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "pwrite", full)
    w.put(1)
    monkeypatch.setattr(os, "pwrite", real)
    w.put(0)
    w.put(2)
    with pytest.raises(OSError, match="No space"):
        w.commit()
    assert list(tmp_path.iterdir()) == []
