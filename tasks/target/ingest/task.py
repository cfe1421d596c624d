"""Cached ``ingest`` step: read a scan file, validate it, store it as a PLY artifact."""

from __future__ import annotations

from pathlib import Path

from anatomorph.tasks.steps import FileInput, step
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.target.ingest import core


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
    data = scan.read_bytes()
    try:
        ftype = core.check_extension(p.name)
        V, F = core.parse_mesh(data, ftype)
        core.validate(V, F)
    except MeshError as e:
        raise InputError(p, str(e)) from None
    return V, F


def check_size(path, n_faces: int, *, max_faces: int = core.MAX_FACES, oversize: str = "decimate") -> bool:
    """True when a scan of ``n_faces`` triangles must be decimated; raises
    :class:`InputError` when it is too large and ``oversize`` is ``"refuse"`` (or the
    options are bad)."""
    if oversize not in core.OVERSIZE:
        raise InputError(path, f"--set ingest.oversize={oversize!r}: expected one of {', '.join(core.OVERSIZE)}")
    if not isinstance(max_faces, int) or isinstance(max_faces, bool) or max_faces < core.MIN_FACES:
        raise InputError(path, f"--set ingest.max_faces={max_faces!r}: expected a whole number of at least "
                               f"{core.MIN_FACES}")
    if n_faces <= max_faces:
        return False
    if oversize == "refuse":
        raise InputError(path, f"{n_faces:,} triangles, above the size limit ingest.max_faces={max_faces:,}; "
                               "decimate it first, or run with --set ingest.oversize=decimate (or a larger "
                               "--set ingest.max_faces=N)")
    return True


@step("ingest", 2)
def ingest(ctx, scan: FileInput, *, max_faces: int = core.MAX_FACES, oversize: str = "decimate") -> dict:
    """Read and validate the scan; vertex order is kept exactly as in the file, unless the
    scan has more than ``max_faces`` triangles: then it is decimated to ``max_faces``
    (quadric edge collapse) with a warning, or refused (``oversize="refuse"``)."""
    V, F = read_scan(scan)
    ctx.log(f"{len(V)} vertices, {len(F)} triangles")
    if check_size(scan.path, len(F), max_faces=max_faces, oversize=oversize):
        import logging

        n0 = len(F)
        try:
            V, F = core.decimate(V, F, max_faces)
            core.validate(V, F)
        except MeshError as e:
            raise InputError(scan.path, f"decimating {n0:,} triangles failed: {e}") from None
        logging.getLogger("anatomorph").warning(
            "anatomorph: warning: %s: %s triangles is above the size limit ingest.max_faces=%s; decimated "
            "to %s triangles (%s vertices) first; the outputs refer to the decimated mesh "
            "(--set ingest.oversize=refuse to refuse such files instead)",
            scan.path, f"{n0:,}", f"{max_faces:,}", f"{len(F):,}", f"{len(V):,}")
    return {"mesh": ctx.store.put_mesh(V, F)}
