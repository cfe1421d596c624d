"""Varied test heads from the MakeHuman HM08 base mesh and its shape targets.

A :class:`Spec` (MakeHuman macros, local targets, expression units, pose, units,
optional remesh) turns into a :class:`Head` with known ground-truth landmarks.

Frames
------
HM08 is decimetres, +Y up, +Z forward, +X = character's left. The canonical frame
(DESIGN.md) is metres, +X forward, +Y up, +Z = the subject's right ear::

    canonical = 0.1 * (z_hm, y_hm, -x_hm) - C

``C`` is chosen per head: the X and Y of the centre of the bounding box of that head's
skin (so the head centre is near 0 whatever the macros do to body height), and Z = 0
exactly, so HM08's symmetry plane x_hm = 0 stays the plane Z = 0. The target frame is
``target = T_canonical_to_target @ [canonical, 1]`` with
``T = [[s R, offset], [0, 1]]``, ``s = spec.scale * {m: 1, cm: 100, mm: 1000}[unit]``.

The head
--------
``body`` polygons whose vertices all lie above a horizontal neck-cut plane
(``y_hm >= y_hm(chin) - NECK_CUT_BELOW_CHIN_DM`` on the base mesh, largest connected
part), i.e. one fixed set of HM08 vertex ids for every head, plus the two eyeball
helpers (``helper-l-eye``, ``helper-r-eye``) as separate closed components.
``Head.hm08_vid`` maps every head vertex back to its HM08 id.

Data loading (the only file I/O) is in :func:`load_head_data`; targets are read
lazily and memoised on the :class:`HeadData` object.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.geometry import closest_on_mesh, components as _components, \
    plane_section_z0 as _plane_section, profile_front_at as _profile_front_at

from anatomorph.tasks.errors import MeshError, SourceError
from anatomorph.tasks.heads import hm08
from anatomorph.tasks.heads.hm08 import NECK_CUT_BELOW_CHIN_DM, head_skin_polygons
from anatomorph.tasks.landmark_defs import LANDMARK_NAMES, NECK_DROP_M

__all__ = [
    "LANDMARK_NAMES",
    "UNITS",
    "Spec",
    "Head",
    "HeadData",
    "load_head_data",
    "macro_target_weights",
    "make_head",
    "random_spec",
    "NEUTRAL_SPEC",
    "DEMO_SPEC",
]

GEOMETRIC_LANDMARKS = ("head_top", "neck_start", "side_extreme_left", "side_extreme_right")
UNITS = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
HEAD_TARGET_FOLDERS = (
    "head", "nose", "chin", "mouth", "ears", "eyes", "eyebrows", "forehead", "cheek", "neck",
)
_LANDMARK_JSON = template_file("hm08_landmarks.json")

# suffix pairs of MakeHuman "min|max" modifiers (negative weight -> min target)
_OPPOSITES = (
    ("decr", "incr"), ("down", "up"), ("backward", "forward"), ("in", "out"),
    ("compress", "uncompress"), ("concave", "convex"), ("less", "more"),
    ("close", "far"), ("convex", "concave"), ("moveup", "movedown"),
)


# --------------------------------------------------------------------------- spec
@dataclasses.dataclass
class Spec:
    """Everything that determines a generated head (JSON-serialisable).

    Attributes
    ----------
    gender, age, muscle, weight, height, proportions : float
        MakeHuman macros in 0..1 (0.5 = average; gender 0 female, 1 male; age 0 = 1 y,
        0.1875 = 11 y, 0.5 = 25 y, 1 = 90 y).
    african, asian, caucasian : float
        Race weights (normalised to sum 1).
    macros : bool
        False: no macro targets at all (the exact HM08 base shape; see NEUTRAL_SPEC).
    targets : dict str -> float
        Local modifiers ``"<folder>/<base>-<min>|<max>"`` with weight in -1..1
        (negative applies the ``min`` target), or single targets ``"<folder>/<name>"``
        with weight 0..1. See :attr:`HeadData.modifiers`.
    expressions : dict str -> float
        Face units (``faceunits01``; e.g. ``"jawOpen"``) with weight 0..1.
    rotation : 3x3 nested list
        Pose rotation (canonical -> target), det +1.
    scale : float
        Isotropic scale factor applied on top of ``unit``.
    unit : str
        ``"m"``, ``"cm"`` or ``"mm"``: units of the target frame.
    offset : list of 3 float
        Translation in target units.
    remesh_edge : float or None
        Isotropic remesh to this edge length (canonical metres, i.e. before scale).
    seed : int
        Seed that produced this spec (0 for hand-written specs).
    """

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5
    african: float = 1.0 / 3.0
    asian: float = 1.0 / 3.0
    caucasian: float = 1.0 / 3.0
    macros: bool = True
    targets: dict = dataclasses.field(default_factory=dict)
    expressions: dict = dataclasses.field(default_factory=dict)
    rotation: list = dataclasses.field(default_factory=lambda: np.eye(3).tolist())
    scale: float = 1.0
    unit: str = "m"
    offset: list = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])
    remesh_edge: float | None = None
    seed: int = 0

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "Spec":
        return cls(**json.loads(text))

    def transform(self) -> np.ndarray:
        """(4, 4) float64 similarity canonical -> target."""
        if self.unit not in UNITS:
            raise MeshError(f"unknown unit {self.unit!r} (use one of {', '.join(UNITS)})")
        R = np.asarray(self.rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-9) \
                or np.linalg.det(R) < 0:
            raise MeshError("spec.rotation is not a proper 3x3 rotation")
        s = float(self.scale) * UNITS[self.unit]
        if not (s > 0 and math.isfinite(s)):
            raise MeshError(f"spec.scale must be positive and finite, got {self.scale}")
        T = np.eye(4)
        T[:3, :3] = s * R
        T[:3, 3] = np.asarray(self.offset, dtype=np.float64)
        return T


NEUTRAL_SPEC = Spec(macros=False)

#: the built-in demo head: a middle-aged, slightly heavy man, mild smile.
DEMO_SPEC = Spec(
    gender=0.85,
    age=0.62,
    muscle=0.6,
    weight=0.62,
    african=0.15,
    asian=0.15,
    caucasian=0.70,
    targets={
        "nose/nose-scale-vert-decr|incr": 0.35,
        "nose/nose-hump-decr|incr": 0.4,
        "nose/nose-point-width-decr|incr": 0.2,
        "chin/chin-prominent-decr|incr": 0.35,
        "head/head-square": 0.4,
        "mouth/mouth-scale-horiz-decr|incr": 0.15,
        "forehead/forehead-scale-vert-decr|incr": 0.2,
        "eyebrows/eyebrows-trans-down|up": 0.2,
    },
    expressions={"mouthSmileLeft": 0.35, "mouthSmileRight": 0.35, "browInnerUp": 0.2},
    unit="mm",
)


# --------------------------------------------------------------------------- data
@dataclasses.dataclass
class HeadData:
    """Parsed HM08 data shared by every head (build once with :func:`load_head_data`).

    Attributes
    ----------
    base : hm08.BaseMesh
    mirror : (N,) int64
        HM08 mirror table (``mirror[i]`` mirrors vertex ``i``).
    side : (N,) <U1
    hm08_vid : (n,) int64
        HM08 id of every head vertex (skin first, then left eye, right eye).
    F : (m, 3) int64
        Head triangles, head vertex indices.
    n_skin : int
        Vertices ``[0, n_skin)`` are skin; the eyes follow.
    skin_faces : int
        Triangles ``[0, skin_faces)`` are skin.
    landmark_hm08 : dict str -> int
        Fixed-id landmarks (HM08 ids).
    landmark_info : dict
        The parsed ``templates/hm08_landmarks.json``.
    modifiers : dict str -> (min_target or None, max_target)
        Local modifiers available (target keys ``"<folder>/<file stem>"``).
    expression_names : tuple of str
    """

    base: hm08.BaseMesh
    mirror: np.ndarray
    side: np.ndarray
    hm08_vid: np.ndarray
    F: np.ndarray
    n_skin: int
    skin_faces: int
    landmark_hm08: dict
    landmark_info: dict
    modifiers: dict
    expression_names: tuple
    data_dir: Path
    neck_cut_y_hm: float
    _local: np.ndarray = dataclasses.field(repr=False, default=None)
    _cache: dict = dataclasses.field(repr=False, default_factory=dict)

    def target(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """Target restricted to the head: (head vertex indices (k,), displacements (k, 3) dm).

        ``key`` is ``"<folder>/<stem>"`` under ``mpfb2/targets`` (e.g.
        ``"macrodetails/universal-male-young-averagemuscle-averageweight"``) or
        ``"faceunits/<name>"``. Returns ``None`` when the file does not exist.
        """
        if key in self._cache:
            return self._cache[key]
        folder, _, stem = key.rpartition("/")
        if folder == "faceunits":
            path = self.data_dir / "faceunits01" / "targets" / "faceunits" / f"{stem}.target"
        else:
            path = self.data_dir / "mpfb2" / "targets" / folder / f"{stem}.target.gz"
        if not path.is_file():
            self._cache[key] = None
            return None
        vid, D = hm08.parse_target(path)
        ok = (vid >= 0) & (vid < len(self._local))
        vid, D = vid[ok], D[ok]
        loc = self._local[vid]
        keep = loc >= 0
        res = (loc[keep], D[keep])
        self._cache[key] = res
        return res


def _scan_modifiers(mpfb: Path) -> dict:
    mods: dict[str, tuple] = {}
    for folder in HEAD_TARGET_FOLDERS:
        d = mpfb / "targets" / folder
        if not d.is_dir():
            continue
        stems = sorted(p.name[: -len(".target.gz")] for p in d.glob("*.target.gz"))
        used: set[str] = set()
        for stem in stems:
            base, _, suf = stem.rpartition("-")
            for lo, hi in _OPPOSITES:
                if suf == lo and f"{base}-{hi}" in stems:
                    mods[f"{folder}/{base}-{lo}|{hi}"] = (f"{folder}/{stem}", f"{folder}/{base}-{hi}")
                    used.update({stem, f"{base}-{hi}"})
        for stem in stems:
            if stem not in used:
                mods[f"{folder}/{stem}"] = (None, f"{folder}/{stem}")
    return dict(sorted(mods.items()))


def load_head_data(anny_tree, *, landmarks_json=None) -> HeadData:
    """Parse the HM08 base mesh and build the fixed head selection.

    Parameters
    ----------
    anny_tree : path-like
        Folder returned by ``tasks.sources.core.acquire("anny", root)``.
    landmarks_json : path-like, optional
        Landmark table (default ``templates/hm08_landmarks.json``).
    """
    data_dir = hm08.anny_data_dir(anny_tree)
    mpfb = data_dir / "mpfb2"
    base = hm08.parse_obj(mpfb / "3dobjs" / "base.obj")
    mirror, side = hm08.parse_mirror(mpfb / "mesh_metadata" / "hm08.mirror", len(base.V))
    info = json.loads(Path(landmarks_json or _LANDMARK_JSON).read_text(encoding="utf-8"))
    lm = {k: int(v["hm08_vid"]) for k, v in info["landmarks"].items() if "hm08_vid" in v}
    V = base.V

    # --- neck cut: fixed on the base mesh
    y_cut = float(V[lm["chin"], 1] - NECK_CUT_BELOW_CHIN_DM)
    Fs, _ = base.triangulate(head_skin_polygons(base, lm["chin"], lm["nose_tip"]))
    skin_vid = np.unique(Fs)
    parts = [skin_vid]
    tris = [Fs]
    for g in ("helper-l-eye", "helper-r-eye"):
        Fe, _ = base.triangulate(base.group_faces(g))
        parts.append(np.unique(Fe))
        tris.append(Fe)
    hm08_vid = np.concatenate(parts)
    if len(np.unique(hm08_vid)) != len(hm08_vid):
        raise MeshError("HM08 eye helpers share vertices with the skin")
    local = np.full(len(V), -1, dtype=np.int64)
    local[hm08_vid] = np.arange(len(hm08_vid))
    F = local[np.concatenate(tris)]
    for name, vid in lm.items():
        if local[vid] < 0 or local[vid] >= len(skin_vid):
            raise MeshError(f"landmark {name} (HM08 vertex {vid}) is not on the head skin")
    fu = data_dir / "faceunits01" / "targets" / "faceunits"
    expr = tuple(sorted(p.name[: -len(".target")] for p in fu.glob("*.target")))
    return HeadData(
        base=base, mirror=mirror, side=side, hm08_vid=hm08_vid, F=F,
        n_skin=len(skin_vid), skin_faces=len(Fs), landmark_hm08=lm,
        landmark_info=info, modifiers=_scan_modifiers(mpfb), expression_names=expr,
        data_dir=data_dir, neck_cut_y_hm=y_cut, _local=local,
    )


# --------------------------------------------------------------------------- macros
def _age_weights(a: float) -> dict:
    # MakeHuman 1.1 human.py _setAgeVals
    if a < 0.5:
        young = max(0.0, (a - 0.1875) * 3.2)
        return {
            "baby": max(0.0, 1.0 - a * 5.333),
            "child": max(0.0, min(1.0, 5.333 * a) - young),
            "young": young,
            "old": 0.0,
        }
    old = max(0.0, a * 2.0 - 1.0)
    return {"baby": 0.0, "child": 0.0, "young": 1.0 - old, "old": old}


def _three(v: float, lo: str, avg: str, hi: str) -> dict:
    # MakeHuman muscle/weight: min..average..max, piecewise linear about 0.5
    if v < 0.5:
        w_lo = 1.0 - 2.0 * v
        return {lo: w_lo, avg: 1.0 - w_lo, hi: 0.0}
    w_hi = 2.0 * v - 1.0
    return {lo: 0.0, avg: 1.0 - w_hi, hi: w_hi}


def macro_target_weights(spec: Spec) -> dict[str, float]:
    """Weights of the macrodetails targets, MakeHuman's linear-blend rules.

    ``universal-{gender}-{age}-{muscle}-{weight}``: product of the four factor weights;
    ``{race}-{gender}-{age}``: race x gender x age; ``proportions/...-{ideal|uncommon}
    proportions`` and ``height/...-{min|max}height``: the universal weight times the
    proportion / height factor (0 at 0.5). Zero weights are dropped. Keys are
    ``"macrodetails[/sub]/<stem>"``.
    """
    for k in ("gender", "age", "muscle", "weight", "height", "proportions"):
        v = getattr(spec, k)
        if not (0.0 <= v <= 1.0):
            raise MeshError(f"spec.{k} must be in 0..1, got {v}")
    gender = {"female": 1.0 - spec.gender, "male": spec.gender}
    age = _age_weights(float(spec.age))
    muscle = _three(float(spec.muscle), "minmuscle", "averagemuscle", "maxmuscle")
    weight = _three(float(spec.weight), "minweight", "averageweight", "maxweight")
    race = np.array([spec.african, spec.asian, spec.caucasian], dtype=np.float64)
    if (race < 0).any() or race.sum() <= 0:
        raise MeshError("spec race weights must be >= 0 and not all 0")
    race = dict(zip(("african", "asian", "caucasian"), race / race.sum()))
    p = float(spec.proportions)
    prop = {"idealproportions": max(0.0, 2 * p - 1), "uncommonproportions": max(0.0, 1 - 2 * p)}
    h = float(spec.height)
    height = {"maxheight": max(0.0, 2 * h - 1), "minheight": max(0.0, 1 - 2 * h)}
    out: dict[str, float] = {}
    for g, wg in gender.items():
        for a, wa in age.items():
            for r, wr in race.items():
                out[f"macrodetails/{r}-{g}-{a}"] = wr * wg * wa
            for m, wm in muscle.items():
                for w, ww in weight.items():
                    u = wg * wa * wm * ww
                    out[f"macrodetails/universal-{g}-{a}-{m}-{w}"] = u
                    for pk, wp in prop.items():
                        out[f"macrodetails/proportions/{g}-{a}-{m}-{w}-{pk}"] = u * wp
                    for hk, wh in height.items():
                        out[f"macrodetails/height/{g}-{a}-{m}-{w}-{hk}"] = u * wh
    return {k: v for k, v in sorted(out.items()) if v > 0.0}


# --------------------------------------------------------------------------- head
@dataclasses.dataclass
class Head:
    """A generated head in the target frame.

    Attributes
    ----------
    V : (n, 3) float64
        Vertices, target frame and units.
    F : (m, 3) int64
    hm08_vid : (n,) int64
        HM08 vertex id of each vertex (-1 after remeshing).
    landmarks : dict str -> (3,) float64
        Ground truth, target frame.
    landmark_vid : dict str -> int
        Head vertex index of a landmark, or -1 (geometric points; after remeshing).
    T_canonical_to_target : (4, 4) float64
    spec : Spec
    n_skin : int
        Vertices ``[0, n_skin)`` are skin, the rest eyeballs (``-1``: unknown, remeshed).
    """

    V: np.ndarray
    F: np.ndarray
    hm08_vid: np.ndarray
    landmarks: dict
    landmark_vid: dict
    T_canonical_to_target: np.ndarray
    spec: Spec
    n_skin: int

    def canonical(self) -> np.ndarray:
        """(n, 3) float64 vertices mapped back to the canonical frame."""
        T = self.T_canonical_to_target
        A = T[:3, :3]
        return np.linalg.solve(A, (self.V - T[:3, 3]).T).T


def _deform_hm(data: HeadData, spec: Spec) -> np.ndarray:
    X = data.base.V[data.hm08_vid].copy()
    weights: dict[str, float] = {}
    if spec.macros:
        weights.update(macro_target_weights(spec))
    for name, w in sorted(spec.targets.items()):
        if name not in data.modifiers:
            raise MeshError(f"unknown local target modifier {name!r}")
        lo, hi = data.modifiers[name]
        w = float(w)
        if not (-1.0 <= w <= 1.0) or (lo is None and w < 0):
            raise MeshError(f"local target {name!r}: weight {w} out of range")
        key = hi if w >= 0 else lo
        weights[key] = weights.get(key, 0.0) + abs(w)
    for name, w in sorted(spec.expressions.items()):
        if name not in data.expression_names:
            raise MeshError(f"unknown expression unit {name!r}")
        if not (0.0 <= float(w) <= 1.0):
            raise MeshError(f"expression {name!r}: weight {w} out of 0..1")
        weights[f"faceunits/{name}"] = weights.get(f"faceunits/{name}", 0.0) + float(w)
    for key in sorted(weights):
        w = weights[key]
        if w == 0.0:
            continue
        t = data.target(key)
        if t is None:
            continue  # MakeHuman ignores combinations without a target file (e.g. baby proportions)
        loc, D = t
        np.add.at(X, loc, w * D)
    return X


def _landmarks_canonical(data: HeadData, Vc: np.ndarray) -> tuple[dict, dict]:
    ns = data.n_skin
    Fs = data.F[: data.skin_faces]
    local = data._local
    pos: dict[str, np.ndarray] = {}
    vid: dict[str, int] = {}
    for name, hv in data.landmark_hm08.items():
        i = int(local[hv])
        pos[name] = Vc[i].copy()
        vid[name] = i
    geo, gvid = _geometric_landmarks(Vc[:ns], Fs, pos["chin"])
    pos.update(geo)
    vid.update(gvid)
    return {k: pos[k] for k in LANDMARK_NAMES}, {k: vid[k] for k in LANDMARK_NAMES}


def _geometric_landmarks(Vs: np.ndarray, Fs: np.ndarray, chin: np.ndarray) -> tuple[dict, dict]:
    """The rule-defined landmarks (``GEOMETRIC_LANDMARKS``) of the skin ``Vs, Fs``.

    They are defined by the mesh itself, so a remeshed head has them on its own skin:
    taking them from the skin before remeshing would measure the remesh (it rounds the ear
    rims by millimetres), not a landmark rule."""
    pos: dict[str, np.ndarray] = {}
    vid: dict[str, int] = {}
    # head_top: highest point of the skin on the symmetry plane Z = 0
    S = _plane_section(Vs, Fs)
    top = S[np.argmax(S[:, 1])]
    on = np.flatnonzero((Vs == top).all(axis=1))
    pos["head_top"], vid["head_top"] = top, int(on[0]) if len(on) else -1
    # side extremes: left-/right-most skin vertices above the chin (left = -Z)
    above = np.flatnonzero(Vs[:, 1] > chin[1])
    il = int(above[np.argmin(Vs[above, 2])])
    ir = int(above[np.argmax(Vs[above, 2])])
    pos["side_extreme_left"], vid["side_extreme_left"] = Vs[il].copy(), il
    pos["side_extreme_right"], vid["side_extreme_right"] = Vs[ir].copy(), ir
    # neck_start: front profile point NECK_DROP_M below the chin
    pos["neck_start"] = _profile_front_at(Vs, Fs, chin[1] - NECK_DROP_M)
    vid["neck_start"] = -1
    return pos, vid


def _remeshed_landmarks(lm: dict, Vc: np.ndarray, F: np.ndarray, n_skin: int) -> dict:
    """The landmarks of a remeshed head: fixed ones at the closest point of the new skin
    (a landmark is a surface point; the HM08 vertex itself may lie a fraction of the edge
    length off the new surface), geometric ones by their rules on the new skin."""
    Fs = F[(F < n_skin).all(axis=1)]
    Vs = Vc[:n_skin]
    fixed = [k for k in lm if k not in GEOMETRIC_LANDMARKS]
    _, _, C, _ = closest_on_mesh(Vs, Fs, np.array([lm[k] for k in fixed]))
    out = {k: np.asarray(c, np.float64) for k, c in zip(fixed, C)}
    geo, _ = _geometric_landmarks(Vs, Fs, out["chin"])
    out.update(geo)
    return {k: out[k] for k in LANDMARK_NAMES if k in lm}


def _remesh(V: np.ndarray, F: np.ndarray, edge: float, n_skin: int, skin_faces: int):
    import pymeshlab

    outV, outF, nsk = [], [], 0
    pieces = [(V[:n_skin], F[:skin_faces])]
    # eyes: remesh each eyeball on its own
    Fe = F[skin_faces:]
    comp = _components(Fe, len(V))
    for c in np.unique(comp[Fe[:, 0]]):
        f = Fe[comp[Fe[:, 0]] == c]
        u, inv = np.unique(f, return_inverse=True)
        pieces.append((V[u], inv.reshape(-1, 3)))
    off = 0
    for k, (v, f) in enumerate(pieces):
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
        ms.meshing_isotropic_explicit_remeshing(
            iterations=6, targetlen=pymeshlab.PureValue(edge), featuredeg=180.0,
        )
        m = ms.current_mesh()
        vv = np.asarray(m.vertex_matrix(), dtype=np.float64)
        ff = np.asarray(m.face_matrix(), dtype=np.int64)
        used = np.unique(ff)
        remap = np.full(len(vv), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        outV.append(vv[used])
        outF.append(remap[ff] + off)
        off += len(used)
        if k == 0:
            nsk = len(used)
    return np.concatenate(outV), np.concatenate(outF), nsk


def make_head(data: HeadData, spec: Spec) -> Head:
    """Build the head described by ``spec``.

    Parameters
    ----------
    data : HeadData
    spec : Spec

    Returns
    -------
    Head
        Vertices in the target frame; landmarks computed in the canonical frame (on the
        remeshed skin when ``spec.remesh_edge`` is set, see :func:`_remeshed_landmarks`)
        and mapped with ``T_canonical_to_target``.
    """
    T = spec.transform()
    X = _deform_hm(data, spec)
    Vc = hm08.hm_to_canonical(X)
    S = Vc[: data.n_skin]
    C = 0.5 * (S.min(axis=0) + S.max(axis=0))
    C[2] = 0.0
    Vc -= C
    lm, lvid = _landmarks_canonical(data, Vc)
    F = data.F.copy()
    hvid = data.hm08_vid.copy()
    n_skin = data.n_skin
    if spec.remesh_edge is not None:
        edge = float(spec.remesh_edge)
        if not (edge > 0):
            raise MeshError(f"spec.remesh_edge must be > 0, got {edge}")
        Vc, F, n_skin = _remesh(Vc, F, edge, data.n_skin, data.skin_faces)
        lm = _remeshed_landmarks(lm, Vc, F, n_skin)
        hvid = np.full(len(Vc), -1, dtype=np.int64)
        lvid = {k: -1 for k in lvid}
    A, t = T[:3, :3], T[:3, 3]
    V = Vc @ A.T + t
    lm_t = {k: p @ A.T + t for k, p in lm.items()}
    return Head(V=V, F=F, hm08_vid=hvid, landmarks=lm_t, landmark_vid=lvid,
                T_canonical_to_target=T, spec=spec, n_skin=n_skin)


# --------------------------------------------------------------------------- random
def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    # uniform on SO(3): normalised Gaussian quaternion
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


#: local modifiers random heads draw from (symmetric l-/r- pairs get the same weight)
RANDOM_MODIFIERS = (
    "head/head-scale-vert-decr|incr", "head/head-scale-horiz-decr|incr",
    "head/head-scale-depth-decr|incr", "head/head-fat-decr|incr", "head/head-oval",
    "head/head-round", "head/head-square", "head/head-triangular",
    "nose/nose-scale-vert-decr|incr", "nose/nose-scale-horiz-decr|incr",
    "nose/nose-scale-depth-decr|incr", "nose/nose-hump-decr|incr",
    "nose/nose-point-width-decr|incr", "nose/nose-trans-down|up",
    "nose/nose-nostrils-width-decr|incr", "nose/nose-flaring-decr|incr",
    "chin/chin-prominent-decr|incr", "chin/chin-width-decr|incr",
    "chin/chin-height-decr|incr", "mouth/mouth-scale-horiz-decr|incr",
    "mouth/mouth-scale-vert-decr|incr", "mouth/mouth-trans-down|up",
    "mouth/mouth-upperlip-volume-decr|incr", "mouth/mouth-lowerlip-volume-decr|incr",
    "forehead/forehead-scale-vert-decr|incr", "forehead/forehead-trans-backward|forward",
    "eyebrows/eyebrows-trans-down|up", "eyebrows/eyebrows-angle-down|up",
    "ears/l-ear-scale-decr|incr", "ears/r-ear-scale-decr|incr",
    "ears/l-ear-rot-backward|forward", "ears/r-ear-rot-backward|forward",
    "eyes/l-eye-scale-decr|incr", "eyes/r-eye-scale-decr|incr",
    "cheek/l-cheek-volume-decr|incr", "cheek/r-cheek-volume-decr|incr",
    "neck/neck-scale-horiz-decr|incr",
)
RANDOM_EXPRESSIONS = (
    "mouthSmileLeft", "mouthSmileRight", "browInnerUp", "browDownLeft", "browDownRight",
    "eyeSquintLeft", "eyeSquintRight", "cheekPuff", "mouthPucker", "mouthFrownLeft",
    "mouthFrownRight", "noseSneerLeft", "noseSneerRight",
)


def random_spec(seed: int, *, remesh: bool = False, pose: str = "random",
                modifiers: dict | None = None) -> Spec:
    """A random but plausible head.

    Parameters
    ----------
    seed : int
    remesh : bool
        Also remesh isotropically (edge length 3..6 mm, canonical).
    pose : {"random", "identity"}
        ``"random"``: uniformly random rotation, scale 0.3..3 (log-uniform) in a random
        unit, offset up to 1 head size; ``"identity"``: canonical frame, metres.
    modifiers : dict, optional
        Available modifiers (``HeadData.modifiers``); names not in it are skipped.

    Returns
    -------
    Spec
    """
    rng = np.random.default_rng(seed)
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    r = rng.dirichlet([1.0, 1.0, 1.0])
    spec = Spec(
        gender=u(0, 1), age=u(0.3, 1.0), muscle=u(0.2, 0.8), weight=u(0.2, 0.85),
        proportions=u(0.3, 1.0), african=float(r[0]), asian=float(r[1]),
        caucasian=float(r[2]), seed=int(seed),
    )
    targets: dict[str, float] = {}
    for name in RANDOM_MODIFIERS:
        if modifiers is not None and name not in modifiers:
            continue
        single = "|" not in name
        draw = u(0, 0.5) if single else u(-0.6, 0.6)
        if rng.random() < 0.5:
            continue
        targets[name] = round(draw, 4)
    # l-/r- pairs: mostly symmetric, small asymmetry
    for name in list(targets):
        if "/l-" in name:
            twin = name.replace("/l-", "/r-")
            if twin in targets:
                targets[twin] = float(np.clip(targets[name] + u(-0.1, 0.1), -1, 1))
    spec.targets = dict(sorted(targets.items()))
    expr = {}
    for name in RANDOM_EXPRESSIONS:
        if rng.random() < 0.25:
            expr[name] = round(u(0, 0.5), 4)
    spec.expressions = dict(sorted(expr.items()))
    if pose == "random":
        spec.rotation = _random_rotation(rng).tolist()
        spec.unit = str(rng.choice(list(UNITS)))
        spec.scale = float(math.exp(rng.uniform(math.log(0.3), math.log(3.0))))
        size = 0.25 * spec.scale * UNITS[spec.unit]
        spec.offset = (rng.uniform(-1, 1, 3) * size).tolist()
    elif pose != "identity":
        raise MeshError(f"unknown pose option {pose!r} (use 'random' or 'identity')")
    if remesh:
        spec.remesh_edge = u(0.003, 0.006)
    return spec


# --------------------------------------------------------------------------- checks
