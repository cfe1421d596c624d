"""User edits of ``landmarks.json`` and ``curves.json``: validate and apply (pure core).

A person may edit the two files in ``OUT/<name>/`` and run ``anatomorph rerun OUT/<name>``;
the edited file replaces the detected result, and only the steps that depend on it run
again. Positions are read in the **target's own frame and units** (the ``landmarks`` /
``points`` entries); the ``canonical`` entries are recomputed, never trusted. Every point is
put back onto the target surface (closest point); a point farther than ``max_off_surface``
(canonical metres: 0.01 = 1 cm at template size) from the surface is an error, as is an
unknown name, a malformed entry or a face id out of range. Errors name the file, the
landmark or curve, and the point.

Curves: a point may carry ``face`` + ``bary`` (a point on the surface) and/or ``xyz`` (in
``points``). If both are given and disagree, ``points`` wins (a person moved it) and the
point is re-projected; a point given only by its face id and barycentric coordinates (no
``points`` entry for it) is evaluated on the mesh. Deleting a curve deletes that
correspondence; adding a curve needs a name the template knows.
"""

from __future__ import annotations

import json
from typing import Iterable

import numpy as np

from tasks.errors import MeshError  # noqa: F401  (re-exported for callers)

#: largest distance (canonical metres) of an edited point from the target surface
MAX_OFF_SURFACE = 0.01
#: a point moved by less than this (canonical metres) counts as not edited
UNCHANGED_TOL = 1e-7


def parse_json(text: str, what: str):
    """JSON or a :class:`MeshError` naming the line and column."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise MeshError(f"{what} is not valid JSON: {e.msg} at line {e.lineno}, column {e.colno}") from None


def _apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, np.float64).reshape(-1, 3)
    return P @ T[:3, :3].T + T[:3, 3]


def closest_on_mesh(V: np.ndarray, F: np.ndarray, P: np.ndarray):
    """(distance, face, closest point, barycentric) of points ``P`` on (V, F)."""
    import igl

    P = np.ascontiguousarray(np.asarray(P, np.float64).reshape(-1, 3))
    d2, fi, C = igl.point_mesh_squared_distance(P, np.ascontiguousarray(V, np.float64),
                                                np.ascontiguousarray(F, np.int64))
    fi = np.asarray(fi, np.int64)
    C = np.asarray(C, np.float64)
    return np.sqrt(np.maximum(d2, 0.0)), fi, C, barycentric(V[F[fi]], C)


def barycentric(Tri: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Barycentric coordinates of ``P`` (m, 3) in triangles ``Tri`` (m, 3, 3)."""
    a, b, c = Tri[:, 0], Tri[:, 1], Tri[:, 2]
    v0, v1, v2 = b - a, c - a, P - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    B = np.stack([1.0 - v - w, v, w], axis=1)
    return np.clip(B, 0.0, 1.0) / np.clip(B, 0.0, 1.0).sum(1, keepdims=True).clip(1e-300)


def _finite_point(x, what: str) -> np.ndarray:
    try:
        p = np.asarray(x, np.float64)
    except (TypeError, ValueError):
        raise MeshError(f"{what}: expected [x, y, z], got {json.dumps(x)[:60]}") from None
    if p.shape != (3,) or not np.isfinite(p).all():
        raise MeshError(f"{what}: expected three finite numbers [x, y, z], got {json.dumps(x)[:60]}")
    return p


def apply_landmark_edits(detected: dict, edited: dict, V: np.ndarray, F: np.ndarray,
                         T_target_to_canonical: np.ndarray, *, what: str = "landmarks.json",
                         max_off_surface: float = MAX_OFF_SURFACE) -> tuple[dict, list[str]]:
    """The landmarks JSON with the edited positions (``edited["landmarks"]``, target frame)
    put onto the surface; ``V`` is the target mesh in the canonical frame. Returns the new
    JSON and the names that changed. A landmark missing from the edit keeps its detected
    position (delete a landmark from the file to get the detected one back)."""
    if not isinstance(edited, dict) or not isinstance(edited.get("landmarks"), dict):
        raise MeshError(f"{what}: expected an object with a \"landmarks\" object {{name: [x, y, z]}}")
    T = np.asarray(T_target_to_canonical, np.float64)
    Tinv = np.linalg.inv(T)
    names = list(detected["landmarks"])
    unknown = sorted(set(edited["landmarks"]) - set(names))
    if unknown:
        raise MeshError(f"{what}: unknown landmark {unknown[0]!r} (known: {', '.join(names)})")
    out = json.loads(json.dumps(detected))
    changed = []
    for k, x in edited["landmarks"].items():
        p = _finite_point(x, f"{what}: landmark {k!r}")
        pc = _apply(T, p)[0]
        old = np.asarray(detected["canonical"][k], np.float64)
        if np.linalg.norm(pc - old) <= UNCHANGED_TOL:
            continue
        d, fi, C, _ = closest_on_mesh(V, F, pc[None])
        if d[0] > max_off_surface:
            raise MeshError(f"{what}: landmark {k!r} at {p.tolist()} is {d[0] * 1000:.1f} mm (template "
                            f"scale) from the surface; the limit is {max_off_surface * 1000:.0f} mm")
        out["canonical"][k] = C[0].tolist()
        out["landmarks"][k] = _apply(Tinv, C[0])[0].tolist()
        out["confidence"][k] = 1.0
        out["rule"][k] = "user edit"
        out["vertex"][k] = -1
        changed.append(k)
    return out, changed


def apply_curve_edits(detected: dict, edited: dict, V: np.ndarray, F: np.ndarray,
                      T_target_to_canonical: np.ndarray, known_names: Iterable[str], *,
                      what: str = "curves.json",
                      max_off_surface: float = MAX_OFF_SURFACE) -> tuple[dict, list[str]]:
    """The curves JSON after a person's edit (see the module docstring); ``V`` is the target
    mesh in the canonical frame. Returns the new JSON and the names of curves that changed
    (added, moved or deleted)."""
    if not isinstance(edited, dict) or not isinstance(edited.get("curves"), dict):
        raise MeshError(f"{what}: expected an object with a \"curves\" object {{name: curve}}")
    T = np.asarray(T_target_to_canonical, np.float64)
    Tinv = np.linalg.inv(T)
    known = set(known_names)
    det = detected.get("curves", {})
    out_curves: dict = {}
    changed: list[str] = []
    for name, c in edited["curves"].items():
        if name not in known:
            raise MeshError(f"{what}: unknown curve {name!r} (the template has: {', '.join(sorted(known))})")
        if not isinstance(c, dict):
            raise MeshError(f"{what}: curve {name!r}: expected an object with \"points\" and/or \"face\"/\"bary\"")
        pts, faces, bary = c.get("points"), c.get("face"), c.get("bary")
        n = len(pts) if isinstance(pts, list) else len(faces) if isinstance(faces, list) else 0
        if n < 2:
            raise MeshError(f"{what}: curve {name!r} needs at least 2 points")
        if faces is not None and (not isinstance(faces, list) or bary is None or not isinstance(bary, list)
                                  or len(bary) != len(faces)):
            raise MeshError(f"{what}: curve {name!r}: \"face\" and \"bary\" must be lists of the same length")
        if pts is not None and not isinstance(pts, list):
            raise MeshError(f"{what}: curve {name!r}: \"points\" must be a list of [x, y, z]")
        P = np.zeros((n, 3))
        for i in range(n):
            have_xyz = pts is not None and i < len(pts)
            have_fb = faces is not None and i < len(faces)
            fb = None
            if have_fb:
                f = faces[i]
                if not isinstance(f, int) or isinstance(f, bool) or not 0 <= f < len(F):
                    raise MeshError(f"{what}: curve {name!r} point {i}: face id {f!r} out of range "
                                    f"(the mesh has {len(F)} faces)")
                b = np.asarray(bary[i], np.float64) if isinstance(bary[i], list) else np.full(1, np.nan)
                if b.shape != (3,) or not np.isfinite(b).all() or (b < -1e-6).any() or abs(b.sum() - 1) > 1e-4:
                    raise MeshError(f"{what}: curve {name!r} point {i}: \"bary\" must be three numbers "
                                    f">= 0 summing to 1, got {json.dumps(bary[i])[:60]}")
                fb = b @ V[F[f]]
            if have_xyz:
                P[i] = _apply(T, _finite_point(pts[i], f"{what}: curve {name!r} point {i}"))[0]
                if fb is not None and np.linalg.norm(P[i] - fb) <= 1e-6:
                    P[i] = fb
            elif fb is not None:
                P[i] = fb
            else:
                raise MeshError(f"{what}: curve {name!r} point {i} has neither xyz nor face/bary")
        d, fi, C, B = closest_on_mesh(V, F, P)
        bad = np.flatnonzero(d > max_off_surface)
        if len(bad):
            i = int(bad[0])
            raise MeshError(f"{what}: curve {name!r} point {i} is {d[i] * 1000:.1f} mm (template scale) "
                            f"off the surface; the limit is {max_off_surface * 1000:.0f} mm")
        new = {"canonical": C.tolist(), "face": fi.tolist(), "bary": B.tolist(),
               "points": _apply(Tinv, C).tolist(), "source": "user"}
        old = det.get(name)
        if old is not None and len(old.get("canonical", [])) == n and \
                np.abs(np.asarray(old["canonical"], np.float64) - C).max() <= UNCHANGED_TOL:
            out_curves[name] = old  # untouched: keep the detected entry (and its source)
        else:
            out_curves[name] = new
            changed.append(name)
    changed += sorted(set(det) - set(edited["curves"]))
    out = {k: v for k, v in detected.items() if k != "curves"}
    out["curves"] = out_curves
    return out, changed
