"""Read one target head mesh from bytes and validate it (pure core: no file I/O).

The task wrapper reads the file, calls :func:`check_extension` on its name, then
:func:`parse_mesh` and :func:`validate`, and turns any :class:`MeshError` into an
``InputError`` naming the file.  Vertices are never reordered or merged here
(``process=False``); merging duplicates is the job of ``clean``.
"""

from __future__ import annotations

import io
import os

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import apply_transform, validate_mesh

SUPPORTED = (".obj", ".ply", ".stl", ".off", ".glb")

#: Fewest triangles we accept as a head surface.  Even a crude low-poly head has
#: several hundred; 100 only rejects things that are obviously not a head.
MIN_FACES = 100


def check_extension(name: str) -> str:
    """Return the lower-case file type (without dot) of ``name`` or raise.

    Parameters
    ----------
    name : str
        File name or path, e.g. ``"scan.OBJ"``.

    Returns
    -------
    str
        ``"obj"``, ``"ply"``, ``"stl"``, ``"off"`` or ``"glb"``.

    Raises
    ------
    MeshError
        If the extension is not one of :data:`SUPPORTED`.
    """
    ext = os.path.splitext(str(name))[1].lower()
    if ext not in SUPPORTED:
        shown = ext if ext else "no extension"
        raise MeshError(
            f"unsupported file type ({shown}); expected one of {', '.join(SUPPORTED)}")
    return ext[1:]


def _normalise_type(file_type: str) -> str:
    ft = str(file_type).lower().lstrip(".")
    if "." + ft not in SUPPORTED:
        raise MeshError(
            f"unsupported file type (.{ft}); expected one of {', '.join(SUPPORTED)}")
    return ft


def _scene_to_vf(scene) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate every triangle geometry of a scene with its world transform."""
    import trimesh

    Vs, Fs, offset = [], [], 0
    n_points = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry.get(geom_name)
        if geom is None:
            continue
        if isinstance(geom, trimesh.Trimesh):
            V = np.asarray(geom.vertices, dtype=np.float64)
            F = np.asarray(geom.faces, dtype=np.int64).reshape(-1, 3)
        elif isinstance(geom, trimesh.PointCloud):
            n_points += len(geom.vertices)
            continue
        else:  # paths and other non-surface geometry carry no triangles
            continue
        T = np.asarray(transform, dtype=np.float64)
        V = apply_transform(T, V)
        Vs.append(V)
        Fs.append(F + offset)
        offset += len(V)
    if not Vs:
        if n_points:
            raise MeshError(f"file has {n_points} points but no faces (a point cloud, "
                            "not a surface mesh)")
        raise MeshError("cannot read mesh data: the file holds no vertices or faces")
    return np.concatenate(Vs), np.concatenate(Fs)


def parse_mesh(data: bytes, file_type: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse mesh bytes with trimesh, without reordering or merging vertices.

    Quads and polygons are triangulated by the loader.  A GLB scene is flattened:
    every triangle geometry instance is concatenated, in scene-graph order, with
    its scene-graph transform applied.

    Parameters
    ----------
    data : bytes
        The file contents.
    file_type : str
        One of ``obj, ply, stl, off, glb`` (a leading dot is accepted).

    Returns
    -------
    V : (n, 3) float64
        Vertex positions, C-contiguous.
    F : (m, 3) int64
        Triangles, C-contiguous.  May be empty for a point cloud (see
        :func:`validate`).

    Raises
    ------
    MeshError
        For empty or unparseable bytes, and face indices out of range.
    """
    import trimesh

    ft = _normalise_type(file_type)
    if isinstance(data, str):
        data = data.encode("utf-8")
    if data is None or len(data) == 0:
        raise MeshError("file is empty (0 bytes)")
    try:
        loaded = trimesh.load(io.BytesIO(bytes(data)), file_type=ft, process=False,
                              force=None)
    except MeshError:
        raise
    except IndexError as err:
        raise MeshError(f"cannot read {ft.upper()} data: a face refers to a vertex index "
                        f"out of range ({err})") from None
    except Exception as err:  # noqa: BLE001 - any loader failure is a bad file
        msg = " ".join(str(err).split()) or type(err).__name__
        if "index" in msg.lower() and ("range" in msg.lower() or "bounds" in msg.lower()):
            raise MeshError(f"cannot read {ft.upper()} data: a face refers to a vertex "
                            f"index out of range ({msg})") from None
        raise MeshError(f"cannot read {ft.upper()} data: not a valid {ft.upper()} file "
                        f"({msg[:120]})") from None
    try:
        if isinstance(loaded, trimesh.Scene):
            V, F = _scene_to_vf(loaded)
        elif isinstance(loaded, trimesh.Trimesh):
            V = np.asarray(loaded.vertices, dtype=np.float64)
            F = np.asarray(loaded.faces, dtype=np.int64)
        elif isinstance(loaded, trimesh.PointCloud):
            V = np.asarray(loaded.vertices, dtype=np.float64)
            F = np.zeros((0, 3), dtype=np.int64)
        else:
            raise MeshError(f"cannot read {ft.upper()} data: it holds no surface mesh "
                            f"({type(loaded).__name__})")
    except MeshError:
        raise
    except Exception as err:  # noqa: BLE001
        msg = " ".join(str(err).split()) or type(err).__name__
        raise MeshError(f"cannot read {ft.upper()} data ({msg[:120]})") from None
    try:
        V = np.ascontiguousarray(np.asarray(V, dtype=np.float64).reshape(-1, 3))
        F = np.ascontiguousarray(np.asarray(F, dtype=np.int64).reshape(-1, 3))
    except (ValueError, TypeError, OverflowError) as err:  # e.g. a truncated last line
        msg = " ".join(str(err).split())
        raise MeshError(f"cannot read {ft.upper()} data: the vertices or faces are not triples "
                        f"(is the file truncated? {msg[:80]})") from None
    if len(V) == 0 and len(F) == 0:
        raise MeshError(f"cannot read {ft.upper()} data: the file holds no vertices or faces")
    return V, F


def validate(V: np.ndarray, F: np.ndarray, *, min_faces: int = MIN_FACES) -> None:
    """Check that ``(V, F)`` is a usable head surface; raise with a one-line reason.

    The rules of :func:`anatomorph.tasks.geometry.validate_mesh`, in its order: shapes,
    dtypes, vertices present, finite coordinates, faces present (not a point cloud), face
    indices in range, at least ``min_faces`` triangles, and not every triangle degenerate
    (zero area).  Degenerate *some* triangles are fine: ``clean`` removes them.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    min_faces : int
        Fewest triangles accepted (default :data:`MIN_FACES` = 100).

    Raises
    ------
    MeshError
    """
    validate_mesh(V, F, min_faces=min_faces, needs="a head surface", nondegenerate=True)


#: Default size limit (triangles): larger targets are decimated first (or refused).
MAX_FACES = 2_000_000
OVERSIZE = ("decimate", "refuse")


def decimate(V: np.ndarray, F: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric edge collapse (pymeshlab) down to at most ``target_faces`` triangles.

    Deterministic for the same input. The vertex order of the result is pymeshlab's
    (the topology changes, so there is no map back to the input vertices).

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    target_faces : int
        At most this many triangles in the result.

    Returns
    -------
    V : (n', 3) float64
    F : (m', 3) int64, ``m' <= target_faces``
    """
    import pymeshlab

    if len(F) <= target_faces:
        return V, F
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(V, dtype=np.float64),
                               face_matrix=np.asarray(F, dtype=np.int32)))
    goal = int(target_faces)
    for _ in range(3):  # the collapse may stop a little above the goal
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=goal, preservetopology=False,
                                                    qualitythr=0.3, planarquadric=True, autoclean=True)
        if ms.current_mesh().face_number() <= target_faces:
            break
        goal = max(4, int(goal * 0.98))
    m = ms.current_mesh()
    Vd = np.ascontiguousarray(m.vertex_matrix(), dtype=np.float64)
    Fd = np.ascontiguousarray(m.face_matrix(), dtype=np.int64)
    if len(Fd) > target_faces:
        raise MeshError(f"decimation stopped at {len(Fd)} triangles, above the limit of {target_faces}")
    return Vd, Fd
