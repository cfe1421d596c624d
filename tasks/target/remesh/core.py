"""Remeshing of the morphed flesh (§9): open, re-tetrahedralize, close, relax.

Pure core: arrays in, arrays out.

The volume morph keeps the template's tet connectivity, so thin features (ears, lips,
eyelids) come out with inverted tets and slivers. The flesh is rebuilt from its surfaces:

1. **Open** (optional, :func:`open_flesh`): when the target's mouth / eyes are closed the
   lips or eyelids may touch, and the re-tetrahedralization (whose envelope lets the
   output boundary move by ``epsilon``) could fuse them. A quasistatic mass-spring system
   on the morphed tets (edge springs + tet altitude springs, :class:`Springs`, solved by
   local-global iterations, :func:`relax`) opens them: the jaw-bound nodes are rotated
   about the joint axis by a small angle (the cranium-bound nodes stay), and the springs
   inside an eyelid region may get shorter rest lengths (``shrink``). The eyelids are
   lifted apart (:func:`lid_push`): the skin vertices of ``lid_region`` at fusion risk
   and the skin facing them across the gap (:func:`facing_partners`) move by a small displacement (along ``lid_axis``, the up direction, or against their
   normal: the upper lid up, the lower lid down), extended harmonically over the rest of
   the region on the skin; the old tets' boundary nodes next to the moved skin are
   Dirichlet nodes of the same spring solve, and the opened skin takes the displacement
   exactly in the region (closed again exactly by the skin binding, step 3).
2. **Re-tetrahedralize** (:func:`remesh`): the skin (the morphed skin, moved by the
   opening displacement carried from the tets) and the bones (cranium; jaw rotated) are
   meshed anew by :func:`anatomorph.tasks.tetwild.whole_domain_tets` (fTetWild, sliver peeling,
   boundary labels, skin and bone bindings). Labels and bindings come from that call:
   the skin keeps the template's topology, so ``skin_face`` / ``skin_bary`` are valid for
   the closed skin too.
3. **Close**: skin-bound nodes go to their bound point on the closed skin, jaw nodes
   are rotated back exactly, cranium nodes stay; every other node
   moves by the inverse opening displacement interpolated in the opened old tets.
4. **Relax** the interior with the boundary fixed (mass-spring, rest lengths of the new
   opened mesh, which fTetWild made well shaped).
   Tets that closing flattens or inverts (and slivers) on the boundary are peeled
   (:func:`peel_bad`), the boundary relabelled and rebound. What is still under
   ``min_dihedral_deg`` (tets with no free node, e.g. four skin nodes at the lips) is
   repaired locally (:mod:`tasks.target.remesh.repair`: edge removal / flips, boundary nodes slid
   along their own surface), and :func:`remesh` re-runs fTetWild (bounded, deterministic
   settings) or fails loudly when a tet is still under the threshold: the result has 0
   inverted tets and every minimum dihedral angle >= ``min_dihedral_deg``.
5. Per-tet data of the old tets (muscle ids, weights, fibres) is carried to each new tet
   from the old tet containing its centroid (nearest when none).

That is the ``whole`` strategy. ``strategy="local"`` (:func:`remesh`,
:mod:`tasks.target.remesh.local`) instead keeps the morphed tets and repairs only the bad
ones, and is used only when its result meets the same guarantees; otherwise the whole
path runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks import geometry, tetmesh, tetwild
from anatomorph.tasks.geometry import vertex_normals
from anatomorph.tasks.target.remesh.springs import (Springs, springs, relax, rotation_about,
                                                    locate_bary, interpolate, open_flesh)
from anatomorph.tasks.target.remesh.lids import (
    GAP_M, GAP_SAMPLES, lid_push, fusion_risk, facing_partners, facing_gaps, gap_probes,
    tets_containing, gap_hits, gap_state, gap_tets, tet_components, MAX_FRAGMENT_TETS,
    split_pinched_nodes)
from anatomorph.tasks.target.remesh.quality import (
    in_bone, peel_bad, LABEL_EARS, _label_extra, _rebuild, _peel_rebuild, _repair, _tet_score,
    improve_quality)

__all__ = ["Springs", "springs", "relax", "rotation_about", "locate_bary", "interpolate",
           "open_flesh", "lid_push", "vertex_normals", "improve_quality", "facing_partners",
           "fusion_risk", "facing_gaps", "gap_probes", "gap_hits", "gap_state", "gap_tets",
           "tets_containing", "tet_components", "split_pinched_nodes", "in_bone", "peel_bad",
           "GAP_M", "GAP_SAMPLES", "MAX_FRAGMENT_TETS", "RemeshOptions", "RemeshResult",
           "remesh", "LABEL_EARS", "STRATEGIES"]

@dataclass
class RemeshResult:
    """New flesh (closed state, canonical frame) and what was carried to it."""

    TV: np.ndarray
    TT: np.ndarray
    info: tetmesh.TetInfo
    cell_data: dict
    TV_open: np.ndarray
    skin_open: np.ndarray
    jaw_open: np.ndarray
    report: dict = field(default_factory=dict)


#: the remesh strategies: ``local`` repairs the morphed tets where they are bad and keeps
#: the rest (:mod:`tasks.target.remesh.local`), falling back to ``whole`` (everything
#: re-tetrahedralized) when it does not apply or misses a guarantee
STRATEGIES = ("local", "whole")


def remesh(TV, TT, *, retries: int = 2, strict: bool = True, strategy: str = "whole",
           max_repair_frac: float = 0.1, **kw) -> RemeshResult:
    """Rebuild the flesh tets (module docstring; the keyword arguments of
    :func:`_remesh_once`) and guarantee the quality: 0 inverted tets and every minimum
    dihedral angle >= ``min_dihedral_deg``.

    ``strategy="local"`` first repairs the morphed tets in place (:func:`_remesh_local`)
    and returns that result when it meets every guarantee
    (:func:`tasks.target.remesh.local.guarantees`); else, or when it does not apply (ears /
    horns beyond the skin need new tets; more than ``max_repair_frac`` of the tets to
    repair), the whole-head path below runs.
    ``report["strategy"]`` says which path ran and why. fTetWild's output varies from run to run (even
    with one thread), and the local repairs (quality passes, peel, :mod:`tasks.target.remesh.repair`)
    may leave a tet under the threshold; then fTetWild is re-run, up to ``retries`` times,
    with the edge length ``edge_length_m`` 3 % longer each time (deterministic settings).
    ``report["attempts"]`` lists every attempt's figures. When no attempt meets the
    threshold: MeshError with ``strict`` (the figures and where the worst tet is), else the
    last result with ``report["quality_ok"] = False``. With ``quality_pass=False`` nothing
    is enforced (one attempt)."""
    if strategy not in STRATEGIES:
        raise MeshError(f"remesh: strategy {strategy!r} is none of {', '.join(STRATEGIES)}")
    why = None
    if strategy == "local":
        r, why, checks = _remesh_local(TV, TT, max_repair_frac=max_repair_frac, **kw)
        if r is not None:
            r.report["strategy"] = {"requested": "local", "ran": "local", "fallback_reason": None,
                                    "local_checks": checks}
            return r
    r = _remesh_whole(TV, TT, retries=retries, strict=strict, **kw)
    r.report["strategy"] = {"requested": strategy, "ran": "whole", "fallback_reason": why,
                            "local_checks": checks if strategy == "local" else None}
    return r


def _remesh_whole(TV, TT, *, retries: int = 2, strict: bool = True, **kw) -> RemeshResult:
    """The whole-head path of :func:`remesh`: fTetWild, closing, repairs, retries."""
    thr = float(kw.get("min_dihedral_deg", 5.0))
    e0 = float(kw.get("edge_length_m", 0.007))
    enforce = bool(kw.get("quality_pass", True))
    attempts = []
    r = None
    ok = False
    for k in range(int(retries) + 1 if enforce else 1):
        e = e0 * (1.0 + 0.03 * k)
        r = _remesh_once(TV, TT, **dict(kw, edge_length_m=e))
        q = r.report["quality"]
        s = _tet_score(r.TV, r.TT)
        ok = bool(q["n_inverted"] == 0 and (s >= thr).all())
        w = int(np.argmin(s)) if len(s) else 0
        attempts.append({"edge_length_m": e, "n_tets": int(q["n_tets"]),
                         "n_inverted": int(q["n_inverted"]),
                         "min_dihedral_deg": float(q["min_dihedral_deg"]["min"]),
                         "n_below": int((s < thr).sum()), "ok": ok,
                         "worst_tet_centroid_m": r.TV[r.TT[w]].mean(0).round(5).tolist()
                         if len(s) else None,
                         "seconds": r.report["seconds"]["total"]})
        if ok:
            break
    r.report["attempts"] = attempts
    r.report["quality_ok"] = ok
    if enforce and not ok and strict:
        a = attempts[-1]
        raise MeshError(
            f"remesh: after {len(attempts)} fTetWild runs (edge {1e3 * e0:.2f} mm + 3 % per "
            f"retry) and the local repairs, {a['n_below']} tets are still under "
            f"{thr:g} deg (worst {a['min_dihedral_deg']:.2f} deg at {a['worst_tet_centroid_m']} "
            f"m), {a['n_inverted']} inverted; per attempt: "
            + "; ".join(f"{x['n_below']} under, min {x['min_dihedral_deg']:.2f} deg"
                        for x in attempts))
    return r


@dataclass(frozen=True)
class RemeshOptions:
    """The scalar settings of one remesh attempt (the keyword arguments of
    :func:`_remesh_once` that are not arrays; meanings there)."""

    open_deg: float = 0.0
    edge_length_m: float = 0.007
    epsilon_rel: float = 2e-3
    num_opt_iter: int = 20
    stop_energy: float = 10.0
    min_dihedral_deg: float = 5.0
    relax_iters: int = 30
    open_mode: str = "auto"
    quality_pass: bool = True
    lid_open_rel: float = 1.0
    lid_taper: float = 0.0
    lid_axis: object = None
    lid_partners: bool = True
    gap_peel: bool = True


@dataclass
class _Closed:
    """The closed input surfaces: skin, cranium, jaw and the optional ears / horns."""

    SV: np.ndarray
    SF: np.ndarray
    CV: np.ndarray
    CF: np.ndarray
    JV: np.ndarray
    JF: np.ndarray
    EV: np.ndarray | None = None
    EF: np.ndarray | None = None

    @property
    def has_extra(self) -> bool:
        return self.EF is not None

    @property
    def surfaces(self) -> list:
        """Skin, cranium, jaw: the surfaces the boundary is labelled and bound against."""
        return [(self.SV, self.SF), (self.CV, self.CF), (self.JV, self.JF)]

    @property
    def extra(self):
        return None if self.EF is None else (self.EV, self.EF)


@dataclass
class _Opening:
    """The opened flesh and what the opening decided (stage 1)."""

    opening: bool
    ang: float            # the jaw's opening rotation (radians, about the joint axis)
    eps_abs: float        # the fTetWild envelope of the input (metres)
    risk: np.ndarray      # (n_s,) bool: skin at fusion risk
    lift: np.ndarray      # (n_s,) bool: skin the eyelid opening lifts
    n_partners: int
    TVo: np.ndarray       # opened old tet nodes
    SVo: np.ndarray       # opened skin
    JVo: np.ndarray       # opened jaw
    EVo: np.ndarray | None
    U: np.ndarray         # opening displacement of the old tet nodes
    n_lifted: int
    s_in: np.ndarray      # (n_s,) bool: skin vertices inside the old tets


def _closed_surfaces(skin, cranium, jaw, extra) -> _Closed:
    S = _Closed(np.asarray(skin[0], np.float64), np.asarray(skin[1], np.int64),
                np.asarray(cranium[0], np.float64), np.asarray(cranium[1], np.int64),
                np.asarray(jaw[0], np.float64), np.asarray(jaw[1], np.int64))
    if extra is not None and len(extra[1]):
        S.EV, S.EF = np.asarray(extra[0], np.float64), np.asarray(extra[1], np.int64)
    return S


def _lids_to_lift(S: _Closed, lid_region, opt: RemeshOptions):
    """The skin at fusion risk (closer than twice the envelope to facing skin) and, of the
    eyelid region, the vertices at risk and the skin facing them across their gap: both lids
    move apart. Returns ``(eps_abs, risk, lift, n_partners)``."""
    allV0 = np.vstack([S.SV, S.CV, S.JV])
    eps_abs = opt.epsilon_rel * float(np.linalg.norm(allV0.max(0) - allV0.min(0)))
    risk = fusion_risk(S.SV, S.SF, 2.0 * eps_abs)
    lift = np.zeros(len(S.SV), bool)
    n_partners = 0
    if lid_region is not None and opt.lid_open_rel > 0 and opt.open_mode != "never":
        lift = np.asarray(lid_region, bool) & risk     # only the lid vertices at risk move
        if opt.lid_partners and lift.any():
            # ... and the lid facing them across the gap (both lids move apart)
            fp = np.asarray(lid_region, bool) & facing_partners(S.SV, S.SF, np.flatnonzero(lift),
                                                                2.0 * eps_abs) & ~lift
            n_partners = int(fp.sum())
            lift |= fp
    return eps_abs, risk, lift, n_partners


def _open(TV, TT, S: _Closed, *, cranium_nodes, jaw_nodes, joint, shrink, lid_region,
          opt: RemeshOptions) -> _Opening:
    """Stage 1: open the jaw and the eyelids when the skin is at fusion risk (or as
    ``open_mode`` says), the skin, jaw and ears carried by the opening displacement."""
    eps_abs, risk, lift, n_partners = _lids_to_lift(S, lid_region, opt)
    opening = bool((opt.open_deg != 0.0 and joint is not None and len(jaw_nodes))
                   or shrink is not None or lift.any())
    if opt.open_mode == "never" or (opt.open_mode == "auto" and not risk.any()):
        opening = False
    ang = -np.deg2rad(opt.open_deg)
    if not opening:
        return _Opening(False, ang, eps_abs, risk, lift, n_partners, TV, S.SV, S.JV, S.EV,
                        np.zeros_like(TV), 0, np.ones(len(S.SV), bool))
    jn = np.asarray(jaw_nodes, np.int64)
    if joint is not None and len(jn) and opt.open_deg:
        to = rotation_about(TV[jn], joint[0], joint[1], ang)
        JVo = rotation_about(S.JV, joint[0], joint[1], ang)
    else:
        to, JVo = TV[jn], S.JV
    cn = np.setdiff1d(np.asarray(cranium_nodes, np.int64), jn)
    ln, lu, SD = lid_push(TV, TT, S.SV, S.SF, lift, opt.lid_open_rel * eps_abs,
                          region=None if lid_region is None else np.asarray(lid_region, bool),
                          exclude_nodes=np.concatenate([cn, jn]), taper=opt.lid_taper,
                          axis=opt.lid_axis)
    TVo, _ = open_flesh(TV, TT, fixed_nodes=cn,
                        moved_nodes=np.concatenate([jn, ln]),
                        moved_to=np.vstack([np.reshape(to, (-1, 3)), TV[ln] + lu]),
                        shrink=shrink, iters=opt.relax_iters)
    U = TVo - TV
    st, sb, s_in = locate_bary(TV, TT, S.SV)
    SVo = S.SV + interpolate(TT, st, sb, U)
    # the eyelid region's skin takes its push exactly (the old tets, coarser than the
    # lid gap, span both lids and would mix their pushes)
    n_lifted = int((np.abs(SD[lift]).max(1) > 0).sum()) if lift.any() else 0
    if lift.any():
        reg = np.asarray(lid_region, bool) | lift
        SVo[reg] = S.SV[reg] + SD[reg]
    EVo = None
    if S.has_extra:
        et, eb, _ = locate_bary(TV, TT, S.EV)
        EVo = S.EV + interpolate(TT, et, eb, U)
    if not np.isfinite(SVo).all():
        raise MeshError("opening the flesh gave non-finite skin positions")
    return _Opening(True, ang, eps_abs, risk, lift, n_partners, TVo, SVo, JVo, EVo, U,
                    n_lifted, s_in)


def _retetrahedralize(op: _Opening, S: _Closed, opt: RemeshOptions):
    """Stage 2: fTetWild on the opened skin (with the ears / horns: their union) and bones,
    the envelope tightened on a failed run; with ears the outer boundary is relabelled
    against the skin alone (the binding stays on its own triangles), what lies on the ears
    gets :data:`LABEL_EARS`. Returns ``(NV, NT, info, epsilon_rel_used)``."""
    allV = np.vstack([op.SVo, S.CV, op.JVo])
    diag = float(np.linalg.norm(allV.max(0) - allV.min(0)))
    eps = opt.epsilon_rel
    for attempt in range(3):
        try:
            outer = (op.SVo, S.SF) if not S.has_extra else (
                np.vstack([op.SVo, op.EVo]), np.vstack([S.SF, S.EF + len(op.SVo)]))
            t0 = time.perf_counter()
            SV, SF, B = tetwild.checked_surfaces(outer, [(S.CV, S.CF), (op.JVo, S.JF)])
            tw = tetwild.FleshTetsOptions(edge_length_rel=opt.edge_length_m / diag, epsilon_rel=eps,
                                          stop_energy=opt.stop_energy, num_opt_iter=opt.num_opt_iter,
                                          min_dihedral_deg=opt.min_dihedral_deg)
            NV, NT, info = tetwild.whole_domain_tets(SV, SF, B, tw, t0)
            break
        except MeshError:
            if attempt == 2:
                raise
            eps *= 0.8   # fTetWild gave nothing usable: retry with a tighter envelope
    if S.has_extra:
        tol = float(info.report["settings"]["label_tol_m"])
        rep0 = info.report
        NV, NT, info, _ = _rebuild(NV, NT, [(op.SVo, S.SF), (S.CV, S.CF), (op.JVo, S.JF)], tol)
        info.report = rep0
        _label_extra(NV, info, (op.EVo, S.EF), tol)
    return NV, NT, info, eps


def _close(NV, TT, info, op: _Opening, S: _Closed, *, joint, opt: RemeshOptions):
    """Stage 3: every new node moved back by the inverse opening displacement interpolated
    in the opened old tets; then skin nodes onto the closed skin by their binding (the
    opening moved the skin non-rigidly) and jaw nodes rotated back exactly (rigid: their
    tets keep their shape); cranium nodes stay where fTetWild put them (within its
    envelope). Projecting the cranium nodes, or the skin nodes without an opening, exactly
    onto the input surface flattens tets whose four nodes lie on it. Returns
    ``(NVo, NVc)``, the opened and the closed new nodes."""
    NVo = NV.copy()
    if not op.opening:
        return NVo, NVo.copy()
    ot, ob, _ = locate_bary(op.TVo, TT, NVo)
    NVc = NVo - interpolate(TT, ot, ob, op.U)
    if len(info.skin_nodes):
        sk = np.ones(len(info.skin_nodes), bool)
        if S.has_extra:
            # skin nodes near the ear seam follow the interpolated closing like the
            # ear nodes next to them (projecting only them flattened the seam's tets)
            en = np.unique(info.bface[info.bface_label == LABEL_EARS].ravel())
            if len(en):
                from scipy.spatial import cKDTree

                d, _ = cKDTree(NVo[en]).query(NVo[info.skin_nodes])
                sk = d > 2.0 * opt.edge_length_m
        NVc[info.skin_nodes[sk]] = np.einsum("ki,kij->kj", info.skin_bary[sk],
                                             S.SV[S.SF[info.skin_face[sk]]])
    m = info.bone_id == 1
    if m.any():
        jb = info.bone_nodes[m]
        NVc[jb] = (rotation_about(NVo[jb], joint[0], joint[1], -op.ang)
                   if (joint is not None and opt.open_deg) else NVo[jb])
    m = info.bone_id == 0
    NVc[info.bone_nodes[m]] = NVo[info.bone_nodes[m]]
    return NVo, NVc


def _relax_interior(NVc, NVo, NT, info, opt: RemeshOptions):
    """Stage 4: the interior relaxed with the boundary fixed (rest state: the new opened
    mesh), then the node-smoothing pass on the tets under ``min_dihedral_deg``
    (fTetWild's output after peeling, or the relaxed closing). Returns
    ``(NVc, n_iterations, quality_pass_report)``."""
    fixed = np.zeros(len(NVc), bool)
    fixed[np.unique(info.bface.ravel())] = True
    n_it = 0
    if np.abs(NVc - NVo).max() > 0:
        NVc, n_it = relax(springs(NVo, NT), NVc, fixed, iters=opt.relax_iters)
    q_pass = None
    if opt.quality_pass:
        NVc, q_pass = improve_quality(NVc, NT, fixed, min_dihedral_deg=opt.min_dihedral_deg)
    return NVc, n_it, q_pass


def _peel_after_closing(NVc, NT, NVo, info, S: _Closed, lid_region, label_tol,
                        opt: RemeshOptions):
    """Stage 4 (peel): the tets that closing flattened or inverted (a lip one tet thick
    whose nodes are all on the skin), those whose centroid lies inside a bone (fTetWild's
    boundary is only within its envelope of the bone surface) and, with ``gap_peel``, those
    in the air of a closed lid or lip slit (fTetWild joined the two sides across the opened
    gap, or a coarse tet of one side reaches over it) are peeled, the boundary relabelled
    and rebound. Returns ``(NVc, NT, info, NVo, counts, gaps, probes)``."""
    bad = (tetmesh.tet_volumes(NVc, NT) <= 0) | \
        (tetmesh.dihedral_angles(NVc, NT).min(1) < opt.min_dihedral_deg)
    counts = {"bad_closed": int(bad.sum())}
    inb = in_bone(NVc, NT, S.surfaces[1:])
    counts["in_bone"] = int(inb.sum())
    bad |= inb
    gaps = probes = None
    if opt.gap_peel and lid_region is not None:
        probes = gap_probes(S.SV, S.SF, np.asarray(lid_region, bool))
        _, bri, tets_of = gap_hits(NVc, NT, *probes)
        gaps = {"probes": int(len(probes[0])), "bridged_closed": int(bri.sum())}
        gt = tets_of()
        gaps["tets_in_gaps"] = int(gt.sum())
        bad |= gt
    NVc, NT, info, NVo, counts["peeled"] = _peel_rebuild(NVc, NT, NVo, info, bad, S.surfaces,
                                                         label_tol, S.extra)
    return NVc, NT, info, NVo, counts, gaps, probes


def _quality_after_peel(NVc, NT, info, opt: RemeshOptions):
    """Stage 4c: the quality pass again on what the peel left under the threshold, with
    the final boundary fixed. Returns ``(NVc, report or None)``."""
    if opt.quality_pass and (tetmesh.dihedral_angles(NVc, NT).min(1)
                             < opt.min_dihedral_deg).any():
        fixed2 = np.zeros(len(NVc), bool)
        fixed2[np.unique(info.bface.ravel())] = True
        return improve_quality(NVc, NT, fixed2, min_dihedral_deg=opt.min_dihedral_deg)
    return NVc, None


def _unproject_inverted(NVc, NT, NVo, info, TT, op: _Opening):
    """Stage 4d: tets still inverted (a lip tet whose four nodes are skin nodes, projected
    onto the closed skin from different sides): their skin nodes take the interpolated
    closing (as the interior did) instead of the projection, kept only if fewer tets are
    inverted (slivers are left to the quality passes: moving skin nodes off the skin for
    them would narrow the openings). Returns ``(NVc, n_nodes_unprojected)``."""
    if not op.opening:
        return NVc, 0

    def _bad(X):
        return tetmesh.tet_volumes(X, NT) <= 0

    bad = _bad(NVc)
    if bad.any() and len(info.skin_nodes):
        ot, ob, _ = locate_bary(op.TVo, TT, NVo)
        gen = NVo - interpolate(TT, ot, ob, op.U)
        nodes = np.intersect1d(np.unique(NT[bad].ravel()), info.skin_nodes)
        trial = NVc.copy()
        trial[nodes] = gen[nodes]
        if _bad(trial).sum() < bad.sum():
            return trial, int(len(nodes))
    return NVc, 0


def _peel_late(NVc, NT, NVo, info, S: _Closed, label_tol, gaps, probes):
    """Stage 4f: the tets in a bone (and, with the gap probes, in the air of a gap) that
    the repairs left or made, peeled with the boundary kept a manifold. Returns
    ``(NVc, NT, info, NVo, n_peeled, n_in_bone_final)``; counts into ``gaps``."""
    bones = S.surfaces[1:]
    inb = in_bone(NVc, NT, bones)
    late = inb.copy()
    if gaps is not None:
        gl = gap_tets(NVc, NT, *probes)
        gaps["tets_in_gaps_late"] = int((gl & ~inb).sum())
        late |= gl
    NVc, NT, info, NVo, n_peeled = _peel_rebuild(NVc, NT, NVo, info, late, S.surfaces,
                                                 label_tol, S.extra)
    n_in_bone_final = int(in_bone(NVc, NT, bones).sum()) if n_peeled else int(inb.sum())
    return NVc, NT, info, NVo, n_peeled, n_in_bone_final


def _fragments(NT, gl, NT2):
    """(t2,) bool: tets of ``NT2`` (``NT`` without ``gl``, nodes split) in a piece that
    the removal cut off the flesh component it belonged to."""
    c0 = tet_components(NT)[~gl]
    comp = tet_components(NT2)
    frag = np.zeros(len(NT2), bool)
    for c in np.unique(comp[comp > 0]):
        m = comp == c
        if len(np.unique(c0[m])) == 1 and (comp[c0 == c0[m][0]] != c).any():
            frag |= m
    return frag


def _cut_gap_bridges(NVc, NT, NVo, info, S: _Closed, label_tol, gaps, probes):
    """Stage 4g: the bridges the peel could not take (one tet with a face on one lid and
    its apex on the other: removing it alone would pinch the apex, so the manifold rule
    keeps it). The tets in the air of the gaps still bridged end to end are removed at
    once, and a node the two sides then share alone is split in two; only those (removing
    every tet that reaches into a gap would take whole muscle parts out of the flesh).
    Pieces the removal cuts off would float free in a simulation: a few tets left alone in
    a gap are dropped; a larger piece (a whole lid) means the gap is not a bridge to cut,
    and nothing is removed (the report says so). Returns ``(NVc, NT, info, NVo)``; counts
    into ``gaps``."""
    _, bri, tets_of = gap_hits(NVc, NT, *probes)
    gl = tets_of(bri)
    gaps["tets_removed_together"] = 0
    gaps["nodes_split"] = 0
    gaps["fragment_tets_dropped"] = 0
    gaps["removal_skipped"] = None
    if gl.any():
        touched = np.unique(NT[gl].ravel())
        NT2, src = split_pinched_nodes(NT[~gl], touched)
        frag = _fragments(NT, gl, NT2)
        if frag.sum() > MAX_FRAGMENT_TETS:
            gaps["removal_skipped"] = f"would cut off {int(frag.sum())} tets"
            gl[:] = False
        else:
            gaps["tets_removed_together"] = int(gl.sum())
            gaps["nodes_split"] = int(len(src))
            gaps["fragment_tets_dropped"] = int(frag.sum())
            NT2 = NT2[~frag]
    if gl.any():
        rep0 = info.report
        NVc, NT, info, used = _rebuild(np.vstack([NVc, NVc[src]]), NT2, S.surfaces, label_tol)
        info.report = rep0
        if S.extra is not None:
            _label_extra(NVc, info, S.extra, label_tol)
        NVo = np.vstack([NVo, NVo[src]])[used]
    _, bri, tets_of = gap_hits(NVc, NT, *probes)
    gaps["bridged"] = int(bri.sum())
    gaps["tets_in_gaps_left"] = int(tets_of().sum())
    return NVc, NT, info, NVo


def _carry_cell_data(TVo, TT, NVo, NT, cell_data):
    """Stage 5: per-tet data of the old tet containing each new tet's centroid (in the
    opened state; nearest when none). Returns ``(cell_data, n_centroids_outside)``."""
    cd = {}
    if not cell_data:
        return cd, 0
    ct, _, c_in = locate_bary(TVo, TT, NVo[NT].mean(1))
    for k, v in cell_data.items():
        cd[k] = np.asarray(v)[ct]
    return cd, int((~c_in).sum())


def _report(op: _Opening, S: _Closed, lid_region, opt: RemeshOptions, *, NVc, NT, info, eps,
            st: dict, q, q_open, t):
    """The remesh report (``st``: the stages' counts and sub-reports)."""
    return {
        "opened": bool(op.opening), "open_deg": float(opt.open_deg), "open_mode": opt.open_mode,
        "fusion_risk_vertices": int(op.risk.sum()),
        "lid_region_vertices": int(np.sum(lid_region)) if lid_region is not None else 0,
        "lid_risk_vertices": (int((op.risk & np.asarray(lid_region, bool)).sum())
                              if lid_region is not None else 0),
        "lid_lifted_vertices": op.n_lifted, "lid_partner_vertices": op.n_partners,
        "lid_open_m": float(opt.lid_open_rel * op.eps_abs) if op.lift.any() else 0.0,
        "lid_risk_vertices_opened": (int((fusion_risk(op.SVo, S.SF, 2.0 * op.eps_abs)
                                          & np.asarray(lid_region, bool)).sum())
                                     if (lid_region is not None and op.opening) else None),
        "bad_after_closing": st["bad_closed"], "peeled_after_closing": st["peeled"],
        "tets_in_bone_after_closing": st["in_bone"], "tets_in_bone_peeled_late": st["peeled_late"],
        "tets_in_bone": st["in_bone_final"], "gaps": st["gaps"],
        "open_max_displacement_m": float(np.linalg.norm(op.U, axis=1).max()) if len(op.U) else 0.0,
        "skin_vertices_outside_old_tets": int((~op.s_in).sum()),
        "quality_open": q_open, "quality": q, "relax_iterations": int(st["n_it"]),
        "quality_pass": st["q_pass"], "quality_pass_after_peel": st["q_pass2"],
        "sliver_repair": st["q_repair"],
        "skin_nodes_closed_by_interpolation": st["n_unprojected"],
        "new_tets_centroid_outside_old": st["n_cd_out"],
        "tetwild": info.report,
        "settings": {"edge_length_m": opt.edge_length_m, "epsilon_rel": opt.epsilon_rel,
                     "epsilon_rel_used": eps,
                     "num_opt_iter": opt.num_opt_iter, "stop_energy": opt.stop_energy,
                     "min_dihedral_deg": opt.min_dihedral_deg},
        "seconds": {k: round(v, 3) for k, v in t.items()},
        "ears_horns": ({"boundary_faces": int((info.bface_label == LABEL_EARS).sum()),
                        "input_triangles": int(len(S.EF)),
                        "tets_beyond_skin": int((geometry.winding_number(S.SV, S.SF, NVc[NT].mean(1))
                                                 < 0.5).sum())}
                       if S.has_extra else None),
    }


def _remesh_once(TV, TT, *, skin, cranium, jaw, cranium_nodes=(), jaw_nodes=(), joint=None,
           open_deg: float = 0.0, shrink=None, cell_data=None, edge_length_m: float = 0.007,
           epsilon_rel: float = 2e-3, num_opt_iter: int = 20, stop_energy: float = 10.0,
           min_dihedral_deg: float = 5.0, relax_iters: int = 30,
           open_mode: str = "auto", extra=None,
           quality_pass: bool = True, lid_region=None, lid_open_rel: float = 1.0,
           lid_taper: float = 0.0, lid_axis=None, lid_partners: bool = True,
           gap_peel: bool = True) -> RemeshResult:
    """Rebuild the flesh tets once (module docstring; :func:`remesh` adds the retries).

    Parameters
    ----------
    TV : (n, 3), TT : (t, 4) — the morphed flesh (canonical metres)
    skin : (V, F) the morphed closed skin; cranium, jaw : (V, F) closed bones
    cranium_nodes, jaw_nodes : nodes of ``TT`` on the cranium / jaw (opening constraints)
    joint : ``(point (3,), axis (3,))`` of the jaw hinge; the jaw opens by ``-open_deg``
        about ``axis`` (the template joint's rule: chin down and back)
    shrink : optional edge-spring rest-length factors (eyelids), see :func:`open_flesh`
    cell_data : {name: (t, ...) array} per old tet, carried to the new tets
    edge_length_m, epsilon_rel, num_opt_iter, stop_energy, min_dihedral_deg : fTetWild and
        sliver peeling (see :func:`anatomorph.tasks.tetwild.whole_domain_tets`)
    open_mode : ``"auto"`` opens only when some skin vertex faces skin across less than
        twice the fTetWild envelope (:func:`fusion_risk`: closed lips or eyelids that the
        remesh could fuse); ``"always"``; ``"never"``
    lid_region : optional (n_s,) bool, the skin vertices around the eyes; those of them at
        fusion risk are pushed apart by ``lid_open_rel`` times the fTetWild envelope per
        side (:func:`lid_push`) during the opening (``open_mode`` "auto": only when some
        vertex is at risk); ``None`` or ``lid_open_rel = 0``: no eyelid opening;
        ``lid_axis``: the up direction, the lids then move along it (:func:`lid_push`);
        ``lid_taper``: the push fades out over that many pushes' lengths towards the
        region's ends (:func:`lid_push`); ``lid_partners``: the skin facing those vertices
        across their gap (:func:`facing_partners`, in the region) is lifted too, so both
        lids move apart
    gap_peel : with ``lid_region``, the tets that reach into the air of a lid or lip gap of
        the closed skin (:func:`gap_probes` of the region, :func:`gap_tets`) are peeled
        with the bad tets after closing and again after the repairs (boundary kept a
        manifold); then the tets of the gaps still bridged end to end are removed
        together (:func:`split_pinched_nodes` for the nodes the two sides then share
        alone, at most :data:`MAX_FRAGMENT_TETS` cut off); the report's ``gaps`` gives
        the gaps bridged after closing and at the end, and what was removed
    quality_pass : the final node-smoothing pass on the tets under ``min_dihedral_deg``
        (:func:`improve_quality`, boundary fixed) before the closing peel
    extra : optional ``(V, F)`` closed surface of flesh beyond the skin (the ears / horns
        of :mod:`tasks.ears_horns`, overlapping the skin a little): meshed together with
        the flesh (the union of both volumes), its outer faces labelled
        :data:`LABEL_EARS`; the skin binding stays on the skin's own triangles
    """
    opt = RemeshOptions(open_deg=open_deg, edge_length_m=edge_length_m, epsilon_rel=epsilon_rel,
                        num_opt_iter=num_opt_iter, stop_energy=stop_energy,
                        min_dihedral_deg=min_dihedral_deg, relax_iters=relax_iters,
                        open_mode=open_mode, quality_pass=quality_pass,
                        lid_open_rel=lid_open_rel, lid_taper=lid_taper, lid_axis=lid_axis,
                        lid_partners=lid_partners, gap_peel=gap_peel)
    t = {}
    t0 = time.perf_counter()
    TV, TT = geometry.validate_tets(TV, TT, name="the flesh")
    S = _closed_surfaces(skin, cranium, jaw, extra)
    # 1. open
    op = _open(TV, TT, S, cranium_nodes=cranium_nodes, jaw_nodes=jaw_nodes, joint=joint,
               shrink=shrink, lid_region=lid_region, opt=opt)
    t["open"] = time.perf_counter() - t0
    # 2. re-tetrahedralize the opened flesh
    t1 = time.perf_counter()
    NV, NT, info, eps = _retetrahedralize(op, S, opt)
    label_tol = float(info.report["settings"]["label_tol_m"])
    envelope_m = float(info.report["settings"]["epsilon_m"])
    t["tetwild"] = time.perf_counter() - t1
    # 3. close
    t2 = time.perf_counter()
    NVo, NVc = _close(NV, TT, info, op, S, joint=joint, opt=opt)
    # 4. relax the interior and smooth, then peel what closing spoiled
    st = {}
    NVc, st["n_it"], st["q_pass"] = _relax_interior(NVc, NVo, NT, info, opt)
    NVc, NT, info, NVo, counts, gaps, probes = _peel_after_closing(NVc, NT, NVo, info, S,
                                                                   lid_region, label_tol, opt)
    st.update(counts)
    NVc, st["q_pass2"] = _quality_after_peel(NVc, NT, info, opt)
    NVc, st["n_unprojected"] = _unproject_inverted(NVc, NT, NVo, info, TT, op)
    # 4e. local repair of what is left under the threshold (tets with no free node: four
    # skin nodes at the lips after closing): edge removal / flips and boundary nodes slid
    # along their own surface (:mod:`tasks.target.remesh.repair`)
    st["q_repair"] = None
    if opt.quality_pass and (_tet_score(NVc, NT) < opt.min_dihedral_deg).any():
        surfs = S.surfaces + ([S.extra] if S.has_extra else [])
        NVc, NT, info, NVo, st["q_repair"] = _repair(NVc, NT, info, NVo, surfs, label_tol,
                                                     opt.min_dihedral_deg, S.has_extra,
                                                     envelope_m)
    NVc, NT, info, NVo, st["peeled_late"], st["in_bone_final"] = _peel_late(
        NVc, NT, NVo, info, S, label_tol, gaps, probes)
    if gaps is not None:
        NVc, NT, info, NVo = _cut_gap_bridges(NVc, NT, NVo, info, S, label_tol, gaps, probes)
    st["gaps"] = gaps
    t["close_relax"] = time.perf_counter() - t2
    # 5. per-tet data
    t3 = time.perf_counter()
    cd, st["n_cd_out"] = _carry_cell_data(op.TVo, TT, NVo, NT, cell_data)
    t["carry"] = time.perf_counter() - t3
    q = tetmesh.quality(NVc, NT)
    q_open = tetmesh.quality(NVo, NT)
    t["total"] = time.perf_counter() - t0
    report = _report(op, S, lid_region, opt, NVc=NVc, NT=NT, info=info, eps=eps, st=st,
                     q=q, q_open=q_open, t=t)
    return RemeshResult(TV=NVc, TT=NT, info=info, cell_data=cd, TV_open=NVo, skin_open=op.SVo,
                        jaw_open=op.JVo, report=report)


def _remesh_local(TV, TT, *, skin, cranium, jaw, cranium_nodes=(), jaw_nodes=(), cell_data=None,
                  lid_region=None, extra=None, edge_length_m: float = 0.007,
                  epsilon_rel: float = 2e-3, min_dihedral_deg: float = 5.0,
                  relax_iters: int = 30, gap_peel: bool = True, max_repair_frac: float = 0.1,
                  **_whole_only):
    """The local strategy (:mod:`tasks.target.remesh.local`): the morphed tets repaired
    where they are bad, the rest kept. The labelling tolerance and the boundary-flip
    envelope follow the whole path's rule for the same settings (fTetWild's envelope
    ``epsilon_rel`` of the diagonal, :meth:`tetwild.FleshTetsOptions.label_tol`), so both
    paths label alike. The options only the whole path uses (opening, fTetWild) are
    ignored. Returns ``(result or None, why not, checks)``: None when the strategy does
    not apply (``extra``: flesh beyond the skin has no morphed tets) or the result misses a
    guarantee (:func:`tasks.target.remesh.local.guarantees`, and no tet in a bone)."""
    from anatomorph.tasks.target.remesh import local

    t0 = time.perf_counter()
    TV, TT = geometry.validate_tets(TV, TT, name="the flesh")
    S = _closed_surfaces(skin, cranium, jaw, extra)
    if S.has_extra:
        return None, "ears / horns beyond the skin: the morphed tets do not reach them", None
    allV = np.vstack([S.SV, S.CV, S.JV])
    diag = float(np.linalg.norm(allV.max(0) - allV.min(0)))
    tw = tetwild.FleshTetsOptions(edge_length_rel=edge_length_m / diag, epsilon_rel=epsilon_rel,
                                  min_dihedral_deg=min_dihedral_deg)
    label_tol = tw.label_tol(diag)

    def cut(NV, NT, NVo, info, probes, gaps):
        return _cut_gap_bridges(NV, NT, NVo, info, S, label_tol, gaps, probes)

    NV, NT, info, X, probes, rep = local.local_repair(
        TV, TT, surfaces=S.surfaces, cranium_nodes=cranium_nodes, jaw_nodes=jaw_nodes,
        lid_region=lid_region, label_tol=label_tol, min_dihedral_deg=min_dihedral_deg,
        relax_iters=relax_iters, gap_peel=gap_peel, envelope_m=epsilon_rel * diag,
        cut_gap_bridges=cut, max_repair_frac=max_repair_frac)
    if rep["skipped"]:
        return None, "local repair not tried: " + rep["skipped"], None
    cd, n_out = _carry_cell_data(X, TT, NV, NT, cell_data)
    checks = local.guarantees(NV, NT, info, min_dihedral_deg=min_dihedral_deg, probes=probes,
                              cell_data=cd, n_components_max=int(tet_components(TT).max()) + 1)
    if rep["in_bone_final"]:
        checks["failed"].append(f"{rep['in_bone_final']} tets in a bone")
        checks["ok"] = False
    if not checks["ok"]:
        return None, "local repair missed: " + "; ".join(checks["failed"]), checks
    q = tetmesh.quality(NV, NT)
    info.tet_min_dihedral = tetmesh.dihedral_angles(NV, NT).min(1)
    sec = time.perf_counter() - t0
    report = {"local": rep, "quality": q, "quality_open": q, "gaps": rep["gaps"],
              "tets_in_bone": rep["in_bone_final"], "new_tets_centroid_outside_old": n_out,
              "tets_kept_unchanged": int(_unchanged(X, TT, NV, NT)),
              "settings": {"edge_length_m": edge_length_m, "epsilon_rel": epsilon_rel,
                           "label_tol_m": label_tol, "min_dihedral_deg": min_dihedral_deg},
              "attempts": [], "quality_ok": True, "seconds": {"total": round(sec, 3)}}
    if rep["gaps"] is not None:
        report["gaps"] = dict(rep["gaps"], bridged=checks["bridged"])
    return (RemeshResult(TV=NV, TT=NT, info=info, cell_data=cd, TV_open=NV.copy(),
                         skin_open=S.SV, jaw_open=S.JV, report=report), None, checks)


def _unchanged(X, TT, NV, NT) -> int:
    """How many tets of ``(NV, NT)`` are tets of ``(X, TT)`` with the same four node
    positions, bit for bit (in the same order)."""
    a = np.ascontiguousarray(X[TT].reshape(len(TT), -1)).view(np.dtype((np.void, 96)))
    b = np.ascontiguousarray(NV[NT].reshape(len(NT), -1)).view(np.dtype((np.void, 96)))
    return int(np.isin(b.ravel(), a.ravel()).sum())
