"""Motion database files: the on-disk layout, writing, memory-mapped reading, and the
built-in database.

File format (one file, memory-mappable so several processes share one copy in the page
cache)::

    bytes 0..15    magic b"POSECASTDB\\x00\\x00\\x00\\x00\\x00\\x01"
    bytes 16..23   little-endian uint64: length H of the JSON header
    bytes 24..24+H UTF-8 JSON: {"arrays": {name: {"dtype", "shape", "offset"}}, "meta": {...}}
    then           each array's raw little-endian bytes at its offset (64-byte aligned)

The arrays are ``MotionDB.ARRAY_FIELDS`` plus ``pca_full.*`` and ``pca_upper.*`` (mean,
components, explained_variance, explained_variance_ratio); the header's ``meta`` holds
the fps, the synthetic flag, the skeleton, the per-clip strings and the builder's
``meta`` (sources, manifest, segmentation statistics, build time). ``save_database`` writes a
temporary file and renames it, so a reader never sees half a database.

``load_database`` maps the file read-only; every array it returns has ``writeable=False``, and a
bad file raises ``DatabaseError`` (missing, not a database, truncated, incomplete).

A *compact* file (``save_database(..., compact=True)``: the built-in database) is the same
layout without the ``rotations`` array (the header's ``meta.derived`` names it: it is the
quaternion form of ``expmap``), gzip-compressed as a whole with a zero timestamp (the
same database gives the same bytes); ``load_database`` reads it into memory and derives
the rotations.

The built-in database (``open_database()``, ``builtin_database_path``) is such a file in
the package, ``posecast/data/default.db.gz``, built by ``posecast db build-default`` from
the ReActIdle (MIT) and ACCAD (CC BY 3.0, "ACCAD, The Ohio State University") recordings
only; their licences are shipped beside it in ``posecast/data/licenses/``. The procedural
starter database (``engine.database.synthetic``) stays available as ``"starter"``.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import zlib
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.database.motiondb import MotionDB, PCAModel

MAGIC = b"POSECASTDB\x00\x00\x00\x00\x00\x01"
_ALIGN = 64


class DatabaseError(ValueError):
    """A database file is missing, truncated or not a posecast database."""


#: Arrays a compact file leaves out, derived again on load.
DERIVED = ("rotations",)
_GZIP_MAGIC = b"\x1f\x8b"


def save_database(db: MotionDB, path: str | os.PathLike[str], compact: bool = False) -> None:
    """Write ``db`` to one file (layout in the module docstring), atomically; ``compact``:
    without the derived arrays, gzip-compressed (the built-in database)."""
    arrays = {k: np.ascontiguousarray(v) for k, v in db.arrays().items()
              if not (compact and k in DERIVED)}  # fmt: skip
    meta: dict[str, Any] = {
        "fps": db.fps,
        "synthetic": db.synthetic,
        "skeleton": db.skeleton.to_dict(),
        "strings": {n: list(getattr(db, n)) for n in db.STRING_FIELDS},
        "meta": db.meta,
    }
    if compact:
        meta["derived"] = list(DERIVED)
    table: dict[str, dict[str, Any]] = {}
    offset = 0
    for name, arr in arrays.items():
        offset = -(-offset // _ALIGN) * _ALIGN
        table[name] = {"dtype": arr.dtype.newbyteorder("<").str, "shape": list(arr.shape),
                       "offset": offset}  # fmt: skip
        offset += arr.nbytes
    header = json.dumps({"arrays": table, "meta": meta}).encode()
    base = -(-(24 + len(header)) // _ALIGN) * _ALIGN
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    buf = io.BytesIO() if compact else None
    with open(tmp, "wb") if buf is None else _nullcontext(buf) as f:
        f.write(MAGIC)
        f.write(np.uint64(len(header)).tobytes())
        f.write(header)
        for name, arr in arrays.items():
            f.seek(base + table[name]["offset"])
            f.write(arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes())
    if buf is not None:
        with open(tmp, "wb") as raw:
            with gzip.GzipFile(fileobj=raw, mode="wb", mtime=0, compresslevel=9,
                               filename="") as gz:  # fmt: skip
                gz.write(buf.getvalue())
    os.replace(tmp, path)


class _nullcontext:
    def __init__(self, f: Any) -> None:
        self.f = f

    def __enter__(self) -> Any:
        return self.f

    def __exit__(self, *exc: object) -> None:
        return None


def load_database(path: str | os.PathLike[str]) -> MotionDB:
    """Memory-map a database file read-only (a compact one: read into memory). Raises
    DatabaseError on a bad file."""
    path = Path(path)
    data: bytes | None = None
    try:
        with open(path, "rb") as fh:
            if fh.read(2) == _GZIP_MAGIC:
                fh.seek(0)
                try:
                    data = gzip.decompress(fh.read())
                except (OSError, EOFError, zlib.error) as e:
                    raise DatabaseError(f"{path}: corrupt compressed database ({e})") from e
            fh.seek(0)
            f: Any = io.BytesIO(data) if data is not None else fh
            magic = f.read(16)
            if magic != MAGIC:
                raise DatabaseError(f"{path}: not a posecast database (bad magic)")
            raw_len = f.read(8)
            if len(raw_len) != 8:
                raise DatabaseError(f"{path}: truncated header")
            (hlen,) = np.frombuffer(raw_len, dtype="<u8")
            header = json.loads(f.read(int(hlen)).decode())
            if not isinstance(header, dict) or not isinstance(header.get("arrays"), dict):
                raise DatabaseError(f"{path}: corrupt header (no array table)")
    except OSError as e:
        raise DatabaseError(f"{path}: {e.strerror or e}") from e
    except (ValueError, UnicodeDecodeError) as e:
        if isinstance(e, DatabaseError):
            raise
        raise DatabaseError(f"{path}: corrupt header ({e})") from e
    base = -(-(24 + int(hlen)) // _ALIGN) * _ALIGN
    raw: NDArray[np.uint8]
    if data is None:
        size = path.stat().st_size
        raw = np.memmap(path, dtype=np.uint8, mode="r")
    else:
        size = len(data)
        raw = np.frombuffer(data, dtype=np.uint8)
    arrays: dict[str, NDArray[Any]] = {}
    for name, spec in header["arrays"].items():
        try:
            dt = np.dtype(spec["dtype"])
            shape = tuple(int(d) for d in spec["shape"])
            n = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            start = base + int(spec["offset"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatabaseError(f"{path}: corrupt header (array {name!r}: {e})") from e
        if start + n > size:
            raise DatabaseError(f"{path}: truncated (array {name!r} runs past the end)")
        a = raw[start : start + n].view(dt).reshape(shape)
        a.setflags(write=False)
        arrays[name] = a
    meta = header.get("meta", {})
    if "rotations" in meta.get("derived", []) and "expmap" in arrays and "rotations" not in arrays:
        from posecast.engine.core.rotations import quat_from_expmap

        rot = np.asarray(quat_from_expmap(np.asarray(arrays["expmap"], np.float64)), np.float32)
        rot.setflags(write=False)
        arrays["rotations"] = rot
    required = [*MotionDB.REQUIRED_ARRAYS] + [
        f"{p}.{k}" for p in ("pca_full", "pca_upper")
        for k in ("mean", "components", "explained_variance", "explained_variance_ratio")
    ]  # fmt: skip
    missing = [n for n in required if n not in arrays]
    if missing or "strings" not in meta or "fps" not in meta:
        what = missing[:3] or ["strings/fps"]
        raise DatabaseError(f"{path}: not a complete posecast database (missing {what})")

    def pca(prefix: str) -> PCAModel:
        return PCAModel(
            arrays[f"{prefix}.mean"], arrays[f"{prefix}.components"],
            arrays[f"{prefix}.explained_variance"], arrays[f"{prefix}.explained_variance_ratio"],
        )  # fmt: skip

    strings = meta["strings"]
    kwargs: dict[str, Any] = {n: arrays[n] for n in MotionDB.ARRAY_FIELDS if n in arrays}
    kwargs.update({n: list(strings.get(n, [])) for n in MotionDB.STRING_FIELDS})
    return MotionDB(
        fps=float(meta["fps"]),
        pca_full=pca("pca_full"),
        pca_upper=pca("pca_upper"),
        synthetic=bool(meta.get("synthetic", False)),
        meta=dict(meta.get("meta", {})),
        **kwargs,
    )


def builtin_database_path() -> Path:
    """Where the built-in database lives in the package (module docstring)."""
    return Path(__file__).resolve().parents[1] / "data" / "default.db.gz"


def open_database(path: str | os.PathLike[str] | None = None) -> MotionDB:
    """Load the database at ``path`` (memory-mapped, read-only); None, ``""`` or
    ``"builtin"``: the built-in one (real motion capture, module docstring);
    ``"starter"``: the procedural starter database (``engine.database.synthetic``).
    Raises ``DatabaseError``."""
    if path is not None and str(path) == "starter":
        from posecast.engine.database.synthetic import build_starter_database

        return build_starter_database()
    if path is None or str(path) in ("", "builtin"):
        builtin = builtin_database_path()
        if not builtin.is_file():
            raise DatabaseError(
                f"{builtin}: the built-in database is missing from this installation "
                "(posecast db build-default writes it; --database starter runs without it)"
            )
        return load_database(builtin)
    return load_database(path)
