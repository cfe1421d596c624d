"""Parsers for the MakeHuman HM08 base mesh, its mirror table and shape targets.

HM08 units and axes: decimetres, +Y up, +Z forward, +X = the character's left.
All parsers keep HM08's 0-based vertex ids. Parsing is numpy based (``base.obj``
in ~0.2 s).

The canonical frame of DESIGN.md (metres, +X forward, +Y up, +Z = subject's right)
is ``canonical = 0.1 * (z_hm, y_hm, -x_hm)``; see :data:`R_HM_TO_CANON`
(a proper rotation, det = +1).
"""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np

from anatomorph.tasks.errors import MeshError, SourceError
from anatomorph.tasks.geometry import components

__all__ = [
    "R_HM_TO_CANON",
    "DM_TO_M",
    "BaseMesh",
    "parse_obj",
    "parse_mirror",
    "parse_target",
    "hm_to_canonical",
    "anny_data_dir",
]

#: rows map (x_hm, y_hm, z_hm) to canonical (x, y, z) = (z_hm, y_hm, -x_hm)
R_HM_TO_CANON = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
DM_TO_M = 0.1


@dataclasses.dataclass(frozen=True)
class BaseMesh:
    """The HM08 base mesh as stored in ``base.obj``.

    Attributes
    ----------
    V : (n, 3) float64
        Vertices, HM08 frame, decimetres.
    faces : (m, 4) int64
        Polygon vertex ids (0-based); triangles have ``faces[:, 3] == -1``.
    face_group : (m,) int64
        Index into ``groups`` for every polygon.
    groups : tuple of str
        Group names in order of first appearance.
    """

    V: np.ndarray
    faces: np.ndarray
    face_group: np.ndarray
    groups: tuple[str, ...]

    def group_faces(self, name: str) -> np.ndarray:
        """Polygon indices of group ``name`` (ascending)."""
        if name not in self.groups:
            raise MeshError(f"HM08 base mesh has no group {name!r}")
        return np.flatnonzero(self.face_group == self.groups.index(name))

    def triangulate(self, face_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Deterministic fan triangulation of the given polygons.

        A quad ``(a, b, c, d)`` becomes ``(a, b, c), (a, c, d)``; a triangle stays.

        Returns
        -------
        F : (k, 3) int64
            HM08 vertex ids.
        src : (k,) int64
            Polygon index each triangle came from.
        """
        P = self.faces[np.asarray(face_ids, dtype=np.int64)]
        ids = np.asarray(face_ids, dtype=np.int64)
        t1 = P[:, [0, 1, 2]]
        quad = P[:, 3] >= 0
        t2 = P[quad][:, [0, 2, 3]]
        F = np.empty((len(P) + int(quad.sum()), 3), dtype=np.int64)
        src = np.empty(len(F), dtype=np.int64)
        # interleave: polygon i -> its first triangle, then its second (if a quad)
        n_per = 1 + quad.astype(np.int64)
        start = np.concatenate([[0], np.cumsum(n_per)[:-1]])
        F[start] = t1
        src[start] = ids
        F[start[quad] + 1] = t2
        src[start[quad] + 1] = ids[quad]
        return F, src


def _read_text(path) -> str:
    path = Path(path)
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8") as fh:
                return fh.read()
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise SourceError(f"cannot read HM08 data file {path}: {err}") from None


def parse_obj(path) -> BaseMesh:
    """Parse the HM08 ``base.obj`` (``v``, ``g``, ``f`` records; ``vt``/``s`` ignored).

    Parameters
    ----------
    path : path-like

    Returns
    -------
    BaseMesh
    """
    text = _read_text(path)
    lines = text.split("\n")
    vlines = [ln[2:] for ln in lines if ln.startswith("v ")]
    V = np.array(" ".join(vlines).split(), dtype=np.float64)
    if V.size != 3 * len(vlines) or not vlines:
        raise MeshError(f"{path}: malformed vertex records")
    V = V.reshape(-1, 3)

    groups: list[str] = []
    gidx = -1
    fgroup: list[int] = []
    ftok: list[str] = []
    nvert: list[int] = []
    for ln in lines:
        if ln.startswith("f "):
            toks = ln.split()[1:]
            if len(toks) not in (3, 4):
                raise MeshError(f"{path}: face with {len(toks)} corners (only tris/quads)")
            if len(toks) == 3:
                toks.append("0")  # becomes -1 after 1-based -> 0-based
            ftok.extend(toks)
            nvert.append(len(toks))
            fgroup.append(gidx)
        elif ln.startswith("g "):
            name = ln[2:].strip()
            if name not in groups:
                groups.append(name)
            gidx = groups.index(name)
    if not fgroup:
        raise MeshError(f"{path}: no faces")
    # 'a/b/c' -> 'a'
    idx = np.array([t.partition("/")[0] for t in ftok], dtype=np.int64).reshape(-1, 4) - 1
    if idx.max() >= len(V) or (idx[:, :3] < 0).any():
        raise MeshError(f"{path}: face vertex index out of range")
    return BaseMesh(
        V=V,
        faces=idx,
        face_group=np.asarray(fgroup, dtype=np.int64),
        groups=tuple(groups),
    )


def parse_mirror(path, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Parse ``hm08.mirror`` (lines ``vid mirror_vid side``, side in ``l``/``r``/``m``).

    Returns
    -------
    mirror : (n,) int64
        ``mirror[i]`` is the id of the vertex mirroring ``i`` (``i`` itself on the plane).
    side : (n,) <U1
        ``"l"``, ``"r"`` or ``"m"``.
    """
    rows = _read_text(path).split()
    if len(rows) % 3:
        raise MeshError(f"{path}: malformed mirror table")
    a = np.array(rows, dtype=object).reshape(-1, 3)
    vid = a[:, 0].astype(np.int64)
    mir = a[:, 1].astype(np.int64)
    side = a[:, 2].astype("<U1")
    size = int(vid.max()) + 1 if n is None else n
    mirror = np.full(size, -1, dtype=np.int64)
    sides = np.full(size, "?", dtype="<U1")
    mirror[vid] = mir
    sides[vid] = side
    if (mirror < 0).any():
        raise MeshError(f"{path}: mirror table does not cover all {size} vertices")
    return mirror, sides


def parse_target(path) -> tuple[np.ndarray, np.ndarray]:
    """Parse a MakeHuman ``.target`` or ``.target.gz`` (lines ``vid dx dy dz``, ``#`` comments).

    Returns
    -------
    vid : (k,) int64
        HM08 vertex ids.
    D : (k, 3) float64
        Displacements, HM08 frame, decimetres.
    """
    text = _read_text(path)
    if "#" in text:
        text = "\n".join(ln.partition("#")[0] for ln in text.split("\n"))
    a = np.array(text.split(), dtype=np.float64)
    if a.size % 4:
        raise MeshError(f"{path}: malformed target (values not a multiple of 4)")
    a = a.reshape(-1, 4)
    return a[:, 0].astype(np.int64), a[:, 1:].copy()


def hm_to_canonical(P_hm: np.ndarray) -> np.ndarray:
    """HM08 (decimetres) -> canonical axes in metres (no translation).

    Parameters
    ----------
    P_hm : (k, 3) float64

    Returns
    -------
    (k, 3) float64 ``0.1 * (z, y, -x)``.
    """
    P = np.asarray(P_hm, dtype=np.float64)
    return np.stack([P[:, 2], P[:, 1], -P[:, 0]], axis=1) * DM_TO_M


def anny_data_dir(tree) -> Path:
    """``<acquired anny tree>/anny/data`` (holds ``mpfb2/`` and ``faceunits01/``)."""
    d = Path(tree) / "anny" / "data"
    if not (d / "mpfb2" / "3dobjs" / "base.obj").is_file():
        raise SourceError(f"not an unpacked anny tree (no anny/data/mpfb2/3dobjs/base.obj): {tree}")
    return d


def read_json(path) -> dict:
    return json.loads(_read_text(path))


#: the neck cut of the head: this far below the chin vertex on the base mesh (HM08
#: decimetres); shared by the generated heads and the template skin, so both cut alike
NECK_CUT_BELOW_CHIN_DM = 0.30


def head_skin_polygons(base: BaseMesh, chin_vid: int, nose_tip_vid: int) -> np.ndarray:
    """HM08 ``body`` polygons of the head, cut at the neck: the fixed selection shared by
    the generated heads and the template skin.

    Polygons whose corners all lie at ``y_hm >= y_hm(chin) - NECK_CUT_BELOW_CHIN_DM``,
    the connected part holding the nose tip.

    Returns
    -------
    (k,) int64 polygon indices into ``base.faces`` (ascending).
    """
    V = base.V
    y_cut = float(V[chin_vid, 1] - NECK_CUT_BELOW_CHIN_DM)
    body = base.group_faces("body")
    P = base.faces[body]
    cornery = np.where(P >= 0, V[np.maximum(P, 0), 1], np.inf)
    above = body[(cornery >= y_cut).all(axis=1)]
    Fs, src = base.triangulate(above)
    comp = components(Fs, len(V))
    keep = comp[Fs[:, 0]] == comp[nose_tip_vid]
    return np.unique(src[keep])
