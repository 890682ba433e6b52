"""The dataset format: what a dataset folder holds, shard files (quantised, written atomically), checksums.

A dataset folder holds::

    manifest.json          format_version, config, config hash, versions, counts, sha256 of every file, skips
    index.parquet          one row per sample (see INDEX_COLUMNS; described in its own schema metadata)
    shards/<scan>.npy      (n, 72, 128, 128) uint16: the scan's samples, value = round(image * 65535)
    shards/<scan>.heatmaps.npy   (n, 7, 72, 128, 128) float32, only with --heatmaps dense
    .build/<scan>.json     build state for resuming (not part of the dataset)

Shards are plain ``.npy`` files, one per scan: memory-mappable (a sample is read
without inflating anything), readable from any language with an NPY reader,
and written once, atomically. The choice was made by measurement (see
bench/README.md): uncompressed uint16 reads a sample in well under a
millisecond from page cache, where compressed NPZ must inflate the whole
member (~250-300 MB/s a core). uint16 quantisation of the [0, 1] image is
exact to 7.7e-6 (half of 1/65535), ~60x finer than float16 at the same size.

The manifest is written last: a folder without ``manifest.json`` is not a
dataset, and the manifest only names files whose checksums it records. A reader refuses a
dataset whose ``format_version`` is not :data:`FORMAT_VERSION` (:func:`format_problem` names the
rebuild); the shard bytes did not change from format 1 to 2, only the index and manifest. The index and
manifest are written and read by :mod:`alcpp_data.shards.index`, checked by
:mod:`alcpp_data.shards.verify`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from alcpp_data.io.atomic import replacing, temp_path
from alcpp_data.io.names import id_problem, show_id

__all__ = [
    "QUANT_SCALE",
    "FORMAT_VERSION",
    "format_problem",
    "INDEX_COLUMNS",
    "sha256_file",
    "sha256_fileobj",
    "npy_header",
    "write_npy_atomic",
    "RowWriter",
    "quantize",
    "dequantize",
    "open_shard",
    "map_shard",
    "config_digest",
    "manifest_digest",
    "file_name_problem",
]

QUANT_SCALE = 65535.0
#: The dataset format. 2: index landmarks as (7, 3) and affines as (4, 4) nested lists, missing values as
#: Parquet nulls, column descriptions in the schema metadata (1: flat lists, '' for a missing path).
FORMAT_VERSION = 2


def format_problem(manifest: dict, root) -> str | None:
    """Why the dataset ``root`` of this manifest cannot be read by this version (naming the command that
    rebuilds it), or None."""
    found = manifest.get("format_version")
    if found == FORMAT_VERSION:
        return None
    return (f"dataset format {found}, this alcpp-data reads format {FORMAT_VERSION}; rebuild it from its "
            f"source with `alcpp-data build SRC {root} --overwrite`")

def file_name_problem(rel: object) -> str | None:
    """Why ``rel`` (a manifest's file name, relative to the dataset folder) is not one a build writes, or None.

    A build writes ``index.parquet`` and ``shards/<scan id>.npy`` / ``shards/<scan id>.heatmaps.npy`` only,
    each scan id safe by :func:`alcpp_data.io.names.id_problem`; any other name (``../x``, an absolute
    path, a sub-folder) in a manifest is damage or tampering, and must never become a path.
    """
    if rel == "index.parquet":
        return None
    if isinstance(rel, str) and rel.startswith("shards/") and rel.endswith(".npy"):
        stem = rel[len("shards/"):-len(".npy")]
        if id_problem(stem.removesuffix(".heatmaps")) is None:
            return None
    return f"{show_id(rel, 80)} is not a file name a build writes (index.parquet or shards/<scan id>.npy)"


#: Index columns and what they hold (all coordinates documented by space, unit and axis order). Sample
#: arrays are in the shard's axis order ("SPL": axis 0 towards Superior, 1 Posterior, 2 Left, in RAS);
#: a (7, 3) column is a list of 7 rows A..G, each [axis 0, axis 1, axis 2] (ijk) or [R, A, S] (ras_mm).
INDEX_COLUMNS = {
    "sample_id": "unique id: <scan_id>_<vertebra>",
    "subject": "patient id; splits never share one",
    "scan_id": "the source scan's file prefix",
    "vertebra": "name, e.g. L3",
    "vertebra_label": "VerSe label number (L3 = 22)",
    "split": "train | val | test",
    "has_landmarks": "False for unlabelled samples (--allow-unlabelled)",
    "landmarks_ijk": "(7, 3) float64, rows A..G, continuous sample indices along axes 0, 1, 2 (voxel); null if unlabelled",
    "landmarks_ras_mm": "(7, 3) float64, rows A..G, (R, A, S) in mm; null if unlabelled",
    "affine_ras": "(4, 4) float64, sample index (i0, i1, i2, 1) -> RAS mm",
    "spacing_mm": "(3,) float64: sample voxel size along axes 0, 1, 2 (mm)",
    "box_lo_ras_mm": "(3,) float64: the crop box corner (R, A, S mm, margin included)",
    "box_hi_ras_mm": "(3,) float64: the opposite corner (R, A, S mm)",
    "partial": "the vertebra's mask touches the scan border (kept only with --keep-partial)",
    "centroid_ras_mm": "(3,) float64: VerSe body centroid (R, A, S mm); null when the scan has none",
    "source_ct": "CT path relative to SRC",
    "source_mask": "mask path relative to SRC",
    "source_landmarks": "landmark file relative to SRC; null if none",
    "source_shape": "(3,) int32: the CT array shape (its axes 0, 1, 2)",
    "source_affine_ras": "(4, 4) float64: the CT's index -> RAS mm",
    "shard": "shard file relative to the dataset root",
    "shard_row": "row of this sample in its shard",
    "heatmap_shard": "dense heatmap shard relative to the dataset root; null without --heatmaps dense",
}


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    with open(path, "rb") as fh:
        return sha256_fileobj(fh, chunk)


def sha256_fileobj(fh, chunk: int = 1 << 22) -> str:
    """sha256 of an open binary file, read from its start (the file stays open)."""
    h = hashlib.sha256()
    fh.seek(0)
    while True:
        b = fh.read(chunk)
        if not b:
            break
        h.update(b)
    return h.hexdigest()


def config_digest(config: dict, sop: str | None, format_version: int, version: str) -> str:
    """The config hash: of the build configuration, the SOP rules' digest, the format and the code version.

    ``BuildConfig.digest`` computes it for a build; :func:`manifest_digest` recomputes it from a manifest.
    """
    payload = {"config": config, "sop": sop, "format": format_version, "version": version}
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def manifest_digest(manifest: dict) -> str | None:
    """The config hash a manifest's own fields give, or None when it does not record them all
    (datasets written before the manifest held ``sop_digest``)."""
    if "sop_digest" not in manifest:
        return None
    version = (manifest.get("versions") or {}).get("alcpp_data")
    return config_digest(manifest.get("config"), manifest["sop_digest"], manifest.get("format_version"), version)


def npy_header(array: np.ndarray) -> bytes:
    """The ``.npy`` header ``np.save`` writes before ``array``'s C-order bytes (format 1.0, or 2.0 when it must)."""
    d = np.lib.format.header_data_from_array_1_0(array)
    buf = io.BytesIO()
    try:
        np.lib.format.write_array_header_1_0(buf, d)
    except ValueError:  # a header over 64 KiB (a huge structured dtype): format 2.0
        buf = io.BytesIO()
        np.lib.format.write_array_header_2_0(buf, d)
    return buf.getvalue()


def write_npy_atomic(path: str | os.PathLike, array: np.ndarray) -> tuple[str, int]:
    """Write ``array`` as ``.npy`` under a temporary name, fsync, rename. Returns (sha256 of the file, bytes).

    The bytes are those of ``np.save`` of the array in C order (a Fortran-ordered
    array is written as C). The checksum is taken from memory on a second thread
    while the file is written and synced (hashlib releases the GIL on large
    buffers), instead of reading the file back afterwards.
    """
    array = np.require(array, requirements="C")  # keeps 0-d arrays 0-d, unlike ascontiguousarray
    if array.dtype.hasobject:
        raise TypeError(f"{path}: object arrays cannot be written as shards")
    header = npy_header(array)
    body = memoryview(array.reshape(-1)).cast("B")
    h = hashlib.sha256(header)
    with replacing(path) as tmp:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="alcpp-sha256") as pool:
            hashed = pool.submit(h.update, body)
            with open(tmp, "wb") as fh:
                fh.write(header)
                fh.write(body)
                fh.flush()
                os.fsync(fh.fileno())
            hashed.result()
    return h.hexdigest(), len(header) + body.nbytes


_fdatasync = getattr(os, "fdatasync", os.fsync)  # macOS has no fdatasync


class RowWriter:
    """One ``.npy`` shard written row by row while its rows are still being built, then renamed into place.

    ``array`` is the (n, ...) C-ordered array the rows are built into. :meth:`put` writes row ``i`` to
    the temporary file at its own offset (rows may come in any order, from any thread); a background thread
    syncs what is written so far to disk while the other rows are built, so that :meth:`commit` only
    waits for the last of it. The file is byte-for-byte what :func:`write_npy_atomic` writes for the
    final array, with the same guarantees: under a temporary name until complete and synced, the sha256
    taken from memory, nothing left behind on failure (:meth:`abort`, or an error in :meth:`commit`).

    Measured in the build of a 17-vertebra scan (40 MB of samples): the sync at the end was about a
    quarter of the scan's time when the shard was written whole after its last row (bench/README.md).
    """

    def __init__(self, path: str | os.PathLike, array: np.ndarray):
        if not (array.ndim >= 1 and array.flags.c_contiguous) or array.dtype.hasobject:
            raise ValueError(f"{path}: rows need a C-ordered array of plain values, got {array.dtype} {array.shape}")
        self.path = Path(path)
        self.array = array
        self._header = npy_header(array)
        self._row_bytes = array[0].nbytes if len(array) else 0
        self._error: OSError | None = None
        self._dirty = threading.Event()
        self._closing = False
        self._syncer: threading.Thread | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_path(self.path)
        self._fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            _pwrite_all(self._fd, self._header, 0)
        except OSError:
            self.abort()
            raise
        self._syncer = threading.Thread(target=self._sync_loop, name="alcpp-shard-sync", daemon=True)
        self._syncer.start()

    def _sync_loop(self) -> None:
        while True:
            self._dirty.wait()
            if self._closing:
                return
            self._dirty.clear()
            try:
                _fdatasync(self._fd)
            except OSError as exc:
                self._error = self._error or exc
                return

    def put(self, i: int) -> None:
        """Write row ``i`` of the array (finished) to the file. An error is kept and raised by :meth:`commit`."""
        if self._error is not None:
            return
        try:
            _pwrite_all(self._fd, memoryview(self.array[i].reshape(-1)).cast("B"), len(self._header) + i * self._row_bytes)
        except OSError as exc:
            self._error = self._error or exc
            return
        self._dirty.set()

    def _stop_syncer(self) -> None:
        if self._syncer is not None and self._syncer.is_alive():
            self._closing = True
            self._dirty.set()
            self._syncer.join()

    def commit(self) -> tuple[str, int]:
        """Finish the file (every row :meth:`put`) and rename it into place. Returns (sha256 of the file, bytes).

        To store fewer rows than were written, :meth:`abort` and write the rows kept with
        :func:`write_npy_atomic`.
        """
        try:
            self._stop_syncer()
            if self._error is not None:
                raise self._error
            body = memoryview(self.array.reshape(-1)).cast("B")
            size = len(self._header) + body.nbytes
            os.ftruncate(self._fd, size)  # the full size even if a row was never put (zeros there)
            h = hashlib.sha256(self._header)
            with ThreadPoolExecutor(max_workers=1, thread_name_prefix="alcpp-sha256") as pool:
                hashed = pool.submit(h.update, body)  # from memory, while the last rows reach the disk
                os.fsync(self._fd)
                hashed.result()
            os.close(self._fd)
            self._fd = -1
            os.replace(self._tmp, self.path)
            return h.hexdigest(), size
        except BaseException:
            self.abort()
            raise

    def abort(self) -> None:
        """Remove the temporary file (the real name is never touched)."""
        self._stop_syncer()
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        self._tmp.unlink(missing_ok=True)


def _pwrite_all(fd: int, data, offset: int) -> None:
    """``os.pwrite`` until all of ``data`` is written (it may write less than asked)."""
    view = memoryview(data).cast("B")
    while view:
        n = os.pwrite(fd, view, offset)
        view, offset = view[n:], offset + n


def quantize(image: np.ndarray) -> np.ndarray:
    """[0, 1] float -> uint16, ``round(image * 65535)``."""
    x = np.clip(image, 0.0, 1.0)  # a new array, scaled and rounded in place
    x *= QUANT_SCALE
    np.rint(x, out=x)
    return x.astype(np.uint16)


def dequantize(q: np.ndarray) -> np.ndarray:
    """uint16 -> float32 in [0, 1] (a new array)."""
    # Cast, then scale in place: half the time of a mixed-type multiply.
    out = q.astype(np.float32)
    out *= np.float32(1.0 / QUANT_SCALE)
    return out


def open_shard(path: str | os.PathLike) -> np.ndarray:
    """Memory-map a shard read-only."""
    return np.load(path, mmap_mode="r", allow_pickle=False)


def map_shard(fh) -> np.ndarray:
    """Memory-map the ``.npy`` file open in ``fh`` read-only (the map outlives ``fh``; the file is the one
    already open, not whatever its name points at by now)."""
    fh.seek(0)
    major, _minor = np.lib.format.read_magic(fh)
    if major == 1:
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
    else:
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
    if dtype.hasobject:
        raise ValueError("object arrays are not shards")
    return np.memmap(fh, dtype=dtype, mode="r", shape=shape, order="F" if fortran else "C", offset=fh.tell())
