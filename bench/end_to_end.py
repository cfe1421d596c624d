"""From the morphed skin to the exported model, per target: volume_morph -> collisions ->
remesh -> export_model, per-step and total wall time, peak memory, and the model checks.

    nice -n 10 .venv/bin/python bench/end_to_end.py [--heads 2] [--embed] [--open-deg 3]
        [--set remesh.num_opt_iter=10 ...]

The template comes from the store (resolve mode: build it first with ``anatomorph template
build``). Until the surface morph lands, the morphed skin of each varied HM08 head
(tasks/heads, canonical pose) is the exact oracle of bench/volume_morph.py; the lead will
switch this to the real pipeline (ingest ... surface_morph). ``--embed`` also runs the
template_embed step (muscle ids and fibres per tet; a template step, cached after the
first run). The export uses a known similarity (scale 10, a rotation, a translation:
HM08's decimetres) as ``T_canonical_to_target``. Every step is the cached step in
direct mode on the shared store, with fresh inputs per head (so each one runs); the
second pass of a head (``--again``) shows the cache-hit time.

Columns: seconds per step; ``peak MB`` = the process's VmHWM after the head (monotonic
over the heads: the largest one counts); ``inv``/``min dih`` of the volume-morphed tets
and of the remeshed ones; ``across`` = inner-surface samples still across the skin after
the collisions step; ``skin dev mm`` = max distance of the remeshed skin nodes from the
morphed skin; ``mus out`` = fraction of muscle-surface vertices outside the skin.

Goal: <= 5 min per target (the four steps' seconds summed) for ~100k triangles on 2
cores. Records bench/results/end_to_end.json / .md (bench/harness.py); the exit code is
1 when the goal is missed.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.steps import resolving, run_context  # noqa: E402
from anatomorph.tasks.store import Store  # noqa: E402


def peak_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1e3
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3


def template_refs(store):
    """The template artifacts this bench needs (resolve mode: nothing is computed). Only
    the steps it needs are resolved, so a template step added later and not built yet
    does not stop it."""
    from anatomorph.flows.build_template import template_steps
    from anatomorph.tasks.steps import NeedsCompute

    try:
        with resolving(store, "template"):
            return template_steps({})
    except NeedsCompute:
        pass
    from anatomorph.tasks.sources.task import pin_params, sources
    from anatomorph.tasks.template.bones.task import template_bones
    from anatomorph.tasks.template.muscles.task import template_muscles
    from anatomorph.tasks.template.skin.task import template_skin
    from anatomorph.tasks.template.tets.task import template_tets
    from anatomorph.tasks.template.grid_system.task import template_grid_system

    with resolving(store, "template"):
        anny = sources(**pin_params("anny"))["manifest"]
        myo = sources(**pin_params("myo-sim"))["manifest"]
        skin = template_skin(sources=anny)
        bones = template_bones(skin=skin["skin"], landmarks=skin["landmarks"], parts=skin["parts"],
                               sources={"anny": anny, "myo-sim": myo})
        mus = template_muscles(skin=bones["skin"], landmarks=skin["landmarks"],
                               cranium=bones["cranium"], jaw=bones["jaw"])
        tets = template_tets(skin=bones["skin"], cranium=bones["cranium"], jaw=bones["jaw"])
        grid = template_grid_system(skin=bones["skin"])
    return {"grid_system": grid["system"], "tets_npz": tets["tets_npz"], "muscles": mus["muscles"],
            "skin": bones["skin"], "tongue": bones["tongue"], "parts": skin["parts"],
            "cranium": bones["cranium"], "jaw": bones["jaw"], "joint": bones["joint"]}


def eyelid_gap(store, rm, co, Vn, F, rr, mouth=False):
    """Eyelid figures of one remesh: skin vertices at fusion risk in the eyelid region
    (``risk``; ``lifted``, ``lift_mm`` per side; ``risk_opened``: still at risk on the
    opened skin), and the gap on the closed result: for each of them whose normal ray
    meets facing skin (the other lid) within twice the envelope, the probe at the middle
    of that gap: ``fused`` = probes some new tet covers (0 = the lids stay apart there),
    ``gap_med_mm`` the median skin gap at those probes, ``d_med_mm`` / ``d_min_mm`` the
    probes' median / min distance to the new boundary (half the gap where open). With
    ``mouth``: the same for the skin at fusion risk outside the eyelid region (the lips;
    their closed gaps are mostly < 0.5 mm, under the chordal error of 7 mm tets, so a
    "fused" probe there may only be the new surface's sag)."""
    from models import facing_gaps
    from anatomorph.tasks.target.remesh import core as rc
    from anatomorph.tasks.target.remesh.task import eyelid_region
    from anatomorph.tasks import geometry, tetmesh

    P = store.load_arrays(co["parts"])
    R = store.load_arrays(rm["tets_npz"])
    TV, TT = R["TV"], R["TT"]
    allV = np.vstack([Vn, store.load_mesh(co["cranium"])[0], store.load_mesh(co["jaw"])[0]])
    eps = rr["settings"]["epsilon_rel"] * float(np.linalg.norm(np.ptp(allV, axis=0)))
    reg = eyelid_region(Vn, [P["eye_l_V"], P["eye_r_V"]], 8e-3)
    if mouth:
        reg = ~reg
    at = np.flatnonzero(reg & rc.fusion_risk(Vn, F, 2.0 * eps))
    out = {"region": int(reg.sum()), "risk": int(len(at))}
    if not mouth:
        out.update(lifted=rr.get("lid_lifted_vertices"), partners=rr.get("lid_partner_vertices"),
                   lift_mm=round(1e3 * rr.get("lid_open_m", 0.0), 2),
                   risk_opened=rr.get("lid_risk_vertices_opened"))
    if not len(at):
        return out
    g, N = facing_gaps(Vn, F, at)
    sel = g < 2.0 * eps
    out["gap_probes"] = int(sel.sum())
    if not sel.any():
        return out
    q = Vn[at[sel]] + 0.5 * g[sel, None] * N[at[sel]]
    _, _, ins = rc.locate_bary(TV, TT, q)
    BF, _, _ = tetmesh.boundary_faces(TT)
    d, _, _ = geometry.closest_points(TV, BF, q)
    out.update(fused=int(ins.sum()), gap_med_mm=round(1e3 * float(np.median(g[sel])), 3),
               d_med_mm=round(1e3 * float(np.median(d)), 3),
               d_min_mm=round(1e3 * float(d[~ins].min()), 3) if (~ins).any() else None)
    if not mouth and ins.any():   # where the lids' probes are meshed over (canonical mm)
        out["fused_at_mm"] = [np.round(1e3 * Vn[v], 1).tolist() for v in at[sel][ins][:10]]
    return out


def parse_set(items):
    out = {}
    for it in items:
        k, v = it.split("=", 1)
        s, p = k.split(".", 1)
        try:
            v = json.loads(v)
        except ValueError:
            pass
        out.setdefault(s, {})[p] = v
    return out


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default=None, help="cache root (default: $ANATOMORPH_CACHE or cache/)")
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--embed", action="store_true")
    ap.add_argument("--again", action="store_true")
    ap.add_argument("--out", default="")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--template-refs", default="",
                    help="JSON of template Refs (when the template in the store is being rebuilt)")
    a = ap.parse_args(argv)
    res = Result("end_to_end").tee()
    res.figures["heads"] = []
    sets = parse_set(a.set)
    from anatomorph.tasks.target.collisions.task import collisions
    from anatomorph.tasks.target.export.model import export_model
    from anatomorph.tasks.heads.core import load_head_data, random_spec
    from anatomorph.tasks.target.remesh.task import remesh
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks import geometry
    from anatomorph.tasks.target.volume_morph.task import volume_morph
    from volume_morph import oracle_skin
    from tests.remesh.shapes import similarity

    store = Store(a.cache)
    if a.template_refs:   # a JSON {name: {kind, digest, ext}} of an earlier build
        from anatomorph.tasks.store import Ref
        tpl = {k: Ref(**v) for k, v in json.loads(Path(a.template_refs).read_text()).items()}
    else:
        tpl = template_refs(store)
    emb = None
    if a.embed:
        from anatomorph.tasks.template.embed.task import template_embed
        t0 = time.perf_counter()
        with run_context(store, "template", mode="direct"):
            emb = template_embed(tets_npz=tpl["tets_npz"], muscles=tpl["muscles"], skin=tpl["skin"])
        print(f"template_embed: {time.perf_counter() - t0:.1f} s (cached after the first run)")
    V, F, fields = store.load_mesh(tpl["skin"])
    hv = np.asarray(fields["hm08_vid"]).astype(np.int64)
    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    T = similarity(angle=0.4, axis=(0.2, 1.0, 0.1), scale=10.0, t=(0.1, 1.5, -0.2))
    ori = store.put_json({"T_canonical_to_target": T.tolist(),
                          "T_target_to_canonical": np.linalg.inv(T).tolist()})
    hdr = (f"{'head':>4} {'vmorph':>6} {'collis':>6} {'remesh':>6} {'export':>6} {'total':>6} "
           f"{'peak MB':>7} {'vm inv':>6} {'vm dih':>6} {'across':>6} {'tets':>6} {'inv':>3} "
           f"{'min dih':>7} {'<5':>3} {'skin dev mm':>11} {'mus out':>7}")
    print(hdr)
    for seed in range(a.first, a.first + a.heads):
        spec = random_spec(seed, pose="identity", modifiers=data.modifiers)
        Vn = oracle_skin(V, F, hv, data, spec)
        mref = store.put_mesh(Vn, F)
        for rep in range(2 if a.again else 1):
            sec = {}
            with run_context(store, f"e2e-{seed}", mode="direct") as rc:
                t0 = time.perf_counter()
                vm = volume_morph(skin=tpl["skin"], tets_npz=tpl["tets_npz"], cranium=tpl["cranium"],
                                  jaw=tpl["jaw"], joint=tpl["joint"], parts=tpl["parts"],
                                  muscles=tpl["muscles"], morphed_skin=mref, system=tpl["grid_system"],
                                  tongue=tpl["tongue"], **sets.get("volume_morph", {}))
                sec["volume_morph"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                co = collisions(morphed_skin=mref, cranium=vm["cranium"], jaw=vm["jaw"],
                                parts=vm["parts"], tongue=vm["tongue"], **sets.get("collisions", {}))
                sec["collisions"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                rm = remesh(tets_npz=vm["tets_npz"], morphed_skin=mref, cranium=co["cranium"],
                            jaw=co["jaw"], joint=vm["joint"], embed=emb["embed"] if emb else None,
                            muscles=tpl["muscles"], parts=co["parts"], **sets.get("remesh", {}))
                sec["remesh"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                ex = export_model(tets_npz=rm["tets_npz"], cranium=co["cranium"], jaw=co["jaw"],
                                  joint=vm["joint"], parts=co["parts"], muscles=vm["muscles"],
                                  muscle_surfaces=vm["muscle_surfaces"], orientation=ori,
                                  skin=mref, tongue=co["tongue"],
                                  template={k: tpl[k] for k in ("skin", "tets_npz", "muscles",
                                                                "cranium", "jaw", "grid_system")},
                                  name=f"hm08-{seed}", **sets.get("export_model", {}))
                sec["export"] = time.perf_counter() - t0
            vr = store.load_json(vm["report"])
            cr = store.load_json(co["report"])
            rr = store.load_json(rm["report"])
            rr["seconds"] = {k.removeprefix("seconds."): v for e in rc.events if e.step == "remesh"
                             for k, v in e.timings.items() if k.startswith("seconds.")}  # not in the artifact
            R = store.load_arrays(rm["tets_npz"])
            d, _, _ = geometry.closest_points(Vn, F, R["TV"][R["skin_nodes"]])
            MS = store.load_arrays(vm["muscle_surfaces"])
            P = np.vstack([MS[k] for k in sorted(MS) if k.endswith("_V")])
            mout = float((geometry.winding_number(Vn, F, P) < 0.5).mean())
            q = rr["quality"]
            across = sum(r["after"]["samples_across"] for r in cr.values())
            print(f"{seed:4d} {sec['volume_morph']:6.1f} {sec['collisions']:6.1f} {sec['remesh']:6.1f} "
                  f"{sec['export']:6.1f} {sum(sec.values()):6.1f} {peak_mb():7.0f} "
                  f"{vr['tets_after']['n_inverted']:6d} {vr['tets_after']['min_dihedral_deg']['min']:6.2f} "
                  f"{across:6d} {q['n_tets']:6d} {q['n_inverted']:3d} {q['min_dihedral_deg']['min']:7.2f} "
                  f"{q['n_below_5deg']:3d} {1e3 * d.max():11.3f} {mout:7.3f}", flush=True)
            res.figures["heads"].append({
                "head": seed, "pass": rep, "seconds": sec, "total_s": sum(sec.values()), "peak_mb": peak_mb(),
                "vm_inverted": vr["tets_after"]["n_inverted"], "vm_min_dih": vr["tets_after"]["min_dihedral_deg"]["min"],
                "across": across, "tets": q["n_tets"], "inverted": q["n_inverted"],
                "min_dih": q["min_dihedral_deg"]["min"], "below_5deg": q["n_below_5deg"],
                "skin_dev_mm": 1e3 * float(d.max()), "muscle_out": mout})
            print("      eyelids", eyelid_gap(store, rm, co, Vn, F, rr), flush=True)
            print("      mouth", eyelid_gap(store, rm, co, Vn, F, rr, mouth=True), flush=True)
            print("      quality", {"attempts": [(a["n_tets"], a["n_inverted"], round(a["min_dihedral_deg"], 2),
                                                  a["n_below"]) for a in rr.get("attempts", [])],
                                    "sliver_repair": rr.get("sliver_repair")}, flush=True)
            if rep == 0:
                print("      remesh seconds", rr["seconds"], "open quality min",
                      round(rr["quality_open"]["min_dihedral_deg"]["min"], 2),
                      "collisions", {k: (v["before"]["samples_across"], v["after"]["samples_across"],
                                         round(1e3 * v["max_move_m"], 2)) for k, v in cr.items()},
                      flush=True)
        if a.out:
            od = Path(a.out) / f"hm08-{seed}"
            for k, r in ex.items():
                p = od / k
                p.parent.mkdir(parents=True, exist_ok=True)
                p.write_bytes(store.get_bytes(r))
            print("      wrote", od)
    cold = [h["total_s"] for h in res.figures["heads"] if h["pass"] == 0]
    res.goal("slowest target, seconds (volume_morph .. export)", max(cold, default=None), "<=", 300)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
