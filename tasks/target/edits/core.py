"""User edits of ``landmarks.json`` and ``curves.json``: validate and apply (pure core).

A person may edit the two files in ``OUT/<name>/`` and run ``anatomorph rerun OUT/<name>``;
the edited file replaces the detected result, and only the steps that depend on it run
again. Positions are read in the **target's own frame and units** (the ``landmarks`` /
``points`` entries); the ``canonical`` entries are recomputed, never trusted. Every point is
put back onto the target surface (closest point); a point farther than ``max_off_surface``
(canonical metres: 0.01 = 1 cm at template size) from the surface is an error, as is an
unknown name, a malformed entry or a face id out of range. Errors name the file, the
landmark or curve, and the point.

Curves are validated by the curves step's own ``apply_edit`` (tasks/target/curves/task.py).
``points`` is what a person edits: where a curve's ``face`` / ``bary`` / ``canonical`` lists
no longer match its ``points`` in length (a point added or deleted), those lists are
dropped and recomputed from the points (:func:`reconcile_curve_lists`).

An edit that changes nothing (every point within :data:`UNCHANGED_TOL` of the detected
one) is no edit: the edit steps then hand on the detected artifact itself, so every later
step is a cache hit.
"""

from __future__ import annotations

import json

import numpy as np

from anatomorph.tasks.errors import MeshError  # noqa: F401  (re-exported for callers)
from anatomorph.tasks.geometry import barycentric, closest_on_mesh  # noqa: F401  (used below; re-exported)
from anatomorph.tasks.geometry import apply_transform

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


def reconcile_curve_lists(edited, *, what: str = "curves.json"):
    """``edited`` (a curves JSON) with each curve's ``face`` / ``bary`` / ``canonical``
    removed where its length differs from that of ``points``, and one note per curve
    saying so. ``points`` wins because it is the list a person edits; the dropped lists
    are derived data (closest point on the mesh, the canonical frame). Anything that is
    not a curves object with list-valued entries is left for the validator to reject."""
    if not isinstance(edited, dict) or not isinstance(edited.get("curves"), dict):
        return edited, []
    out = dict(edited)
    out["curves"] = {}
    notes = []
    for name, c in edited["curves"].items():
        if isinstance(c, dict) and isinstance(c.get("points"), list):
            n = len(c["points"])
            off = [k for k in ("face", "bary", "canonical") if isinstance(c.get(k), list) and len(c[k]) != n]
            if off:
                c = {k: v for k, v in c.items() if k not in off}
                notes.append(f"{what}: curve {name!r} has {n} points but {'/'.join(off)} of another "
                             f"length; {', '.join(off)} recomputed from the points")
        out["curves"][name] = c
    return out, notes


def changed_curves(detected: dict, applied: dict) -> list[str]:
    """Names of the curves of ``applied`` that differ from ``detected`` (both curve dicts
    ``{name: {"canonical": [...], ...}}``): added, deleted, another number of points, or a
    point moved by more than :data:`UNCHANGED_TOL` (canonical metres)."""
    changed = set(detected) ^ set(applied)
    for k in set(detected) & set(applied):
        a = np.asarray(detected[k]["canonical"], np.float64)
        b = np.asarray(applied[k]["canonical"], np.float64)
        if a.shape != b.shape or float(np.abs(a - b).max(initial=0.0)) > UNCHANGED_TOL:
            changed.add(k)
    return sorted(changed)


def _apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return apply_transform(T, np.asarray(P, np.float64).reshape(-1, 3))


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
        if "rule_canonical" in out:  # the analysis checks the person's point, not the rule's
            out["rule_canonical"][k] = C[0].tolist()
        if k in out.get("agreement", {}):
            out["agreement"][k]["source"] = "user edit"
        changed.append(k)
    return out, changed
