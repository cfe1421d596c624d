"""Cached ``ingest`` step: read a scan file, validate it, store it as a PLY artifact."""

from __future__ import annotations

from pathlib import Path

from tasks._step import FileInput, step
from tasks._store import sha256_bytes
from tasks.errors import InputError, MeshError
from tasks.ingest import core


def scan_input(path: str | Path) -> FileInput:
    """Check that ``path`` names a readable, non-empty mesh file of a supported type
    and return it keyed by content. Raises :class:`InputError` naming the file."""
    p = Path(path)
    try:
        core.check_extension(p.name)
    except MeshError as e:
        raise InputError(p, str(e)) from None
    if not p.exists():
        raise InputError(p, "no such file")
    if not p.is_file():
        raise InputError(p, "not a regular file")
    try:
        if p.stat().st_size == 0:
            raise InputError(p, "the file is empty (0 bytes)")
        return FileInput.of(p)
    except PermissionError:
        raise InputError(p, "permission denied") from None


def read_scan(scan: FileInput):
    """Read, parse and validate a scan file: ``(V, F)`` or :class:`InputError`."""
    p = Path(scan.path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError(p, f"cannot read the file ({e.strerror})") from None
    if sha256_bytes(data) != scan.digest:
        raise InputError(p, "the file changed while it was being read; run again")
    try:
        ftype = core.check_extension(p.name)
        V, F = core.parse_mesh(data, ftype)
        core.validate(V, F)
    except MeshError as e:
        raise InputError(p, str(e)) from None
    return V, F


@step("ingest", 1)
def ingest(ctx, scan: FileInput) -> dict:
    """Read and validate the scan; vertex order is kept exactly as in the file."""
    V, F = read_scan(scan)
    ctx.log(f"{len(V)} vertices, {len(F)} triangles")
    return {"mesh": ctx.store.put_mesh(V, F)}
