"""A labelled development set of whole-input meshes, made by code (fixed seeds).

Every case is one mesh file as a user would hand it to ``anatomorph run`` plus its
truth, so ``bench/frames.py`` can say whether the analysis (clean -> headcut -> orient ->
landmarks) got it right, refused it, or published something wrong.

Run: ``.venv/bin/python bench/devset.py OUTDIR [--only KIND ...]``. Writes
``OUTDIR/<case>/<case>.{ply,obj,glb}`` and ``OUTDIR/<case>/truth.json``, and
``OUTDIR/index.json`` (every case's name, kind, group, file). Same seeds -> same files.
Records bench/results/devset.json / .md (bench/harness.py): the cases per kind and group
and the seconds it took.

Truth
-----
``truth.json``: ``kind``, ``group`` (``"humanoid"`` or ``"negative"``), ``expect``
(``"accept"`` or ``"refuse"``), ``file``, ``T_canonical_to_target`` (4x4 similarity or
null), ``landmarks`` ({name: [x, y, z]} in the target frame, or null), ``mm_per_unit``
(target units -> millimetres at template scale: ``1000 / s`` with ``s`` the scale of
``T_canonical_to_target``), ``judge`` (``"truth"``, ``"picture"``: no truth, look at the
renders, or ``"refuse"``), ``spec`` (how the case was made).

Canonical frame (DESIGN.md): +X forward through the nose tip, +Y up, +Z toward the
subject's right ear, metres at template size.

* HM08 cases (every humanoid kind but the shared meshes): the whole HM08 base mesh is
  deformed (MakeHuman macro targets + local targets + face units, the same linear blend
  as ``tasks.heads.core._deform_hm``, but on all 19158 vertices and without the -1..1
  range check, so caricatures can push local targets x2-3), mapped to canonical exactly
  as ``tasks.heads.core.make_head`` does (``hm_to_canonical`` minus the centre of the
  head skin's bounding box in X and Y, Z = 0 on the symmetry plane). The truth landmarks
  are computed on the head skin of that deformed body by
  ``tasks.heads.core._landmarks_canonical`` (fixed HM08 vertex ids + the geometric rules
  for head_top, side extremes, neck_start), so a bust or a full body has the very same
  18 landmarks as the head cut from it. ``T_canonical_to_target`` is the random pose
  (uniform rotation, a unit m / cm / mm / inch or an odd factor, an offset).
  Remeshing / decimation / holes / extra parts change the surface, not the truth (holes
  are kept 15 mm away from every landmark, so each landmark is still on the surface).
* ICT heads (``shared/data/ict_dev_k``): ``T_canonical_to_target =
  T_ict_cm_to_target @ diag(100 * ICT_TO_CANON.T, 1)``: canonical metres of the real
  subject (no template scaling), so landmark errors are the subject's own mm; the 14
  ``gt.json`` landmarks. The canonical origin is the ICT origin (axis and landmark
  errors do not depend on it).
* statue_igea, creature_beast: no truth; judged by picture (``bench/frames.py`` saves
  front / side renders in the frame it found).
* negatives (ellipsoid blob, torus, four-legged animal shapes, the shared cow): no
  frame; any accepted result is wrong.

Kinds and counts (default set, 59 cases): see :data:`PLAN`.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
if str(ROOT / "bench") not in sys.path:  # also when imported as bench.devset (tests/heads)
    sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.errors import MeshError  # noqa: E402
from anatomorph.tasks.heads import core as heads  # noqa: E402
from anatomorph.tasks.heads import hm08  # noqa: E402
from anatomorph.tasks.heads.shapes import animal_head_shape, animal_shape, random_pose  # noqa: E402

from _common import SHARED_DATA  # noqa: E402
DATA = SHARED_DATA
# ICT frame (cm, Y up, face +Z, subject's left +X) -> canonical axes (same as bench/orientation.py)
ICT_TO_CANON = np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])

#: units a random pose draws from: name -> target units per canonical metre
BUST_BELOW_CHIN_DM = 4.0  # bust: cut 40 cm below the chin (mid chest, well below the shoulders)
BUST_HALF_WIDTH_DM = 1.9  # ... and the arms off at |x| = 19 cm
LONG_NECK_BELOW_CHIN_DM = 1.0  # open-neck head cut 10 cm below the chin
HOLE_CLEARANCE_M = 0.015  # holes keep this far from every truth landmark
MAX_FACES = 100_000

#: (kind, number of cases, group). The first seed of a kind is 1000 * (its index + 1).
PLAN = (
    ("head_extreme", 10, "humanoid"),  # macros at their ends, big local features, random pose
    ("head_remesh", 3, "humanoid"),    # isotropic remesh 2.5-8 mm
    ("head_lowpoly", 3, "humanoid"),   # quadric decimation to ~2k / 3k / 1.5k faces
    ("bust", 4, "humanoid"),           # body cut 40 cm below the chin, arms off
    ("full_body", 4, "humanoid"),      # the whole HM08 body
    ("caricature", 4, "humanoid"),     # local targets at 2-3x their range
    ("holes", 4, "humanoid"),          # random patches removed
    ("neck", 3, "humanoid"),           # long open neck / capped neck
    ("multipart", 5, "humanoid"),      # separate eyeballs, teeth, tongue, hair shell; GLB / OBJ
    ("hair_volume", 2, "humanoid"),    # a closed 15-35 mm hair volume over the scalp and the back, eyes
    ("cartoon_body", 2, "humanoid"),   # full body shrunk 1.6-2.4x below the neck (head at template size)
    ("bust_plinth", 2, "humanoid"),    # bust standing on a cylindrical plinth (a separate part)
    ("negative_blob", 2, "negative"),  # ellipsoid blob, torus
    ("negative_animal", 2, "negative"),  # procedural four-legged shapes
    ("negative_animal_head", 2, "negative"),  # procedural animal heads (snout, ears, neck stump)
    ("shared", 7, "mixed"),            # ict_dev_0..3, statue_igea, creature_beast, animal_spot
)


# ------------------------------------------------------------------ HM08 on the whole body
class Body:
    """The HM08 data plus whole-body target access (targets read once, memoised)."""

    def __init__(self, data: heads.HeadData):
        self.data = data
        self._t: dict[str, tuple | None] = {}

    def target(self, key: str):
        """(vertex ids (k,), displacements (k, 3) dm) of a target on the whole base mesh."""
        if key not in self._t:
            folder, _, stem = key.rpartition("/")
            d = self.data.data_dir
            p = (d / "faceunits01" / "targets" / "faceunits" / f"{stem}.target"
                 if folder == "faceunits" else d / "mpfb2" / "targets" / folder / f"{stem}.target.gz")
            if p.is_file():
                vid, D = hm08.parse_target(p)
                ok = (vid >= 0) & (vid < len(self.data.base.V))
                self._t[key] = (vid[ok], D[ok])
            else:
                self._t[key] = None
        return self._t[key]


def blend_weights(data: heads.HeadData, spec: heads.Spec, *, local_gain: float = 1.0) -> dict:
    """Target key -> weight, as ``_deform_hm`` builds them; local weights times ``local_gain``
    (no range check on them: caricatures go beyond MakeHuman's -1..1)."""
    w: dict[str, float] = {}
    if spec.macros:
        w.update(heads.macro_target_weights(spec))
    for name, x in sorted(spec.targets.items()):
        if name not in data.modifiers:
            raise MeshError(f"unknown local target modifier {name!r}")
        lo, hi = data.modifiers[name]
        x = float(x) * local_gain
        if lo is None and x < 0:
            raise MeshError(f"single target {name!r} cannot take a negative weight")
        key = hi if x >= 0 else lo
        w[key] = w.get(key, 0.0) + abs(x)
    for name, x in sorted(spec.expressions.items()):
        if name not in data.expression_names:
            raise MeshError(f"unknown expression unit {name!r}")
        w[f"faceunits/{name}"] = w.get(f"faceunits/{name}", 0.0) + float(x)
    return w


def deform_body(body: Body, weights: dict) -> np.ndarray:
    """(19158, 3) deformed HM08 base vertices (HM08 frame, dm)."""
    X = body.data.base.V.copy()
    for key in sorted(weights):
        if weights[key] == 0.0:
            continue
        t = body.target(key)
        if t is None:
            continue
        np.add.at(X, t[0], weights[key] * t[1])
    return X


def canonical_body(data: heads.HeadData, X: np.ndarray) -> np.ndarray:
    """Deformed base vertices -> canonical, centred as ``make_head`` centres the head."""
    Vc = hm08.hm_to_canonical(X)
    S = Vc[data.hm08_vid[: data.n_skin]]
    C = 0.5 * (S.min(axis=0) + S.max(axis=0))
    C[2] = 0.0
    return Vc - C


def truth_landmarks(data: heads.HeadData, Vc_body: np.ndarray) -> dict:
    """The 18 landmarks (canonical) of the head cut from this body (tasks.heads rules).

    When a caricature's chin drops so far that the profile point 2 cm under it is below
    the head's neck cut, ``neck_start`` has no truth and is left out (17 landmarks)."""
    Vh = Vc_body[data.hm08_vid]
    try:
        return heads._landmarks_canonical(data, Vh)[0]
    except MeshError:
        pass
    orig = heads._profile_front_at  # the rest of the rules, without neck_start
    try:
        heads._profile_front_at = lambda *a: np.full(3, np.nan)
        lm = heads._landmarks_canonical(data, Vh)[0]
    finally:
        heads._profile_front_at = orig
    lm.pop("neck_start")
    return lm


def _compact(Fb: np.ndarray, Vb: np.ndarray):
    u, inv = np.unique(Fb, return_inverse=True)
    return Vb[u], inv.reshape(-1, 3).astype(np.int64), u


def _component_with(F: np.ndarray, n: int, vid: int) -> np.ndarray:
    comp = heads._components(F, n)
    return F[comp[F[:, 0]] == comp[vid]]


def select_polys(data: heads.HeadData, *, y_min_dm=None, half_width_dm=None) -> np.ndarray:
    """Triangles (HM08 ids) of ``body`` polygons whose corners all lie at ``y >= y_min_dm``
    and ``|x| <= half_width_dm`` on the base mesh (the part holding the nose tip)."""
    base = data.base
    ids = base.group_faces("body")
    P = base.faces[ids]
    ok = np.ones(len(ids), bool)
    V = base.V
    corner = np.maximum(P, 0)
    valid = P >= 0
    if y_min_dm is not None:
        ok &= np.where(valid, V[corner, 1] >= y_min_dm, True).all(1)
    if half_width_dm is not None:
        ok &= np.where(valid, np.abs(V[corner, 0]) <= half_width_dm, True).all(1)
    F, _ = base.triangulate(ids[ok])
    return _component_with(F, len(V), data.landmark_hm08["nose_tip"])


def group_tris(data: heads.HeadData, group: str) -> np.ndarray:
    return data.base.triangulate(data.base.group_faces(group))[0]


# ------------------------------------------------------------------ poses
def apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return np.asarray(P, np.float64) @ T[:3, :3].T + T[:3, 3]


# ------------------------------------------------------------------ specs
EXTREMES = (  # (label, macro overrides, local targets at their ends)
    ("child", dict(age=0.12), {"eyes/l-eye-scale-decr|incr": 0.8, "eyes/r-eye-scale-decr|incr": 0.8}),
    ("old", dict(age=1.0), {"nose/nose-scale-vert-decr|incr": 0.7, "ears/l-ear-scale-decr|incr": 1.0,
                            "ears/r-ear-scale-decr|incr": 1.0}),
    ("heavy", dict(weight=1.0, muscle=0.3), {"head/head-fat-decr|incr": 1.0, "neck/neck-scale-horiz-decr|incr": 1.0}),
    ("thin", dict(weight=0.0, muscle=0.0), {"head/head-fat-decr|incr": -1.0, "chin/chin-width-decr|incr": -1.0}),
    ("muscle", dict(muscle=1.0, gender=1.0), {"chin/chin-prominent-decr|incr": 1.0, "chin/chin-width-decr|incr": 1.0}),
    ("female", dict(gender=0.0), {"mouth/mouth-upperlip-volume-decr|incr": 1.0,
                                  "mouth/mouth-lowerlip-volume-decr|incr": 1.0}),
    ("male", dict(gender=1.0, age=0.8), {"nose/nose-scale-depth-decr|incr": 1.0, "nose/nose-hump-decr|incr": 1.0}),
    ("bignose", dict(), {"nose/nose-scale-vert-decr|incr": 1.0, "nose/nose-scale-horiz-decr|incr": 1.0,
                         "nose/nose-scale-depth-decr|incr": 1.0}),
    ("bigears", dict(), {"ears/l-ear-scale-decr|incr": 1.0, "ears/r-ear-scale-decr|incr": 1.0,
                         "ears/l-ear-rot-backward|forward": 1.0, "ears/r-ear-rot-backward|forward": 1.0}),
    ("bigjaw", dict(gender=1.0), {"chin/chin-height-decr|incr": 1.0, "chin/chin-width-decr|incr": 1.0,
                                  "head/head-square": 1.0, "mouth/mouth-scale-horiz-decr|incr": 1.0}),
)
#: local targets a caricature pushes beyond their range
CARICATURE_TARGETS = (
    "nose/nose-scale-vert-decr|incr", "nose/nose-scale-depth-decr|incr", "nose/nose-hump-decr|incr",
    "chin/chin-prominent-decr|incr", "chin/chin-height-decr|incr", "ears/l-ear-scale-decr|incr",
    "eyes/l-eye-scale-decr|incr", "mouth/mouth-scale-horiz-decr|incr", "head/head-scale-vert-decr|incr",
    "forehead/forehead-trans-backward|forward", "eyebrows/eyebrows-trans-down|up",
    "cheek/l-cheek-volume-decr|incr",
)


def base_spec(data: heads.HeadData, seed: int, **macros) -> heads.Spec:
    """``random_spec(seed, pose="identity")`` (random macros, locals, expressions) with
    ``macros`` overriding."""
    spec = heads.random_spec(seed, pose="identity", modifiers=data.modifiers)
    for k, v in macros.items():
        setattr(spec, k, v)
    return spec


def _mirror_pairs(targets: dict) -> dict:
    out = dict(targets)
    for k, v in targets.items():
        for a, b in (("/l-", "/r-"), ("/r-", "/l-")):
            if a in k and k.replace(a, b) not in targets:
                out[k.replace(a, b)] = v
    return dict(sorted(out.items()))


# ------------------------------------------------------------------ mesh helpers
def decimate(V, F, faces: int):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=V, face_matrix=F.astype(np.int32)))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(faces), preservenormal=True,
                                                preserveboundary=True, planarquadric=True)
    m = ms.current_mesh()
    return np.asarray(m.vertex_matrix(), np.float64), np.asarray(m.face_matrix(), np.int64)


def vertex_normals(V, F):
    N = np.zeros_like(V)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    for k in range(3):
        np.add.at(N, F[:, k], n)
    return N / (np.linalg.norm(N, axis=1, keepdims=True) + 1e-30)


def fan_cap(V, F):
    """Close every boundary loop of (V, F) with a fan from its centroid."""
    V, F = V.copy(), F.copy()
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    key = np.sort(E, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    B = E[cnt[inv.ravel()] == 1]  # directed boundary edges, as the faces run
    nxt = {int(a): int(b) for a, b in B}
    seen, add, newV = set(), [], []
    for s in sorted(nxt):
        if s in seen:
            continue
        loop, c = [], s
        while c not in seen:
            seen.add(c)
            loop.append(c)
            c = nxt.get(c, s)
        ci = len(V) + len(newV)
        newV.append(V[loop].mean(0))
        for a in range(len(loop)):  # reversed orientation of the boundary edge closes the surface
            add.append([loop[(a + 1) % len(loop)], loop[a], ci])
    return np.concatenate([V, np.array(newV).reshape(-1, 3)]), np.concatenate([F, np.array(add, np.int64)])


def remove_patches(rng, V, F, landmarks_c: dict, n: int, radius=(0.01, 0.03)):
    """Remove ``n`` roughly round patches (radius drawn in ``radius``, canonical m) whose
    centres and extents stay :data:`HOLE_CLEARANCE_M` away from every landmark."""
    L = np.array(list(landmarks_c.values()))
    keep = np.ones(len(F), bool)
    used = np.unique(F)
    placed = []
    for _ in range(200):
        if len(placed) == n:
            break
        c = V[rng.choice(used)]
        r = float(rng.uniform(*radius))
        if np.linalg.norm(L - c, axis=1).min() < r + HOLE_CLEARANCE_M:
            continue
        inside = (np.linalg.norm(V[F] - c, axis=2) < r).any(1)
        keep &= ~inside
        placed.append((c.round(4).tolist(), round(r, 4)))
    return F[keep], placed


def hair_volume(V, F, mask, thick_m, inner_m=0.002):
    """A closed hair-like volume over the skin triangles whose corners are all in
    ``mask``: an outer sheet ``thick_m`` (per vertex) and an inner sheet ``inner_m`` out
    along the vertex normals, stitched along their rim. Returns (V, F) of the shell."""
    N = vertex_normals(V, F)
    Fr = F[mask[F].all(1)]
    Vs, Fs, u = _compact(Fr, V)
    n = len(Vs)
    out = Vs + N[u] * np.asarray(thick_m)[u][:, None]
    inn = Vs + N[u] * inner_m
    E = np.concatenate([Fs[:, [0, 1]], Fs[:, [1, 2]], Fs[:, [2, 0]]])
    key = np.sort(E, 1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    B = E[cnt[inv.ravel()] == 1]
    rim = np.concatenate([np.c_[B[:, 1], B[:, 0], B[:, 0] + n], np.c_[B[:, 1], B[:, 0] + n, B[:, 1] + n]])
    return np.concatenate([out, inn]), np.concatenate([Fs, Fs[:, ::-1] + n, rim]).astype(np.int64)


# ------------------------------------------------------------------ writing
def write_case(root: Path, name: str, parts: list, fmt: str, truth: dict) -> dict:
    """Write ``parts`` ([(part name, V, F)], target frame) as one file (several parts:
    separate OBJ objects / GLB nodes) and ``truth.json``."""
    import trimesh

    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"{name}.{fmt}"
    nf = sum(len(F) for _, _, F in parts)
    if nf > MAX_FACES:
        raise MeshError(f"{name}: {nf} faces > {MAX_FACES}")
    if len(parts) == 1 and fmt in ("ply", "stl", "off"):
        trimesh.Trimesh(parts[0][1], parts[0][2], process=False).export(path)
    elif fmt == "obj":
        with open(path, "w") as f:
            f.write(f"# {name}: {len(parts)} parts\n")
            off = 1
            for pname, V, F in parts:
                f.write(f"o {pname}\n")
                f.writelines(f"v {x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in V)
                f.writelines(f"f {a + off} {b + off} {c + off}\n" for a, b, c in F)
                off += len(V)
    else:
        sc = trimesh.Scene()
        for pname, V, F in parts:
            sc.add_geometry(trimesh.Trimesh(V, F, process=False), node_name=pname, geom_name=pname)
        path.write_bytes(sc.export(file_type=fmt))
    truth = {"name": name, "file": path.name, "n_faces": int(nf),
             "parts": [p[0] for p in parts], **truth}
    (d / "truth.json").write_text(json.dumps(truth, indent=1, default=_json))
    return truth


def _json(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def _truth_hm08(kind, T, lm_c, spec, note, **extra):
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return {"kind": kind, "group": "humanoid", "expect": "accept", "judge": "truth",
            "T_canonical_to_target": T.tolist(),
            "landmarks": {k: apply(T, p).tolist() for k, p in lm_c.items()},
            "mm_per_unit": 1000.0 / s, "spec": {"spec": json.loads(spec.to_json()), "note": note, **extra}}


# ------------------------------------------------------------------ the kinds
def _hm08_body(body, spec, gain=1.0):
    data = body.data
    Vc = canonical_body(data, deform_body(body, blend_weights(data, spec, local_gain=gain)))
    return Vc, truth_landmarks(data, Vc)


def _head_parts(data, Vc):
    """Skin, left eye, right eye of the standard head selection (canonical)."""
    Vh = Vc[data.hm08_vid]
    F = data.F
    out = [("skin", *_compact(F[: data.skin_faces], Vh)[:2])]
    Fe = F[data.skin_faces:]
    comp = heads._components(Fe, len(Vh))
    for i, c in enumerate(np.unique(comp[Fe[:, 0]])):
        out.append((("eye_left", "eye_right")[i % 2], *_compact(Fe[comp[Fe[:, 0]] == c], Vh)[:2]))
    return out


def _merge(parts):
    Vs, Fs, off = [], [], 0
    for _, V, F in parts:
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)


def make_kind(body: Body, kind: str, i: int, seed: int):
    """(name, parts (canonical or target), fmt, truth) of case ``i`` of ``kind``."""
    data = body.data if body is not None else None  # the negatives need no HM08 data
    rng = np.random.default_rng(seed)
    if kind == "head_extreme":
        label, macros, loc = EXTREMES[i % len(EXTREMES)]
        spec = base_spec(data, seed, **macros)
        spec.targets = _mirror_pairs({**spec.targets, **loc})
        Vc, lm = _hm08_body(body, spec)
        parts = _head_parts(data, Vc)
        T, pose = random_pose(rng)
        fmt = ("ply", "obj", "stl", "glb", "off")[i % 5]
        V, F = _merge(parts)
        return (f"head_{label}", [("head", apply(T, V), F)], fmt,
                _truth_hm08(kind, T, lm, spec, f"{label}; pose {pose}; {fmt}"))
    if kind == "head_remesh":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        edge = (0.0025, 0.005, 0.008)[i % 3]
        Vr, Fr, nsk = heads._remesh(Vc[data.hm08_vid], data.F, edge, data.n_skin, data.skin_faces)
        lm = heads._remeshed_landmarks(lm, Vr, Fr, nsk)
        T, pose = random_pose(rng)
        return (f"head_remesh_{i}", [("head", apply(T, Vr), Fr)], "ply",
                _truth_hm08(kind, T, lm, spec, f"remesh edge {edge * 1e3:.1f} mm; pose {pose}"))
    if kind == "head_lowpoly":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        nf = (2000, 3000, 1500)[i % 3]
        parts = _head_parts(data, Vc)
        Vd, Fd = decimate(parts[0][1], parts[0][2], nf)
        V, F = _merge([("skin", Vd, Fd)] + parts[1:])
        T, pose = random_pose(rng)
        return (f"head_lowpoly_{i}", [("head", apply(T, V), F)], ("obj", "glb", "ply")[i % 3],
                _truth_hm08(kind, T, lm, spec, f"skin decimated to {len(Fd)} faces; pose {pose}"))
    if kind == "bust":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        y = data.base.V[data.landmark_hm08["chin"], 1] - BUST_BELOW_CHIN_DM
        Fb = select_polys(data, y_min_dm=y, half_width_dm=BUST_HALF_WIDTH_DM)
        parts = [("bust", *_compact(Fb, Vc)[:2])] + _head_parts(data, Vc)[1:]
        V, F = _merge(parts)
        T, pose = random_pose(rng)
        return (f"bust_{i}", [("bust", apply(T, V), F)], ("ply", "obj")[i % 2],
                _truth_hm08(kind, T, lm, spec, f"bust cut 40 cm below the chin, arms off; pose {pose}"))
    if kind == "full_body":
        spec = base_spec(data, seed, age=float(rng.uniform(0.2, 1.0)))
        Vc, lm = _hm08_body(body, spec)
        Fb = group_tris(data, "body")
        parts = [("body", *_compact(Fb, Vc)[:2])] + _head_parts(data, Vc)[1:]
        V, F = _merge(parts)
        T, pose = random_pose(rng)
        return (f"full_body_{i}", [("body", apply(T, V), F)], ("ply", "glb")[i % 2],
                _truth_hm08(kind, T, lm, spec, f"whole HM08 body + eyes; pose {pose}"))
    if kind == "caricature":
        spec = base_spec(data, seed)
        pick = rng.choice(len(CARICATURE_TARGETS), size=5, replace=False)
        spec.targets = _mirror_pairs({CARICATURE_TARGETS[j]: float(rng.choice([-1, 1]) * rng.uniform(0.6, 1.0))
                                      for j in sorted(pick)})
        gain = float(rng.uniform(2.0, 3.0))
        Vc, lm = _hm08_body(body, spec, gain)
        V, F = _merge(_head_parts(data, Vc))
        T, pose = random_pose(rng)
        return (f"caricature_{i}", [("head", apply(T, V), F)], "ply",
                _truth_hm08(kind, T, lm, spec, f"local targets x{gain:.2f}; pose {pose}", local_gain=gain))
    if kind == "holes":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        parts = _head_parts(data, Vc)
        Fs, placed = remove_patches(rng, parts[0][1], parts[0][2], lm, n=int(rng.integers(3, 7)))
        V, F = _merge([("skin", *_compact(Fs, parts[0][1])[:2])] + parts[1:])
        T, pose = random_pose(rng)
        return (f"holes_{i}", [("head", apply(T, V), F)], "ply",
                _truth_hm08(kind, T, lm, spec, f"{len(placed)} patches removed; pose {pose}", holes=placed))
    if kind == "neck":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        T, pose = random_pose(rng)
        if i % 3 == 0:  # long open neck
            y = data.base.V[data.landmark_hm08["chin"], 1] - LONG_NECK_BELOW_CHIN_DM
            parts = [("skin", *_compact(select_polys(data, y_min_dm=y), Vc)[:2])] + _head_parts(data, Vc)[1:]
            what = "open neck cut 10 cm below the chin"
        else:  # capped neck (the standard cut closed by a fan)
            parts = _head_parts(data, Vc)
            parts[0] = ("skin", *fan_cap(parts[0][1], parts[0][2]))
            what = "neck cap (fan)"
        V, F = _merge(parts)
        return (f"neck_{('open', 'capped')[min(i % 3, 1)]}_{i}", [("head", apply(T, V), F)], "ply",
                _truth_hm08(kind, T, lm, spec, f"{what}; pose {pose}"))
    if kind == "multipart":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        parts = _head_parts(data, Vc)
        extra = (("eyes", "hair"), ("eyes", "teeth", "hair"), ("eyes", "teeth", "tongue"),
                 ("hair",), ("eyes", "teeth", "tongue", "hair", "lashes"))[i % 5]
        out = [parts[0]]
        if "eyes" in extra:
            out += parts[1:]
        if "teeth" in extra:
            for g in ("helper-upper-teeth", "helper-lower-teeth"):
                out.append((g.replace("helper-", ""), *_compact(group_tris(data, g), Vc)[:2]))
        if "tongue" in extra:
            out.append(("tongue", *_compact(group_tris(data, "helper-tongue"), Vc)[:2]))
        if "lashes" in extra:
            for g in ("helper-l-eyelashes-1", "helper-l-eyelashes-2", "helper-r-eyelashes-1",
                      "helper-r-eyelashes-2"):
                out.append((g.replace("helper-", ""), *_compact(group_tris(data, g), Vc)[:2]))
        hair_mm = None
        if "hair" in extra:
            Vs, Fs = parts[0][1], parts[0][2]
            nb = lm["nose_bridge"]
            scalp = ((Vs[:, 1] > nb[1] + 0.035) & (Vs[:, 0] < nb[0] - 0.025)) | \
                    ((Vs[:, 1] > nb[1] - 0.03) & (Vs[:, 0] < nb[0] - 0.11))
            Fh = Fs[scalp[Fs].all(1)]
            hair_mm = float(rng.uniform(4, 12))
            N = vertex_normals(Vs, Fs)
            Vh, Fh2, u = _compact(Fh, Vs)
            out.append(("hair", Vh + 1e-3 * hair_mm * N[u], Fh2))
        T, pose = random_pose(rng)
        fmt = ("glb", "obj")[i % 2]
        return (f"multipart_{'_'.join(extra)}", [(n, apply(T, V), F) for n, V, F in out], fmt,
                _truth_hm08(kind, T, lm, spec, f"separate parts {', '.join(p[0] for p in out)}; pose {pose}",
                            hair_offset_mm=hair_mm))
    if kind == "hair_volume":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        parts = _head_parts(data, Vc)
        Vs, Fs = parts[0][1], parts[0][2]
        nb, ch = lm["nose_bridge"], lm["chin"]
        mask = ((Vs[:, 1] > nb[1] + 0.03) & (Vs[:, 0] < nb[0] - 0.02)) | \
               ((Vs[:, 1] > ch[1]) & (Vs[:, 0] < nb[0] - 0.105))  # scalp + the back down to the chin
        top = float(rng.uniform(0.015, 0.035))
        y = Vs[:, 1]
        thick = top * (0.5 + 0.5 * (y - y.min()) / (y.max() - y.min()))
        Vh, Fh = hair_volume(Vs, Fs, mask, thick)
        out = parts + [("hair", Vh, Fh)]
        T, pose = random_pose(rng)
        return (f"hair_volume_{i}", [(n, apply(T, V), F) for n, V, F in out], ("glb", "obj")[i % 2],
                _truth_hm08(kind, T, lm, spec, f"closed hair volume up to {top * 1e3:.0f} mm thick over the scalp "
                            f"and the back of the head, separate eyes; pose {pose}", hair_top_mm=top * 1e3))
    if kind == "cartoon_body":
        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        k = float(rng.uniform(1.6, 2.4))
        y0 = lm["chin"][1] - 0.03  # the head's neck cut
        w = np.clip((Vc[:, 1] - (y0 - 0.04)) / 0.04, 0, 1)
        w = w * w * (3 - 2 * w)  # smoothstep: 1 on the head, 0 from 4 cm below its cut
        N = np.array([lm["chin"][0] - 0.05, y0, 0.0])
        Vk = N + (Vc - N) * (1 / k + (1 - 1 / k) * w)[:, None]
        parts = [("body", *_compact(group_tris(data, "body"), Vk)[:2])] + _head_parts(data, Vk)[1:]
        V, F = _merge(parts)
        T, pose = random_pose(rng)
        return (f"cartoon_body_{i}", [("body", apply(T, V), F)], ("ply", "glb")[i % 2],
                _truth_hm08(kind, T, lm, spec, f"body below the neck shrunk 1/{k:.2f} (head unchanged); "
                            f"pose {pose}", body_shrink=k))
    if kind == "bust_plinth":
        import trimesh

        spec = base_spec(data, seed)
        Vc, lm = _hm08_body(body, spec)
        y = data.base.V[data.landmark_hm08["chin"], 1] - BUST_BELOW_CHIN_DM + 0.5 * i
        Fb = select_polys(data, y_min_dm=y, half_width_dm=BUST_HALF_WIDTH_DM)
        Vb, Fb2 = _compact(Fb, Vc)[:2]
        r, h = float(rng.uniform(0.1, 0.14)), float(rng.uniform(0.08, 0.16))
        cyl = trimesh.creation.cylinder(radius=r, height=h, sections=64)
        Vp = np.asarray(cyl.vertices)[:, [0, 2, 1]] * [1, 1, -1]  # (x, z, -y): a rotation, axis -> Y
        Vp = Vp + [Vb[:, 0].mean(), Vb[:, 1].min() - h / 2, 0.0]
        Fp = np.asarray(cyl.faces, np.int64)
        parts = [("bust", Vb, Fb2)] + _head_parts(data, Vc)[1:] + [("plinth", Vp, Fp)]
        V, F = _merge(parts)
        T, pose = random_pose(rng)
        return (f"bust_plinth_{i}", [("bust", apply(T, V), F)], "ply",
                _truth_hm08(kind, T, lm, spec, f"bust cut {BUST_BELOW_CHIN_DM * 10 - 5 * i:.0f} cm below the chin "
                            f"on a plinth r {r * 100:.0f} cm h {h * 100:.0f} cm; pose {pose}"))
    if kind == "negative_animal_head":
        V, F = animal_head_shape(rng)
        T, pose = random_pose(rng)
        return (f"neg_animal_head_{i}", [("head", apply(T, V), F)], ("ply", "glb")[i % 2],
                {"kind": kind, "group": "negative", "expect": "refuse", "judge": "refuse",
                 "T_canonical_to_target": None, "landmarks": None, "mm_per_unit": None,
                 "spec": {"note": f"procedural animal head (cranium, snout, ears, neck stump); pose {pose}"}})
    if kind == "negative_blob":
        import trimesh

        T, pose = random_pose(rng)
        if i % 2 == 0:
            m = trimesh.creation.icosphere(subdivisions=5)
            V = np.asarray(m.vertices) * [0.09, 0.12, 0.1]
            V = V * (1 + 0.05 * np.sin(7 * V[:, [1]] / 0.12) * np.cos(5 * V[:, [0]] / 0.09))
            name, what = "neg_blob", "bumpy ellipsoid"
        else:
            m = trimesh.creation.torus(major_radius=0.1, minor_radius=0.04, major_sections=96, minor_sections=48)
            V, name, what = np.asarray(m.vertices), "neg_torus", "torus"
        return (name, [("shape", apply(T, V), np.asarray(m.faces, np.int64))], "ply",
                {"kind": kind, "group": "negative", "expect": "refuse", "judge": "refuse",
                 "T_canonical_to_target": None, "landmarks": None, "mm_per_unit": None,
                 "spec": {"note": f"{what}; pose {pose}"}})
    if kind == "negative_animal":
        V, F = animal_shape(rng)
        T, pose = random_pose(rng)
        return (f"neg_animal_{i}", [("animal", apply(T, V), F)], ("ply", "obj")[i % 2],
                {"kind": kind, "group": "negative", "expect": "refuse", "judge": "refuse",
                 "T_canonical_to_target": None, "landmarks": None, "mm_per_unit": None,
                 "spec": {"note": f"procedural four-legged shape (smooth union of ellipsoids and "
                                  f"capsules, marching cubes); pose {pose}"}})
    raise MeshError(f"unknown kind {kind!r}")


def shared_cases(root: Path) -> list[dict]:
    """The meshes of shared/data, copied, with the truth they have."""
    out = []
    if not DATA.exists():
        return out
    for k in range(4):
        d = DATA / f"ict_dev_{k}"
        if not (d / "gt.json").exists():
            continue
        gt = json.loads((d / "gt.json").read_text())
        Tict = np.asarray(gt["T_ict_cm_to_target"], np.float64)
        A = np.eye(4)
        A[:3, :3] = 100.0 * ICT_TO_CANON.T  # canonical metres -> ICT cm
        T = Tict @ A
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        out.append(_copy_shared(root, d, f"ict_dev_{k}", {
            "kind": "real_head", "group": "humanoid", "expect": "accept", "judge": "truth",
            "T_canonical_to_target": T.tolist(), "landmarks": gt["landmarks"], "mm_per_unit": 1000.0 / s,
            "spec": {"note": "ICT-FaceKit head (shared/data); truth from gt.json; canonical = the "
                             "subject's own metres"}}))
    for name, kind in (("statue_igea", "statue"), ("creature_beast", "creature")):
        if (DATA / name).exists():
            out.append(_copy_shared(root, DATA / name, name, {
                "kind": kind, "group": "humanoid", "expect": "accept", "judge": "picture",
                "T_canonical_to_target": None, "landmarks": None, "mm_per_unit": None,
                "spec": {"note": "no truth; judged by picture (shared/data)"}}))
    if (DATA / "animal_spot").exists():
        out.append(_copy_shared(root, DATA / "animal_spot", "animal_spot", {
            "kind": "negative_shared", "group": "negative", "expect": "refuse", "judge": "refuse",
            "T_canonical_to_target": None, "landmarks": None, "mm_per_unit": None,
            "spec": {"note": "a cow (Spot, shared/data): must be refused"}}))
    return out


def _copy_shared(root, src, name, truth):
    d = root / name
    d.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src / "target.ply", d / f"{name}.ply")
    truth = {"name": name, "file": f"{name}.ply", "source": str(src), **truth}
    (d / "truth.json").write_text(json.dumps(truth, indent=1))
    return truth


def load_body(anny_tree=None) -> Body:
    from anatomorph.tasks.sources.core import acquire

    if anny_tree is None:
        from anatomorph.tasks.store import default_root
        cache = str(default_root())
        anny_tree = acquire("anny", Path(cache) / "sources")
    return Body(heads.load_head_data(anny_tree))


def build(root: Path, only=None, body: Body | None = None, log=print) -> list[dict]:
    """Write the whole set (or the kinds in ``only``) under ``root``; returns the truths."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    body = body or load_body()
    index = []
    for j, (kind, n, _group) in enumerate(PLAN):
        if only and kind not in only:
            continue
        if kind == "shared":
            index += shared_cases(root)
            continue
        for i in range(n):
            name, parts, fmt, truth = make_kind(body, kind, i, seed=1000 * (j + 1) + i)
            if any(t["name"] == name for t in index):
                name = f"{name}_{i}"
            index.append(write_case(root, name, parts, fmt, truth))
            log(f"{name:<32} {kind:<16} {index[-1]['n_faces']:>7} faces  {fmt}  {truth['spec']['note']}")
    (root / "index.json").write_text(json.dumps(
        [{k: t[k] for k in ("name", "kind", "group", "expect", "judge", "file")} for t in index], indent=1))
    return index


def render_truth(root: Path, name: str, png: Path) -> None:
    """Front / side render of a written case in its true canonical frame (its target frame
    when it has none), truth landmarks marked: a look at what the truth claims."""
    from anatomorph.tasks.target.ingest.core import parse_mesh
    from anatomorph.tasks.previews.landmarks import render_landmarks

    t = json.loads((root / name / "truth.json").read_text())
    path = root / name / t["file"]
    V, F = parse_mesh(path.read_bytes(), path.suffix[1:])
    L = {}
    if t["T_canonical_to_target"] is not None:
        Ti = np.linalg.inv(np.asarray(t["T_canonical_to_target"]))
        V = apply(Ti, V)
        L = {k: apply(Ti, p) for k, p in (t["landmarks"] or {}).items()}
    render_landmarks(V, F, L, png, title=f"{name} (truth frame)", dpi=70)


def main(argv=None) -> int:
    import time
    from collections import Counter

    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="folder to write the cases into")
    ap.add_argument("--only", nargs="*", default=None, help="kinds to write (default: all)")
    ap.add_argument("--png", nargs="*", default=None, metavar="CASE",
                    help="only render these written cases in their truth frame to OUT/png/")
    a = ap.parse_args(argv)
    if a.png is not None:
        (Path(a.out) / "png").mkdir(parents=True, exist_ok=True)
        for name in a.png:
            render_truth(Path(a.out), name, Path(a.out) / "png" / f"{name}.png")
        return 0
    res = Result("devset").tee()
    t0 = time.perf_counter()
    idx = build(Path(a.out), a.only)
    print(f"{len(idx)} cases in {a.out}")
    res.figures = {"cases": len(idx), "only": a.only, "seconds": round(time.perf_counter() - t0, 1),
                   "kinds": dict(Counter(t.get("kind") for t in idx)),
                   "groups": dict(Counter(t.get("group") for t in idx))}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
