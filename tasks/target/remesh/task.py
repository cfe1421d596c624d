"""Cached ``remesh`` step (§9): new flesh tets from the morphed skin and
bones, with the mouth opened during meshing. See :mod:`tasks.target.remesh.core`.

Inputs (canonical frame, metres): ``tets_npz`` (the volume morph's: ``TV`` morphed,
``TV_template``, ``TT``, ``bface``/``bface_label`` of the template connectivity),
``morphed_skin`` (template vertex order), ``cranium``, ``jaw`` (collision-free ones when
the collisions step ran), ``joint`` (the morphed joint: condyles, axis), optional
``embed`` (template_embed: per template tet ``muscle_id``, ``weight``, ``fibre``) and
``muscles`` (names, for the eyelid region), optional ``ears`` (tasks/target/ears_horns ``region``
NPZ: the ear / horn volume beyond the skin, meshed with the flesh; label 4), optional
``parts`` (the collisions step's parts NPZ: ``eye_l_V`` / ``eye_r_V``): the eyelid region
is the skin within the eye radius + ``eyelid_margin_mm`` of each eye's centre, and its
vertices at fusion risk and the skin facing them (``lid_partners``) are pushed apart by
``lid_open_rel`` times the fTetWild envelope per side during the remesh
(:func:`tasks.target.remesh.core.lid_push`), then closed again. With ``lips`` (default) the
lips' slit (:func:`mouth_region`, from the parts' teeth: from ``lips_behind_mm`` behind
the most anterior incisor point forwards; with ``template_skin`` and
``template_landmarks`` also the template's lip contact region,
:func:`lips_contact_region`) is treated the same way. With ``gap_peel``
(default) the new tets that reach into the air of a lid or lip slit of the closed skin
are peeled (:func:`tasks.target.remesh.core.gap_tets`) and those of a slit still bridged are
removed (report ``gaps``).

``strategy``: ``"whole"`` (default) re-tetrahedralizes the whole flesh as above;
``"local"`` repairs the morphed tets where they are bad and keeps the rest
(:mod:`tasks.target.remesh.local`), accepted only when the result meets every guarantee
below (and no lid / lip gap bridged, every boundary face labelled and bound); else, and
with ears / horns (flesh the morphed tets do not reach), the whole path runs. Report key
``strategy``: which path ran and why.

Quality guarantee: 0 inverted tets and every minimum dihedral angle >=
``min_dihedral_deg`` (local repairs, then up to ``retries`` fTetWild re-runs with a 3 %
longer edge each; :func:`tasks.target.remesh.core.remesh`), else the step fails with an
InputError naming the worst tet (report keys ``attempts``, ``quality_ok``,
``sliver_repair``).

Outputs
-------
``tets`` VTU (point data ``surface_label``, ``skin_bound``; cell data ``volume_m3``,
``min_dihedral_deg``, ``muscle_id`` when the embedding is given), ``tets_npz`` (the
template_tets NPZ layout — ``TV``, ``TT``, ``bface``, ``bface_tet``, ``bface_label``,
skin and bone bindings (``skin_face`` indexes the morphed skin's triangles),
``tet_min_dihedral`` — plus ``muscle_id`` (t, K), ``weight`` (t, K) and ``fibre``
(t, K, 3) in the morphed frame when the embedding is given), ``report`` (JSON).
"""

from __future__ import annotations

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.target.remesh import core
from anatomorph.tasks import tetmesh

#: fTetWild settings for the per-target remesh: a 7 mm edge and 10 optimisation passes;
#: fTetWild's time is set mostly by the envelope. The envelope (relative to the bounding-
#: box diagonal) is the widest whose flesh still reaches the thin lower lid, so the
#: palpebral orbicularis oculi stays inside the flesh (bench/models.py checks it;
#: bench/end_to_end.py times it).
DEFAULT_EDGE_MM = 7.0
DEFAULT_EPSILON_REL = 3e-3
DEFAULT_OPT_ITER = 10
DEFAULT_OPEN_DEG = 3.0
SKIN, CRANIUM, JAW = 1, 2, 3
#: the lips' slit opened during the remesh reaches this far behind the front of the
#: incisors (mm, canonical), i.e. to the mouth corners: opened only in front of the
#: incisors, lip gaps near the corners stay bridged by flesh (bench/models.py counts the
#: bridged lip gaps)
LIPS_BEHIND_MM = 12.0
#: the canonical frame's up direction (mouth below the eyes along +y, the face towards
#: +x): the eyelids are pushed apart along it
CANONICAL_UP = (0.0, 1.0, 0.0)


def eyelid_region(SV, eyes, margin_m: float) -> np.ndarray:
    """Skin vertices within (radius + ``margin_m``) of an eye's centre; ``eyes`` a list of
    eye vertex arrays (centre: the mean, radius: the max distance to it)."""
    m = np.zeros(len(SV), bool)
    for E in eyes:
        E = np.asarray(E, np.float64).reshape(-1, 3)
        if not len(E):
            continue
        c = E.mean(0)
        r = float(np.linalg.norm(E - c, axis=1).max())
        m |= np.linalg.norm(SV - c, axis=1) < r + margin_m
    return m


def template_landmark_positions(V0, landmarks: dict) -> dict:
    """{name: (3,)} from the template skin's landmarks JSON (``{name: {"vid", "position"}}``):
    the vertex's position on ``V0``, or the stored position for a point that is no vertex."""
    return {k: (np.asarray(V0[int(v["vid"])], np.float64) if int(v["vid"]) >= 0
                else np.asarray(v["position"], np.float64)) for k, v in landmarks.items()}


def lips_contact_region(V0, landmarks: dict, *, corner_m: float = 3e-3, beyond_m: float = 4e-3,
                        behind_m: float = 12e-3) -> np.ndarray:
    """The lips' contact region on the template skin ``V0`` (canonical; a morphed skin is in
    template vertex order, so the mask carries over): vertices between the mouth corners
    except the last ``corner_m`` at each (the commissure), from ``beyond_m`` below the
    lower lip's landmark to ``beyond_m`` above the upper lip's, and at most ``behind_m``
    behind the corners (the lips and the front of the slit, not the deeper mouth bag or
    the nostrils). ``landmarks``: {name: (3,) template position}. bench/models.py probes
    the mouth gaps in this region."""
    V0 = np.asarray(V0, np.float64)
    cl, cr = (np.asarray(landmarks[k], np.float64) for k in ("mouth_corner_left", "mouth_corner_right"))
    zc = max(abs(cl[2]), abs(cr[2]))
    xc = min(cl[0], cr[0])
    return ((np.abs(V0[:, 2]) < zc - corner_m)
            & (V0[:, 1] > float(landmarks["lower_lip"][1]) - beyond_m)
            & (V0[:, 1] < float(landmarks["upper_lip"][1]) + beyond_m)
            & (V0[:, 0] > xc - behind_m))


def mouth_region(SV, teeth, *, half_height_m: float = 6e-3, half_width_m: float = 30e-3,
                 behind_m: float = 2e-3) -> np.ndarray:
    """The lips' slit: skin vertices in front of the incisors (x beyond the most anterior
    tooth point minus ``behind_m``), within ``half_height_m`` of the level midway between
    the upper and lower incisors' front points and ``half_width_m`` of the midline
    (canonical frame: x forward, y up, z lateral); ``teeth`` = (upper V, lower V)."""
    U, L = (np.asarray(t, np.float64).reshape(-1, 3) for t in teeth)
    if not len(U) or not len(L):
        return np.zeros(len(SV), bool)
    fu, fl = U[np.argmax(U[:, 0])], L[np.argmax(L[:, 0])]
    x0, y0 = max(fu[0], fl[0]), 0.5 * (fu[1] + fl[1])
    return ((SV[:, 0] > x0 - behind_m) & (np.abs(SV[:, 1] - y0) < half_height_m)
            & (np.abs(SV[:, 2]) < half_width_m))


@step("remesh", 4)
def remesh(ctx, tets_npz: Ref, morphed_skin: Ref, cranium: Ref, jaw: Ref, joint: Ref,
           embed: Ref | None = None, muscles: Ref | None = None, ears: Ref | None = None,
           parts: Ref | None = None, template_skin: Ref | None = None,
           template_landmarks: Ref | None = None, *, lid_open_rel: float = 1.0, eyelid_margin_mm: float = 8.0,
           lid_along_up: bool = True,
           open_deg: float = DEFAULT_OPEN_DEG, open_mode: str = "auto", eyelid_shrink: float = 1.0,
           edge_length_mm: float = DEFAULT_EDGE_MM, epsilon_rel: float = DEFAULT_EPSILON_REL,
           num_opt_iter: int = DEFAULT_OPT_ITER, min_dihedral_deg: float = 5.0,
           quality_pass: bool = True, lid_partners: bool = True, retries: int = 2,
           lips: bool = True, lips_behind_mm: float = LIPS_BEHIND_MM,
           gap_peel: bool = True, strategy: str = "whole") -> dict:
    """Re-tetrahedralize the morphed flesh (see the module docstring)."""
    A = ctx.store.load_arrays(tets_npz)
    TV, TT = np.asarray(A["TV"], np.float64), np.asarray(A["TT"], np.int64)
    SV, SF, _ = ctx.store.load_mesh(morphed_skin)
    CV, CF, _ = ctx.store.load_mesh(cranium)
    JV, JF, _ = ctx.store.load_mesh(jaw)
    J = ctx.store.load_json(joint)
    if "bface" in A:
        bf, bl = A["bface"], A["bface_label"]
    else:
        bf, _, _ = tetmesh.boundary_faces(TT)
        bl = np.zeros(len(bf), np.int64)
    cn = np.unique(bf[bl == CRANIUM].ravel())
    jn = np.unique(bf[bl == JAW].ravel())
    jt = None
    if "condyle_left" in J and "condyle_right" in J:
        cl, cr = np.asarray(J["condyle_left"], float), np.asarray(J["condyle_right"], float)
        jt = ((cl + cr) / 2, cr - cl)
    cell = {}
    names = []
    if embed is not None:
        E = ctx.store.load_arrays(embed)
        if len(E["muscle_id"]) != len(TT):
            raise InputError(f"muscle embedding {embed}", f"has {len(E['muscle_id'])} tets, "
                             f"the morphed flesh {len(TT)}")
        fib = E["fibre"]
        if "TV_template" in A:
            fib = tetmesh.deformed_fibres(np.asarray(A["TV_template"], np.float64), TV, TT, fib)
        cell = {"muscle_id": E["muscle_id"], "weight": E["weight"], "fibre": fib}
    shrink = None
    if eyelid_shrink != 1.0 and embed is not None and muscles is not None:
        names = [m["name"] for m in ctx.store.load_json(muscles)["muscles"]]
        lid = [i for i, n in enumerate(names) if "orbicularis_oculi" in n]
        in_lid = np.isin(cell["muscle_id"][:, 0], lid)
        node_lid = np.zeros(len(TV), bool)
        node_lid[TT[in_lid].ravel()] = True
        E2 = core.springs(TV, TT).edges
        shrink = np.where(node_lid[E2].all(1), float(eyelid_shrink), 1.0)
    extra = None
    if ears is not None:
        ea = ctx.store.load_arrays(ears)
        extra = (np.asarray(ea["V"], np.float64).reshape(-1, 3), np.asarray(ea["F"], np.int64).reshape(-1, 3))
        if len(extra[1]) == 0:
            extra = None
    lid_region = None
    if parts is not None and lid_open_rel > 0:
        P = ctx.store.load_arrays(parts)
        eyes = [P[k] for k in ("eye_l_V", "eye_r_V") if k in P]
        if eyes:
            lid_region = eyelid_region(SV, eyes, eyelid_margin_mm * 1e-3)
        if lips and "teeth_upper_V" in P and "teeth_lower_V" in P:
            # the lips' slit is opened like the lids (the old tets span both lips, so the
            # jaw opening alone moves both alike; bench/models.py counts the mouth probes
            # that stay fused)
            mr = mouth_region(SV, (P["teeth_upper_V"], P["teeth_lower_V"]),
                              behind_m=lips_behind_mm * 1e-3)
            if template_skin is not None and template_landmarks is not None:
                # ... and the template's lips (the slit beside the incisors' band: on the
                # statue its lower lip's corners lie 7 mm under that band, and one gap
                # there stayed bridged)
                V0 = ctx.store.load_mesh(template_skin)[0]
                if len(V0) == len(SV):
                    lmj = ctx.store.load_json(template_landmarks)["landmarks"]
                    mr = mr | lips_contact_region(V0, template_landmark_positions(V0, lmj))
            lid_region = mr if lid_region is None else (lid_region | mr)
    try:
        r = core.remesh(TV, TT, skin=(SV, SF), cranium=(CV, CF), jaw=(JV, JF), extra=extra, cranium_nodes=cn,
                        jaw_nodes=jn, joint=jt, open_deg=float(open_deg), open_mode=open_mode,
                        shrink=shrink, lid_region=lid_region, lid_open_rel=float(lid_open_rel),
                        lid_axis=CANONICAL_UP if lid_along_up else None,
                        cell_data=cell, edge_length_m=edge_length_mm * 1e-3,
                        epsilon_rel=epsilon_rel, num_opt_iter=num_opt_iter,
                        min_dihedral_deg=min_dihedral_deg, quality_pass=bool(quality_pass),
                        lid_partners=bool(lid_partners), retries=int(retries),
                        gap_peel=bool(gap_peel), strategy=str(strategy))
    except MeshError as e:
        raise InputError(f"morphed flesh {tets_npz}", str(e)) from e
    pd, cd, arrays = tetmesh.output_fields(r.TV, r.TT, r.info)
    arrays["tet_min_dihedral"] = tetmesh.dihedral_angles(r.TV, r.TT).min(1)
    cd["min_dihedral_deg"] = arrays["tet_min_dihedral"]
    cd["volume_m3"] = tetmesh.tet_volumes(r.TV, r.TT)
    for k, v in r.cell_data.items():
        arrays[k] = v
    if "muscle_id" in r.cell_data:
        cd["muscle_id"] = np.asarray(r.cell_data["muscle_id"])[:, 0]
    rep = ctx.untimed(r.report)   # the timings go to the run's events, not the artifact
    q = rep["quality"]
    sr = rep["strategy"]
    ctx.log(f"strategy {sr['ran']}" + (f" (asked {sr['requested']}: {sr['fallback_reason']})"
                                       if sr["fallback_reason"] else ""))
    if lid_region is not None and "lid_risk_vertices" in rep:
        ctx.log(f"eyelids: {rep['lid_risk_vertices']} skin vertices at fusion risk, "
                f"{rep['lid_lifted_vertices']} lifted by {1e3 * rep['lid_open_m']:.2f} mm")
    if rep.get("gaps"):
        g = rep["gaps"]
        before = (f"{g['bridged_closed']} after closing" if "bridged_closed" in g
                  else f"{g['bridged_morphed']} in the morphed tets")
        ctx.log(f"lid / lip gaps: {g['bridged']} of {g['probes']} bridged by flesh "
                f"({before}, before the gap peel)")
    ctx.log(f"{q['n_tets']} tets, {q['n_inverted']} inverted, min dihedral "
            f"{q['min_dihedral_deg']['min']:.1f} deg, {r.report['seconds']['total']:.0f} s")
    return {"tets": ctx.store.put_bytes(tetmesh.vtu_bytes(r.TV, r.TT, pd, cd), "file", ".vtu"),
            "tets_npz": ctx.store.put_arrays(**arrays),
            "report": ctx.store.put_json(rep)}
