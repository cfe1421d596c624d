"""Content-addressed artifact store.

Every artifact is one file in a standard format under ``<root>/objects/``, named by the
sha256 of its bytes: ``objects/ab/abcdef….ply``. Writers produce deterministic bytes
(same arrays → same digest), write to a temporary file and rename it into place, so a
killed writer never leaves a file under a digest name. Readers re-hash what they read;
a missing or corrupt object raises :class:`MissingObject` / :class:`CorruptObject`
(and a corrupt one is removed), so it is recomputed rather than trusted.

Tasks exchange :class:`Ref` values (kind + digest + extension: a few dozen bytes),
never arrays.

Formats
-------
- ``mesh``   binary little-endian PLY (vertices as double, optional per-vertex scalar
  properties, triangle faces) — opens in MeshLab, Blender, ParaView.
- ``arrays`` NPZ (uncompressed zip of ``.npy``; fixed zip timestamps for stable bytes).
- ``json``   UTF-8 JSON, keys sorted, no NaN (NaN/inf become null).
- ``file``   any other file, stored as is (e.g. VTU written by meshio, PNG).
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import math
import os
import tempfile
import time
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from anatomorph.tasks.errors import AnatomorphError

ENV_CACHE = "ANATOMORPH_CACHE"
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_UMASK = os.umask(0)
os.umask(_UMASK)


class StoreError(AnatomorphError):
    """An object could not be read from the store."""


class MissingObject(StoreError):
    pass


class CorruptObject(StoreError):
    pass


@dataclass(frozen=True)
class Ref:
    """A reference to one stored artifact: what flows between tasks."""

    kind: str
    digest: str
    ext: str

    def __str__(self) -> str:
        return f"{self.kind}:{self.digest[:12]}"

    def to_dict(self) -> dict[str, str]:
        return {"kind": self.kind, "digest": self.digest, "ext": self.ext}

    @classmethod
    def from_dict(cls, d: Mapping[str, str]) -> "Ref":
        return cls(kind=str(d["kind"]), digest=str(d["digest"]), ext=str(d["ext"]))


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def default_root() -> Path:
    """The cache root: ``$ANATOMORPH_CACHE``, else ``cache/`` of a source checkout,
    else ``~/.cache/anatomorph``."""
    env = os.environ.get(ENV_CACHE)
    if env:
        return Path(env).expanduser().resolve()
    repo = Path(__file__).resolve().parent.parent
    if (repo / "pyproject.toml").exists() and (repo / "cache").is_dir():
        return repo / "cache"
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "anatomorph"


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(e, OSError) and e.filename is None and e.errno:  # say which file (disk full)
            raise OSError(e.errno, e.strerror or os.strerror(e.errno), str(path)) from None
        raise


def canonical_json(obj: Any) -> bytes:
    return json.dumps(_jsonable(obj), sort_keys=True, separators=(",", ":"),
                      allow_nan=False).encode("utf-8")


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Ref):
        return obj.to_dict()
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


# ---------------------------------------------------------------- encoders (pure) ----

def encode_npz(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Deterministic NPZ bytes: sorted names, fixed timestamps, no compression."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            a = np.asarray(arrays[name])
            if a.dtype == object:
                raise TypeError(f"array {name!r} has dtype object; store it as JSON")
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def decode_npz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


_PLY_TYPES = {"f8": "double", "f4": "float", "i4": "int", "u1": "uchar", "i8": "int"}


def encode_ply(V: np.ndarray, F: np.ndarray, vertex_fields: Mapping[str, np.ndarray] | None = None,
               comment: str | None = None) -> bytes:
    """Binary little-endian PLY with double vertices, int32 triangle indices and optional
    per-vertex scalar fields (float64 or int32)."""
    V = np.ascontiguousarray(V, dtype="<f8")
    F = np.ascontiguousarray(F, dtype="<i4")
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3:
        raise ValueError("encode_ply needs V (n,3) and F (m,3)")
    n, m = len(V), len(F)
    fields = dict(vertex_fields or {})
    cols = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    for name in sorted(fields):
        a = np.asarray(fields[name])
        if a.shape != (n,):
            raise ValueError(f"vertex field {name!r} must have shape ({n},)")
        dt = "<i4" if np.issubdtype(a.dtype, np.integer) else "<f8"
        cols.append((name, dt))
    head = ["ply", "format binary_little_endian 1.0"]
    if comment:
        head.append(f"comment {comment}")
    head.append(f"element vertex {n}")
    for name, dt in cols:
        head.append(f"property {_PLY_TYPES[dt[1:]]} {name}")
    head += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(n, dtype=cols)
    vert["x"], vert["y"], vert["z"] = V[:, 0], V[:, 1], V[:, 2]
    for name, _ in cols[3:]:
        vert[name] = fields[name]
    face = np.empty(m, dtype=[("c", "u1"), ("i", "<i4", (3,))])
    face["c"] = 3
    face["i"] = F
    return ("\n".join(head) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()


def decode_ply(data: bytes) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Read what :func:`encode_ply` wrote (fast path, numpy only)."""
    end = data.find(b"end_header\n")
    if end < 0 or not data.startswith(b"ply\n"):
        raise ValueError("not a PLY written by anatomorph")
    header = data[:end].decode("ascii").splitlines()
    cols: list[tuple[str, str]] = []
    n = m = 0
    element = None
    inv = {"double": "<f8", "float": "<f4", "int": "<i4", "uchar": "u1"}
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            element = parts[1]
            if element == "vertex":
                n = int(parts[2])
            elif element == "face":
                m = int(parts[2])
        elif parts[:1] == ["property"] and element == "vertex":
            cols.append((parts[2], inv[parts[1]]))
    off = end + len(b"end_header\n")
    vdt = np.dtype(cols)
    vert = np.frombuffer(data, dtype=vdt, count=n, offset=off)
    off += vdt.itemsize * n
    face = np.frombuffer(data, dtype=[("c", "u1"), ("i", "<i4", (3,))], count=m, offset=off)
    if m and not np.all(face["c"] == 3):
        raise ValueError("PLY faces are not all triangles")
    V = np.column_stack([vert["x"], vert["y"], vert["z"]]).astype(np.float64)
    F = face["i"].astype(np.int64)
    extra = {name: np.array(vert[name]) for name, _ in cols[3:]}
    return V, F, extra


# --------------------------------------------------------------------- the store -----

class Store:
    """A content-addressed store rooted at ``root`` (see module docstring)."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = Path(root).expanduser().resolve() if root else default_root()
        self.objects = self.root / "objects"
        self.records = self.root / "steps"
        self.locks = self.root / "locks"

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    # -- paths
    def path(self, ref: Ref) -> Path:
        return self.objects / ref.digest[:2] / f"{ref.digest}{ref.ext}"

    # -- writing
    def put_bytes(self, data: bytes, kind: str, ext: str) -> Ref:
        ref = Ref(kind, sha256_bytes(data), ext)
        p = self.path(ref)
        if not (p.exists() and p.stat().st_size == len(data)):
            atomic_write_bytes(p, data)
        return ref

    def put_file(self, src: str | os.PathLike, kind: str = "file", ext: str | None = None) -> Ref:
        src = Path(src)
        return self.put_bytes(src.read_bytes(), kind, ext if ext is not None else src.suffix)

    def put_arrays(self, **arrays: np.ndarray) -> Ref:
        return self.put_bytes(encode_npz(arrays), "arrays", ".npz")

    def put_json(self, obj: Any) -> Ref:
        return self.put_bytes(canonical_json(obj), "json", ".json")

    def put_mesh(self, V: np.ndarray, F: np.ndarray, **vertex_fields: np.ndarray) -> Ref:
        return self.put_bytes(encode_ply(V, F, vertex_fields), "mesh", ".ply")

    # -- reading (always verified)
    def get_bytes(self, ref: Ref) -> bytes:
        p = self.path(ref)
        try:
            data = p.read_bytes()
        except FileNotFoundError:
            raise MissingObject(f"cache object {ref} is missing ({p})") from None
        if sha256_bytes(data) != ref.digest:
            self.discard(ref)
            raise CorruptObject(f"cache object {ref} is corrupt and was removed ({p})")
        return data

    def verify(self, ref: Ref) -> bool:
        """True when the object exists and its bytes hash to its digest; a corrupt
        object is removed."""
        p = self.path(ref)
        try:
            ok = sha256_file(p) == ref.digest
        except FileNotFoundError:
            return False
        if not ok:
            self.discard(ref)
        return ok

    def verify_objects(self) -> tuple[int, list[Path]]:
        """Re-hash every object in the store (nothing is removed): ``(number checked,
        paths whose bytes do not hash to their name)``. Temporary files are skipped."""
        n, bad = 0, []
        if not self.objects.exists():
            return 0, []
        for p in sorted(self.objects.rglob("*")):
            if not p.is_file() or p.name.startswith("."):
                continue
            n += 1
            digest = p.name[:64]  # the sha256 hex digest, then the extension (as put)
            try:
                ok = sha256_file(p) == digest and p.parent.name == digest[:2]
            except FileNotFoundError:  # removed meanwhile (a corrupt one discarded)
                continue
            if not ok:
                bad.append(p)
        return n, bad

    def discard(self, ref: Ref) -> None:
        try:
            self.path(ref).unlink()
        except FileNotFoundError:
            pass

    def load_arrays(self, ref: Ref) -> dict[str, np.ndarray]:
        return decode_npz(self.get_bytes(ref))

    def load_json(self, ref: Ref) -> Any:
        return json.loads(self.get_bytes(ref))

    def load_mesh(self, ref: Ref) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        return decode_ply(self.get_bytes(ref))

    # -- step records: key -> outputs
    def record_path(self, key: str) -> Path:
        return self.records / key[:2] / f"{key}.json"

    def read_record(self, key: str) -> dict | None:
        try:
            rec = json.loads(self.record_path(key).read_bytes())
            rec["outputs"] = {k: Ref.from_dict(v) for k, v in rec["outputs"].items()}
            return rec
        except (FileNotFoundError, ValueError, KeyError, TypeError):
            return None

    def write_record(self, key: str, record: Mapping[str, Any]) -> None:
        atomic_write_bytes(self.record_path(key), canonical_json(record))

    # -- locks (advisory; released by the kernel when a holder dies)
    @contextmanager
    def lock(self, name: str) -> Iterator[None]:
        self.locks.mkdir(parents=True, exist_ok=True)
        with open(self.locks / f"{name}.lock", "a+b") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def sweep_temp(self, older_than_s: float = 3600.0) -> int:
        """Remove temporary files left by killed writers (never trusted anyway)."""
        n = 0
        now = time.time()
        for sub in (self.objects, self.records):
            if not sub.exists():
                continue
            for p in sub.rglob(".*.tmp"):
                try:
                    if now - p.stat().st_mtime > older_than_s:
                        p.unlink()
                        n += 1
                except FileNotFoundError:
                    pass
        return n
