"""Cached ``simulate`` step: quasistatic muscle-driven flesh (see
:mod:`tasks.simulation.simulate.core`), the deformed skin in template vertex order, the
deformed tets and a report; presets are data in ``templates/presets/``. Its pictures are
steps of their own (:mod:`tasks.previews.simulate`: ``simulate_preview``,
``preset_sheet``), drawn from these outputs, so editing a plot re-runs no solve.

``simulate`` outputs
--------------------
``skin``      PLY: the deformed skin (template skin vertex order and faces), vertex field
              ``disp_mm`` (displacement magnitude).
``tets``      VTU (meshio): deformed nodes, point data ``displacement`` (n, 3),
              ``dirichlet`` (0 free, 1 cranium/neck fixed, 2 jaw), cell data ``muscle_id``
              (slot 0, -1 none), ``muscle_weight``, ``activation``, ``fibre`` (rest,
              in the model's rest frame: carried by the morph on a morphed model),
              ``J`` (volume ratio); ``dirichlet`` 1 includes the origin anchors.
``report``    JSON: activations per muscle, jaw angle, Newton iterations per load step,
              relative residual and tolerance, iteration cap, inverted tets (the timings go to
              the step's record and ``run.json``, not here);
              ``eye_contact_nodes`` (flesh nodes the eyeballs keep out) and
              ``lid_margins`` (per eye: margin points, closing / opening activation).

Output frame: canonical metres, unless ``to_target`` (a 4x4 similarity, canonical ->
target frame and units) is given.
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from anatomorph.templates import template_file
from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.simulation.simulate import contact as contact_mod
from anatomorph.tasks.simulation.simulate import core
from anatomorph.tasks.geometry import apply_transform
from anatomorph.tasks.joint import jaw_pivot, slide_offset

PRESETS_DIR = template_file("presets")
PRESET_FILES = tuple(sorted(str(p) for p in PRESETS_DIR.glob("*.json")))
#: the order of the preset sheet (Fig. 1 style)
PRESET_ORDER = ("neutral", "eyes_open", "eyes_closed", "smile", "brow_raise", "frown",
                "pucker", "jaw_open")
BONE_CRANIUM, BONE_JAW = 0, 1
#: the rigid parts the skin is kept off (parts NPZ prefix -> moves with the jaw): the upper
#: teeth sit in the maxilla (cranium), the lower ones in the mandible, the eyeballs stay
CONTACT_PARTS = {"teeth_upper": False, "teeth_lower": True, "eye_l": False, "eye_r": False}
#: contact defaults: activation distance (mm, canonical) and barrier stiffness (Pa, of the
#: order of the flesh's Young's modulus: a gap of half the activation distance then
#: carries a pressure of about that much)
CONTACT_DHAT_MM = 1.0
CONTACT_STIFFNESS_PA = 1e4


def list_presets() -> list[str]:
    names = [p.stem for p in sorted(PRESETS_DIR.glob("*.json"))]
    return [n for n in PRESET_ORDER if n in names] + [n for n in names if n not in PRESET_ORDER]


def load_preset(name: str) -> dict:
    """``{"activations": {muscle: a}, "jaw_deg": float, ...}`` of a preset (InputError
    naming the known presets when there is none)."""
    p = PRESETS_DIR / f"{name}.json"
    if not p.is_file():
        raise InputError(f"preset {name!r}", f"no such preset; known: {', '.join(list_presets())}")
    d = json.loads(p.read_text(encoding="utf-8"))
    return {"name": name, "activations": dict(d.get("activations", {})),
            "jaw_deg": float(d.get("jaw_deg", 0.0)), "description": d.get("description", "")}


def load_activations_file(path) -> dict:
    """An activation file: JSON ``{muscle: activation}`` (or ``{"activations": {...},
    "jaw_deg": x}``)."""
    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise InputError(p, f"cannot read activations JSON: {e}") from None
    if not isinstance(d, dict):
        raise InputError(p, "activations must be a JSON object {muscle name: activation}")
    return d


def muscle_activations(activations: dict, names: list[str], *, source="activations") -> np.ndarray:
    """Per-muscle activation ``(len(names),)`` from ``{name: a}``; a table name (without
    ``_left`` / ``_right``) sets both sides. Unknown names or values outside [0, 1]
    raise InputError."""
    a = np.zeros(len(names))
    idx = {n: i for i, n in enumerate(names)}
    for k in sorted(activations):
        v = activations[k]
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise InputError(source, f"activation of {k!r} is not a number: {v!r}") from None
        if not (0.0 <= v <= 1.0):
            raise InputError(source, f"activation of {k!r} is {v}, must be in [0, 1]")
        hit = [idx[k]] if k in idx else [idx[n] for n in (k + "_left", k + "_right") if n in idx]
        if not hit:
            raise InputError(source, f"unknown muscle {k!r}; muscles: {', '.join(sorted(idx))}")
        a[hit] = v
    return a


def _apply(T, X):
    if T is None:
        return X
    return apply_transform(T, X)


#: muscles whose origin end is anchored to the cranium: table name -> the fibre parameter
#: ``u`` below which their tets' nodes are fixed (u = 0 at the origin, 1 at the insertion).
#: The frontalis arises from the galea aponeurotica, which the occipitalis holds: its
#: upper end stays while the brow end rises (paper Fig. 14).
ANCHOR_ORIGINS = {"frontalis": 0.15}


def model_fibres(A, E, *, morph_fibres=True):
    """The embedding's fibres in the model's rest configuration ``(fibre, report)``: on a
    morphed model (``TV_template`` in the tets) carried by each tet's morph gradient
    (:func:`core.push_fibres`); on the template itself, and on a target's remeshed flesh
    (embedded from the morphed muscles, no ``TV_template``), unchanged."""
    fib = np.asarray(E["fibre"], np.float64)
    if not morph_fibres or "TV_template" not in A:
        return fib, {"fibres": "as embedded" + ("" if "TV_template" in A
                                                 else " (the embedding of these tets' own muscles)")}
    new = core.push_fibres(A["TV_template"], A["TV"], A["TT"], fib)
    on = np.linalg.norm(fib, axis=2) > 0.5
    ang = np.degrees(np.arccos(np.clip(np.abs(np.einsum("tki,tki->tk", fib, new)[on]), 0, 1)))
    return new, {"fibres": "template fibres carried by the morph gradient",
                 "fibre_turn_deg": {"median": float(np.median(ang)) if ang.size else 0.0,
                                    "p95": float(np.percentile(ang, 95)) if ang.size else 0.0}}


def anchor_nodes(A, muscles_obj, anchor_origins):
    """Nodes fixed at the origin ends of the ``anchor_origins`` muscles ``(nodes, report)``
    (see :data:`ANCHOR_ORIGINS`); ``muscles_obj`` is the model's ``muscles`` artifact
    (B-spline lattices in the tets' frame)."""
    if not anchor_origins:
        return np.zeros(0, np.int64), {}
    if muscles_obj is None:
        return np.zeros(0, np.int64), {"skipped": "no muscles artifact given"}
    from scipy.spatial import cKDTree

    from anatomorph.tasks.template.embed.core import muscles_from_json

    TV, TT = A["TV"], A["TT"]
    ms = {m.name: m for m in muscles_from_json(muscles_obj)}
    tree = cKDTree(TV[TT].mean(1))
    tmir = A["tet_mirror"] if "tet_mirror" in A else None
    out, rep = [], {}
    for tab in sorted(anchor_origins):
        u_max = float(anchor_origins[tab])
        hit = [n for n in sorted(ms) if n == tab or n in (tab + "_left", tab + "_right")]
        if not hit:
            raise InputError(f"anchor_origins {tab!r}", f"no such muscle; muscles: {', '.join(sorted(ms))}")
        for n in hit:
            m = ms[n]
            tu = core.tet_fibre_parameter(TV, TT, m.open_lattice(), m.knots, tree=tree)
            nodes = core.origin_anchor_nodes(TT, tu, u_max, tet_mirror=tmir)
            out.append(nodes)
            rep[n] = {"u_max": u_max, "tets": int((np.nan_to_num(tu, nan=np.inf) < u_max).sum()),
                      "nodes_incl_mirror_tets": int(len(nodes))}
    return (np.unique(np.concatenate(out)) if out else np.zeros(0, np.int64)), rep


#: :func:`anchor_nodes` results by the content digests of their inputs (tets, muscles,
#: anchor table): every solve of a rig on one model needs the same set, a pure function
#: of those inputs, so one process computes it once (a few entries: one per model)
_ANCHOR_MEMO: dict = {}
_ANCHOR_MEMO_SIZE = 4


def anchor_nodes_cached(key, A, muscles_obj, anchor_origins):
    """:func:`anchor_nodes` remembered under ``key`` (a tuple naming its inputs'
    contents; None: not remembered). Returns copies: callers may modify them."""
    if key is None:
        return anchor_nodes(A, muscles_obj, anchor_origins)
    if key not in _ANCHOR_MEMO:
        if len(_ANCHOR_MEMO) >= _ANCHOR_MEMO_SIZE:
            _ANCHOR_MEMO.pop(next(iter(_ANCHOR_MEMO)))
        _ANCHOR_MEMO[key] = anchor_nodes(A, muscles_obj, anchor_origins)
    nodes, rep = _ANCHOR_MEMO[key]
    return nodes.copy(), copy.deepcopy(rep)


def neck_cap_nodes(A, is_cap, F) -> np.ndarray:
    """``skin_on_cap`` (p,) int8 of the tets' skin nodes from a vertex field ``is_cap``
    of a skin with the faces ``F`` that the tets' ``skin_face`` indexes (the template
    skin's topology): a node is on the neck cap when its bound triangle touches a cap
    vertex (the rule of :func:`tasks.template.tets.task.template_tets`)."""
    is_cap = np.asarray(is_cap).astype(bool)
    F = np.asarray(F, np.int64)
    sf = np.asarray(A["skin_face"], np.int64)
    if len(is_cap) != int(F.max()) + 1 or (len(sf) and sf.max() >= len(F)):
        raise MeshError(f"the neck cap field has {len(is_cap)} vertices / {len(F)} faces, the tets' skin "
                        f"binding needs faces up to {int(sf.max()) if len(sf) else -1}")
    return is_cap[F].any(1)[sf].astype(np.int8)


#: the flesh nodes an eyeball keeps out (:class:`core.Obstacles`): the free nodes within
#: this distance (m) of its surface, which holds the lids and the eye pocket's lining
EYE_CONTACT_REACH_M = 0.012


def convex_hull(P):
    """``(V, F)`` the convex hull of points ``P`` (k, 3), faces wound outward. An eyeball
    is convex; its hull's distance field is smooth outside (a mesh's concave notches put
    kinks there, on which Newton's method stalls)."""
    from scipy.spatial import ConvexHull

    P = np.asarray(P, np.float64)
    h = ConvexHull(P)
    used = np.unique(h.simplices)
    remap = -np.ones(len(P), np.int64)
    remap[used] = np.arange(len(used))
    V, F = P[used], remap[h.simplices]
    c = V.mean(0)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flip = np.einsum("ij,ij->i", n, V[F].mean(1) - c) < 0
    F[flip] = F[flip][:, [0, 2, 1]]
    return V, F


def eye_obstacles(TV, TT, free, eyes, mu, *, reach_m: float = EYE_CONTACT_REACH_M):
    """:class:`core.Obstacles` of the eyeballs ``eyes`` ([(V, F), ...], the tets' frame;
    each by its :func:`convex_hull`) for the free nodes within ``reach_m`` of each, or
    None when there are none. The
    eyeballs are rigid and do not move: a lid driven over one (``eyes_closed``) slides
    on its surface instead of passing into it."""
    from anatomorph.tasks.geometry import MeshTree

    meshes, nodes = [], []
    cand = np.flatnonzero(free)
    for V, F in eyes:
        V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
        if not len(F) or not len(cand):
            continue
        V, F = convex_hull(V)
        d = MeshTree(V, F).closest_points(TV[cand])[0]
        meshes.append((V, F))
        nodes.append(cand[d < reach_m])
    if not meshes or not sum(len(n) for n in nodes):
        return None
    return core.Obstacles(meshes, nodes, TV, TT, mu)


#: the muscles that move the lid margins (:mod:`tasks.simulation.simulate.lids`): the
#: orbicularis oculi's palpebral part closes the fissure, the levator opens it
LID_CLOSER, LID_OPENER = "orbicularis_oculi_palpebral", "levator_palpebrae_superioris"
#: the canonical frame's forward and upward directions (the face looks along +x)
CANONICAL_FRONT, CANONICAL_UP = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)


def lid_targets(A, E, names, a_m, skin_V, skin_F, eyes, mu):
    """:class:`core.PointTargets` of the lid margins over each eye, ``(targets, report)``
    (targets None when no lid muscle is active or no margin is found). The margins of
    the eye on the subject's left (``z < 0``, the canonical frame) move with the
    ``_left`` muscles: closing by the palpebral orbicularis's activation, opening by the
    levator's (:func:`tasks.simulation.simulate.lids.lid_margins`)."""
    from anatomorph.tasks.simulation.simulate.lids import lid_margins

    idx = {n: i for i, n in enumerate(names)}
    nodes, bary, D, rep = [], [], [], {}
    for V, F in eyes:
        side = "left" if float(np.mean(np.asarray(V)[:, 2])) < 0 else "right"
        a_c = float(a_m[idx[f"{LID_CLOSER}_{side}"]]) if f"{LID_CLOSER}_{side}" in idx else 0.0
        a_o = float(a_m[idx[f"{LID_OPENER}_{side}"]]) if f"{LID_OPENER}_{side}" in idx else 0.0
        if a_c <= 0 and a_o <= 0:
            continue
        m = lid_margins(skin_V, skin_F, V, F, front=CANONICAL_FRONT, up=CANONICAL_UP)
        rep[side] = {"margin_points": int(len(m["vid"])), "upper": int(m["upper"].sum()),
                     "closing": a_c, "opening": a_o}
        if not len(m["vid"]):
            continue
        nodes.append(E["skin_tri"][m["vid"]])
        bary.append(E["skin_tri_bary"][m["vid"]])
        D.append(a_c * m["close"] + a_o * m["open"])
    if not nodes:
        return None, rep
    return core.PointTargets(np.concatenate(nodes), np.concatenate(bary), np.concatenate(D),
                             A["TV"], A["TT"], mu), rep


def make_contact(A, E, skin_V, skin_F, parts=(), *, dhat_mm=CONTACT_DHAT_MM,
                 stiffness_pa=CONTACT_STIFFNESS_PA):
    """The :class:`contact.Contact` of a model: its skin (``skin_V`` / ``skin_F``, bound to
    the tets by ``E["skin_tri"]`` / ``skin_tri_bary``) and ``parts``, a sequence of ``(V,
    F, moves_with_jaw)`` in the tets' frame."""
    return contact_mod.Contact(A["TV"], skin_V, skin_F, E["skin_tri"], E["skin_tri_bary"], parts,
                               dhat=dhat_mm * 1e-3, stiffness=stiffness_pa)


def run(A, E, names, joint, skin_V, *, activations, jaw_deg, tol, max_iter, fix_neck,
        material, log=None, muscles=None, anchor_origins=None, morph_fibres=True, eyes=None,
        skin_F=None, contact=None, anchor_key=None):
    """The simulation on loaded arrays: ``(result, U_skin, dirichlet, act_tet, act_muscle)``.

    ``muscles``: the model's muscles artifact (for ``anchor_origins``, default
    :data:`ANCHOR_ORIGINS`; ``{}`` anchors nothing); ``morph_fibres``: carry the
    template fibres by the morph gradient on a morphed model (:func:`model_fibres`);
    ``eyes``: the eyeballs ([(V, F), ...] in the tets' frame) the flesh must stay out of
    (:func:`eye_obstacles`; None: no eye contact); with ``skin_F`` (the skin's faces) the
    lid muscles also move the lid margins over them (:func:`lid_targets`); ``contact``: a :class:`contact.Contact` (:func:`make_contact`) or
    None; ``anchor_key``: names the contents of ``A``'s tets and of ``muscles`` (their
    digests), so the origin anchors are computed once per process for them
    (:func:`anchor_nodes_cached`; None: always computed)."""
    TV, TT = A["TV"], A["TT"]
    bn, bid = A["bone_nodes"], A["bone_id"]
    fixed = bn[bid == BONE_CRANIUM]
    jaw = bn[bid == BONE_JAW]
    fib, fib_rep = model_fibres(A, E, morph_fibres=morph_fibres)
    E = dict(E, fibre=fib)
    table = ANCHOR_ORIGINS if anchor_origins is None else anchor_origins
    key = None if anchor_key is None else (anchor_key, json.dumps(table, sort_keys=True))
    anc, anc_rep = anchor_nodes_cached(key, A, muscles, table)
    anc = np.setdiff1d(anc, jaw)
    fixed = np.union1d(fixed, anc)
    # tets touching both bones (the joint, teeth in contact) would be sheared by the
    # Dirichlet data alone: their bone nodes are left free (soft joint capsule)
    isc = np.zeros(len(TV), bool); isc[fixed] = True
    isj = np.zeros(len(TV), bool); isj[jaw] = True
    bridge = isc[TT].any(1) & isj[TT].any(1)
    if bridge.any():
        loose = np.unique(TT[bridge])
        fixed = np.setdiff1d(fixed, loose)
        jaw = np.setdiff1d(jaw, loose)
    if fix_neck and "skin_on_cap" in A:
        cap = A["skin_nodes"][A["skin_on_cap"].astype(bool)]
        fixed = np.union1d(fixed, np.setdiff1d(cap, jaw))
    a_m = muscle_activations(activations, names)
    mid = E["muscle_id"]
    act = np.where(mid >= 0, a_m[np.maximum(mid, 0)], 0.0)
    p0 = jaw_pivot(joint)
    from threadpoolctl import threadpool_limits

    # one BLAS thread: the solve is memory-bound vector work; several BLAS threads on
    # shared cores spin against each other (a 33k-entry norm took 20 ms under load)
    obst, targ, lid_rep = None, None, {}
    if eyes:
        mu = core.lame(material)[0]
        free = np.ones(len(TV), bool)
        free[fixed] = False
        free[jaw] = False
        held = free.copy()
        if contact is not None:
            # one hold per node: the contact barrier keeps the skin's points out of the
            # eyeballs exactly (the obstacles' node penalty lets bound skin points slip in
            # between the nodes), the obstacles keep the rest (the eye pocket's lining,
            # which the skin barrier does not see)
            held[np.unique(E["skin_tri"])] = False
        obst = eye_obstacles(TV, TT, held, eyes, mu)
        if skin_F is not None:
            targ, lid_rep = lid_targets(A, E, names, a_m, skin_V, skin_F, eyes, mu)
    with threadpool_limits(limits=1, user_api="blas"):
        res = _solve(TV, TT, fixed, jaw, p0, joint, jaw_deg, E, act, material, tol, max_iter, log,
                     obstacles=obst, targets=targ, contact=contact)
    U = res.X - TV
    Us = np.einsum("pk,pkj->pj", E["skin_tri_bary"], U[E["skin_tri"]])
    dmask = np.zeros(len(TV), np.int64)
    dmask[fixed] = 1
    dmask[jaw] = 2
    res.report["eye_contact_nodes"] = 0 if obst is None else int(sum(len(n) for n in obst.nodes))
    res.report["lid_margins"] = lid_rep
    res.report["n_bridge_tets_released"] = int(bridge.sum())
    res.report["origin_anchors"] = dict(anc_rep, n_nodes=int(len(anc)))
    res.report.update(fib_rep)
    return res, Us, dmask, act, a_m


def _solve(TV, TT, fixed, jaw, p0, joint, jaw_deg, E, act, material, tol, max_iter, log, obstacles=None,
           targets=None, contact=None):
    return core.solve(TV, TT, fixed_nodes=fixed, jaw_nodes=jaw, jaw_point=p0,
                      jaw_axis=joint["axis"], jaw_deg=jaw_deg,
                      jaw_slide=(lambda deg: slide_offset(joint, deg)) if joint.get("slide") else None,
                      fib=E["fibre"], fib_w=E["weight"], fib_act=act, material=material, tol=tol, max_iter=max_iter, log=log,
                      obstacles=obstacles, targets=targets, contact=contact)


@step("simulate", 3, extra_modules=PRESET_FILES)
def simulate(ctx, tets_npz: Ref, embed: Ref, embed_report: Ref, joint: Ref, skin: Ref,
             muscles: Ref | None = None, cap_skin: Ref | None = None, parts: Ref | None = None, *,
             activations: dict | None = None, jaw_deg: float = 0.0, label: str = "",
             tol: float = 1e-6, max_iter: int = 30, fix_neck: bool = True,
             youngs_pa: float = core.Material.youngs_pa, poisson: float = core.Material.poisson,
             fibre_pa: float = core.Material.fibre_pa,
             passive_fibre_pa: float = core.Material.passive_fibre_pa,
             max_contraction: float = core.Material.max_contraction,
             barrier_j: float = core.Material.barrier_j,
             anchor_origins: dict | None = None, morph_fibres: bool = True,
             eye_contact: bool = True, contact: bool = False,
             contact_dhat_mm: float = CONTACT_DHAT_MM, contact_stiffness_pa: float = CONTACT_STIFFNESS_PA,
             to_target: list | None = None) -> dict:
    """Quasistatic equilibrium under ``activations`` ({muscle: a in [0, 1]}) and a jaw
    opening of ``jaw_deg`` degrees; canonical frame unless ``to_target`` is given.

    ``muscles`` (the model's muscles artifact, same frame as the tets) enables the origin
    anchors ``anchor_origins`` ({table muscle name: u_max}; None = :data:`ANCHOR_ORIGINS`,
    ``{}`` = none); ``morph_fibres``: see :func:`model_fibres`. ``cap_skin``: a skin of the
    same topology as ``skin`` with the vertex field ``is_cap`` (the template skin): the
    neck-cap nodes (``fix_neck``) are then recomputed from it and the tets' ``skin_face``
    (:func:`neck_cap_nodes`), replacing the tets' own ``skin_on_cap`` (a target's remeshed
    flesh has none set; on the template tets both agree). ``parts``: the model's parts NPZ
    (``eye_l_V`` / ``eye_l_F``, ``eye_r_V`` / ``eye_r_F``, the tets' frame): with
    ``eye_contact`` the flesh is kept out of the eyeballs (:func:`eye_obstacles`).

    ``contact``: keep the skin off itself and off the parts' teeth and eyeballs (the
    prefixes of :data:`CONTACT_PARTS`; the eyeballs' obstacles then hold only the flesh
    nodes the skin is not bound to, see :func:`run`), with the activation distance ``contact_dhat_mm``
    (canonical mm) and the barrier stiffness ``contact_stiffness_pa``
    (:mod:`tasks.simulation.simulate.contact`)."""
    t0 = time.perf_counter()
    A = ctx.store.load_arrays(tets_npz)
    if cap_skin is not None:
        _, CF, cfields = ctx.store.load_mesh(cap_skin)
        if "is_cap" not in cfields:
            raise InputError(f"cap skin {cap_skin}", "has no vertex field 'is_cap' (the neck cap)")
        try:
            A = dict(A, skin_on_cap=neck_cap_nodes(A, cfields["is_cap"], CF))
        except MeshError as e:
            raise InputError(f"cap skin {cap_skin}", str(e)) from e
    E = ctx.store.load_arrays(embed)
    names = ctx.store.load_json(embed_report)["names"]
    eyes = None
    if parts is not None and eye_contact:
        P = ctx.store.load_arrays(parts)
        eyes = [(P[f"eye_{s}_V"], P[f"eye_{s}_F"]) for s in ("l", "r")
                if f"eye_{s}_V" in P and f"eye_{s}_F" in P]
    J = ctx.store.load_json(joint)
    V, F, _ = ctx.store.load_mesh(skin)
    if len(E["skin_tri"]) != len(V):
        raise InputError(f"embedding {embed}", f"binds {len(E['skin_tri'])} skin vertices, the skin has {len(V)}")
    mat = core.Material(youngs_pa=youngs_pa, poisson=poisson, fibre_pa=fibre_pa,
                        passive_fibre_pa=passive_fibre_pa,
                        max_contraction=max_contraction, barrier_j=barrier_j)
    cobj, part_names = None, []
    if contact:
        plist = []
        if parts is not None:
            P = ctx.store.load_arrays(parts)
            for key in sorted(CONTACT_PARTS):
                if f"{key}_V" in P and f"{key}_F" in P:
                    plist.append((P[f"{key}_V"], P[f"{key}_F"], CONTACT_PARTS[key]))
                    part_names.append(key)
        try:
            cobj = make_contact(A, E, V, F, plist, dhat_mm=contact_dhat_mm, stiffness_pa=contact_stiffness_pa)
        except MeshError as e:
            raise InputError(f"embedding {embed}", str(e)) from e
    try:
        res, Us, dmask, act, a_m = run(A, E, names, J, V, activations=activations or {},
                                       jaw_deg=float(jaw_deg), tol=tol, max_iter=max_iter,
                                       fix_neck=fix_neck, material=mat, log=ctx.log,
                                       muscles=None if muscles is None else ctx.store.load_json(muscles),
                                       anchor_origins=anchor_origins, morph_fibres=morph_fibres,
                                       eyes=eyes, skin_F=F, contact=cobj,
                                       anchor_key=(tets_npz.digest, None if muscles is None
                                                   else muscles.digest))
    except MeshError as e:  # the flesh this solve ran on (a model's, or the template's)
        raise InputError(f"flesh tets {tets_npz} (jaw {float(jaw_deg):g} deg)", str(e)) from e
    t_solve = time.perf_counter() - t0
    TV, TT = A["TV"], A["TT"]
    Vd = V + Us
    disp_mm = np.linalg.norm(Us, axis=1) * 1000
    Xo, Vo = _apply(to_target, res.X), _apply(to_target, Vd)
    from anatomorph.tasks.tetmesh import tet_volumes, vtu_bytes

    Jt = tet_volumes(res.X, TT) / tet_volumes(TV, TT)
    pd = {"displacement": _apply(to_target, res.X) - _apply(to_target, TV), "dirichlet": dmask}
    fib0 = model_fibres(A, E, morph_fibres=morph_fibres)[0][:, 0]
    cd = {"muscle_id": E["muscle_id"][:, 0], "muscle_weight": E["weight"][:, 0],
          "activation": act[:, 0], "fibre": fib0, "J": Jt}
    rep = dict(res.report)
    rep.update({
        "label": label,
        "activations": {n: float(a) for n, a in zip(names, a_m) if a > 0},
        "jaw_deg": float(jaw_deg),
        # the condyles' slide at this opening (tasks/joint.py; canonical mm)
        "jaw_slide_mm": float(1000.0 * np.linalg.norm(slide_offset(J, float(jaw_deg)))),
        "fix_neck": bool(fix_neck),
        "neck_cap_nodes": int(np.asarray(A["skin_on_cap"]).astype(bool).sum()) if "skin_on_cap" in A else 0,
        "neck_cap_from": "cap_skin" if cap_skin is not None else "tets",
        "n_dirichlet": {"fixed": int((dmask == 1).sum()), "jaw": int((dmask == 2).sum())},
        "skin_max_displacement_mm": float(disp_mm.max()),
        "frame": "target" if to_target is not None else "canonical, metres",
    })
    rep["contact"] = dict(rep.get("contact", {}), parts=part_names)
    rep["seconds"]["step_total"] = round(time.perf_counter() - t0, 3)
    rep["seconds"]["solve_and_load"] = round(t_solve, 3)
    ctx.log(f"{label}: {rep['newton_iterations']} Newton iterations, rel residual "
            f"{rep['rel_residual']:.2e}, {rep['n_inverted']} inverted, max skin displacement "
            f"{disp_mm.max():.1f} mm, {rep['seconds']['total']:.1f} s")
    return {"skin": ctx.store.put_mesh(Vo, F, disp_mm=disp_mm),
            "tets": ctx.store.put_bytes(vtu_bytes(Xo, TT, pd, cd), "file", ".vtu"),
            # the seconds go to the step's timings (run.json), not into the artifact: the
            # report's bytes then depend only on the inputs
            "report": ctx.store.put_json(ctx.untimed(rep))}
