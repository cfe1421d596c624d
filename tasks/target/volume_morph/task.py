"""Cached ``volume_morph`` step (§8 end): the template anatomy carried
along by the 3D Poisson field of the morphed skin's displacements. See
:mod:`tasks.target.volume_morph.core`; the grid system comes from
:mod:`tasks.template.grid_system.task` (cached with the template).

Inputs (canonical frame, metres): the template's ``skin``, ``tets_npz``, ``cranium``,
``jaw``, ``joint``, ``parts``, ``muscles`` (and optionally the adapted ``tongue`` mesh,
which supersedes ``parts``' tongue), the target's ``morphed_skin`` (template vertex
order) and the template ``system``.

Outputs
-------
``tets`` VTU (point data ``displacement``; cell data ``volume_m3``, ``min_dihedral_deg``),
``tets_npz`` (the template's NPZ with ``TV`` morphed, ``TV_template`` added), ``cranium``,
``jaw`` (PLY), ``joint`` (JSON: condyles morphed, axis recomputed, the rest kept),
``parts`` (NPZ, same keys as the template's, ``*_V`` morphed), ``tongue`` (PLY, when given),
``muscles`` (JSON, the template_muscles format with refitted ``control_points``),
``muscle_surfaces`` (NPZ ``<name>_V`` / ``<name>_F``), ``report`` (JSON: inverted tets,
dihedral angles before/after, bone flips, muscle refit RMS, timings).
"""

from __future__ import annotations

import time

import numpy as np

from anatomorph.tasks.steps import step
from anatomorph.tasks.store import Ref
from anatomorph.tasks.errors import InputError, MeshError
from anatomorph.tasks.poisson import grid3d
from anatomorph.tasks.template.muscles import core as mcore
from anatomorph.tasks import tetmesh
from anatomorph.tasks.target.volume_morph import core


#: the last restored grid system, by digest: a batch worker morphing many targets loads
#: (and verifies) the ~300 MB factor once, not once per target
_SYSTEM_MEMO: dict = {}


def load_system(store, ref: Ref) -> grid3d.GridSystem:
    S = _SYSTEM_MEMO.get(ref.digest)
    if S is None:
        S = grid3d.GridSystem.from_arrays(store.load_arrays(ref))
        _SYSTEM_MEMO.clear()
        _SYSTEM_MEMO[ref.digest] = S
    return S


def _muscle_tuple(m: dict):
    L = np.asarray(m["control_points"], np.float64)
    kn = [np.asarray(k, np.float64) for k in m["knots"]]
    return L, tuple(int(x) for x in m["degree"]), bool(m["periodic_u"]), kn


@step("volume_morph", 2)
def volume_morph(ctx, skin: Ref, tets_npz: Ref, cranium: Ref, jaw: Ref, joint: Ref, parts: Ref,
                 muscles: Ref, morphed_skin: Ref, system: Ref, tongue: Ref | None = None, *,
                 muscle_res: tuple = (24, 6, 3), snap_skin: bool = False,
                 muscle_margin_mm: float | None = 0.5) -> dict:
    """Morph the template anatomy onto the target (see the module docstring)."""
    t0 = time.perf_counter()
    V, F, _ = ctx.store.load_mesh(skin)
    Vn, Fn, _ = ctx.store.load_mesh(morphed_skin)
    if Vn.shape != V.shape or (len(Fn) and not np.array_equal(Fn, F)):
        raise InputError(f"morphed skin {morphed_skin}", f"has {len(Vn)} vertices / {len(Fn)} "
                         f"faces; the template skin has {len(V)} / {len(F)} (same order needed)")
    S = load_system(ctx.store, system)
    if S.n_skin != len(V):
        raise InputError(f"grid system {system}", f"built for {S.n_skin} skin vertices, the "
                         f"template skin has {len(V)}")
    T = ctx.store.load_arrays(tets_npz)
    CV, CF, _ = ctx.store.load_mesh(cranium)
    JV, JF, _ = ctx.store.load_mesh(jaw)
    J = ctx.store.load_json(joint)
    P = ctx.store.load_arrays(parts)
    M = ctx.store.load_json(muscles)
    pv = {k[:-2]: P[k] for k in sorted(P) if k.endswith("_V")}
    if tongue is not None:
        TgV, TgF, _ = ctx.store.load_mesh(tongue)
        pv["tongue_adapted"] = TgV
    pts = {k: np.asarray(J[k], np.float64) for k in ("condyle_left", "condyle_right") if k in J}
    t_load = time.perf_counter() - t0
    try:
        res = core.morph(S, V, F, Vn, TV=T["TV"], TT=T["TT"], cranium=(CV, CF), jaw=(JV, JF),
                         parts=pv, points=pts, muscles=[_muscle_tuple(m) for m in M["muscles"]],
                         skin_binding=(T["skin_nodes"], T["skin_face"], T["skin_bary"]),
                         snap_skin=bool(snap_skin),
                         muscle_margin=None if muscle_margin_mm is None else float(muscle_margin_mm) * 1e-3,
                         muscle_check_res=tuple(int(x) for x in muscle_res))
    except MeshError as e:
        raise InputError(f"morphed skin {morphed_skin}", str(e)) from e
    t1 = time.perf_counter()
    TT = T["TT"]
    # outputs
    tets_arr = dict(T)
    tets_arr["TV_template"] = T["TV"]
    tets_arr["TV"] = res.TV
    vol = tetmesh.tet_volumes(res.TV, TT)
    mind = tetmesh.dihedral_angles(res.TV, TT).min(1)
    vtu = tetmesh.vtu_bytes(res.TV, TT, {"displacement": res.TV - T["TV"]},
                    {"volume_m3": vol, "min_dihedral_deg": mind})
    J2 = dict(J)
    for k, p in res.points.items():
        J2[k] = p.reshape(-1).tolist()
    if "condyle_left" in res.points and "condyle_right" in res.points:
        ax = res.points["condyle_right"].reshape(-1) - res.points["condyle_left"].reshape(-1)
        J2["axis"] = (ax / np.linalg.norm(ax)).tolist()
    J2["morphed"] = "condyles moved by the volume morph; axis recomputed"
    P2 = dict(P)
    for k, Vp in res.parts.items():
        if k != "tongue_adapted":
            P2[f"{k}_V"] = Vp
    M2 = dict(M)
    M2["muscles"] = []
    surf = {}
    for m, L in zip(M["muscles"], res.muscles):
        m2 = dict(m)
        m2["control_points"] = L.tolist()
        M2["muscles"].append(m2)
        mm = mcore.Muscle(name=m["name"], side=m["side"], shape=m["shape"], lattice=L,
                          degree=tuple(m["degree"]), periodic_u=bool(m["periodic_u"]),
                          table=m.get("table", ""))
        surf[f"{m['name']}_V"], surf[f"{m['name']}_F"] = mcore.surface_mesh(mm, tuple(muscle_res))
    M2["frame"] = M.get("frame", "canonical, metres")
    report = dict(res.report)
    seconds = {**report.pop("seconds"), "load": t_load, "outputs": time.perf_counter() - t1}
    for part, sec in seconds.items():
        ctx.time(part, sec)
    report["grid"] = {"spacing_m": S.h, "shape": [int(x) for x in S.shape],
                      "unknowns": int(S.n_inside), "method": S.solver.method}
    qa = report["tets_after"]
    ctx.log(f"{qa['n_inverted']} inverted tets of {qa['n_tets']}, min dihedral "
            f"{qa['min_dihedral_deg']['min']:.1f} deg, solve {seconds['solve']:.2f} s")
    out = {"tets": ctx.store.put_bytes(vtu, "file", ".vtu"),
           "tets_npz": ctx.store.put_arrays(**tets_arr),
           "cranium": ctx.store.put_mesh(res.cranium, CF),
           "jaw": ctx.store.put_mesh(res.jaw, JF),
           "joint": ctx.store.put_json(J2),
           "parts": ctx.store.put_arrays(**P2),
           "muscles": ctx.store.put_json(M2),
           "muscle_surfaces": ctx.store.put_arrays(**surf),
           "report": ctx.store.put_json(report)}
    if tongue is not None:
        out["tongue"] = ctx.store.put_mesh(res.parts["tongue_adapted"], TgF)
    return out
