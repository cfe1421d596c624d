"""Blendshape rig flow: every preset, every muscle at full activation (paired muscles
both sides and each side) and the jaw at a few angles, each one quasistatic solve from
rest, gathered into ``rig/rig.glb`` (one glTF morph target each), ``rig/obj/*.obj``,
``rig/rig.json`` and ``rig/preview.png``. Wiring only.

Each target is a ``simulate`` step (:func:`flows.simulate.simulate_one`) with exactly the
arguments ``anatomorph simulate --preset P`` gives it for a preset, so a preset's solve
and its rig target are one cached step, and a second rig reuses every solve. Targets with
the same load (a muscle target equal to a preset, e.g. ``frontalis`` and ``brow_raise``)
share one solve (:func:`tasks.simulation.rig.core.rig_targets`, ``same_as``). The rest
pose is the ``neutral`` preset's skin (the rig's neutral mesh, in the same frame as every
target).
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping, Sequence

from anatomorph.tasks.store import Ref, Store

#: jaw angles (degrees) of the rig's jaw targets; those outside the joint's range are left out
JAW_DEGS = (5.0, 10.0, 20.0)


def rig_plan(store: Store, refs: Mapping[str, Ref], *, jaw_degs=JAW_DEGS) -> list[dict]:
    """The rig's targets (:func:`tasks.simulation.rig.core.rig_targets`) for a model:
    the presets of ``templates/presets/``, the muscles of ``templates/muscles.json``, the
    jaw angles inside the range of the model's joint."""
    from anatomorph.tasks.simulation.rig.core import rig_targets
    from anatomorph.tasks.simulation.simulate.task import list_presets, load_preset
    from anatomorph.tasks.template.muscles.task import load_table

    presets = {n: load_preset(n) for n in list_presets()}
    muscles = [(m["name"], bool(m.get("paired", False))) for m in load_table()["muscles"]]
    joint = store.load_json(refs["joint"])
    return rig_targets(presets, muscles, jaw_degs, joint.get("range_deg", (0.0, 30.0)))


def _solve(root: str, refs, emb, src: dict, params) -> tuple[dict, str, float]:
    """One target's ``simulate`` step in a worker process (its own direct run on the
    store at ``root``; the store's lock serialises two workers on the same key):
    ``(refs, "ran" | "reused", seconds)``."""
    from anatomorph.flows.simulate import simulate_one
    from anatomorph.tasks.steps import run_context

    t0 = time.perf_counter()
    with run_context(Store(root), "simulate", mode="direct") as rc:
        res = simulate_one(refs, emb, src["name"], src["activations"], src["jaw_deg"], params)
        ev = [e for e in rc.events if e.step == "simulate"]
    return res, (ev[-1].status if ev else "ran"), time.perf_counter() - t0


def rig_steps(store: Store, refs: Mapping[str, Ref], *, jaw_degs=JAW_DEGS,
              targets: Sequence[str] | None = None, jobs: int = 1,
              params: Mapping[str, Mapping[str, Any]] | None = None,
              say: Callable[[str], None] | None = None) -> dict:
    """Solve every target (one line per target through ``say``, as each finishes) and
    assemble the rig; ``targets``: only these (names of :func:`rig_plan`, in its order; a
    target sharing a solve with one left out still gets that solve); ``jobs``: solves
    run at once (worker processes; each solve uses one BLAS thread, so more jobs than
    cores only compete). Returns the ``rig`` step's Refs plus ``"preview"`` (the
    ``rig_preview`` step's PNG, drawn from the .glb), ``"plan"`` (the targets) and
    ``"solves"`` ({target: {"status", "seconds"}})."""
    from anatomorph.flows.simulate import embedding, simulate_one
    from anatomorph.tasks.errors import InputError
    from anatomorph.tasks.previews.rig import rig_preview
    from anatomorph.tasks.simulation.rig.task import rig
    from anatomorph.tasks.simulation.simulate.task import load_preset
    from anatomorph.tasks.steps import current_run

    say = say or (lambda m: None)
    params = params or {}
    full = rig_plan(store, refs, jaw_degs=jaw_degs)
    by_name = {t["name"]: t for t in full}
    if targets is not None:
        unknown = [n for n in targets if n not in by_name]
        if unknown:
            raise InputError("rig targets", f"unknown target(s) {', '.join(unknown)}; known: "
                                            f"{', '.join(by_name)}")
        keep = set(targets)
        plan = [t for t in full if t["name"] in keep]
    else:
        plan = full
    if not plan:
        raise InputError("rig targets", "no targets to make")
    emb = embedding(refs, params)
    rc = current_run()
    n0 = load_preset("neutral")
    neutral = simulate_one(refs, emb, "neutral", n0["activations"], n0["jaw_deg"], params)
    # each distinct load once, under the name of the first target that has it
    users: dict[str, list[dict]] = {}
    for t in plan:
        users.setdefault(t["same_as"] or t["name"], []).append(t)
    solved: dict[str, dict] = {}
    solves: dict[str, dict] = {}
    width = max(len(t["name"]) for t in plan)
    done = [0]

    def report(src_name: str, res: dict, status: str, sec: float) -> None:
        solved[src_name] = res
        rep = store.load_json(res["report"])
        for j, t in enumerate(users[src_name]):
            done[0] += 1
            tag = f"  rig [{done[0]:>{len(str(len(plan)))}}/{len(plan)}] {t['name']:<{width}}"
            if j:
                solves[t["name"]] = {"status": f"same solve as {users[src_name][0]['name']}", "seconds": 0.0}
                say(f"{tag}  same solve as {users[src_name][0]['name']}")
                continue
            solves[t["name"]] = {"status": status, "seconds": round(sec, 3)}
            via = "" if t["name"] == src_name else f"  (the solve of {src_name})"
            say(f"{tag}  {status:<6} {sec:7.1f} s  {rep.get('newton_iterations', 0):>3} Newton its  "
                f"max {rep.get('skin_max_displacement_mm', 0.0):5.1f} mm{via}")

    pending = list(users)
    if jobs > 1 and len(pending) > 1 and rc.mode != "resolve":
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        ctx = mp.get_context("spawn")  # the parent may hold threads and Prefect state: no fork
        with ProcessPoolExecutor(max_workers=min(int(jobs), len(pending)), mp_context=ctx) as pool:
            futs = {pool.submit(_solve, str(store.root), dict(refs), emb, by_name[name], params): name
                    for name in pending}
            while futs:
                fin, _ = wait(list(futs), return_when=FIRST_COMPLETED)
                for f in sorted(fin, key=lambda f: pending.index(futs[f])):
                    name = futs.pop(f)
                    report(name, *f.result())
    else:
        for name in pending:
            t0 = time.perf_counter()
            n_ev = len(rc.events)
            src = by_name[name]
            res = simulate_one(refs, emb, name, src["activations"], src["jaw_deg"], params)
            ev = [e for e in rc.events[n_ev:] if e.step == "simulate"]
            report(name, res, ev[-1].status if ev else "ran", time.perf_counter() - t0)
    out = {t["name"]: solved[t["same_as"] or t["name"]] for t in plan}
    order = [t["name"] for t in plan]
    sp = dict(params.get("simulate", {}))
    res = rig(neutral=neutral["skin"], skins={n: out[n]["skin"] for n in order},
              reports={n: out[n]["report"] for n in order}, order=order, targets=plan,
              to_target=sp.get("to_target"), **dict(params.get("rig", {})))
    pv = rig_preview(glb=res["glb"], to_target=sp.get("to_target"), **dict(params.get("rig_preview", {})))
    return dict(res, preview=pv["preview"], plan=plan, solves=solves)


def rig_model(store: Store, refs: Mapping[str, Ref], *, jaw_degs=JAW_DEGS,
              targets: Sequence[str] | None = None, jobs: int = 1,
              params: Mapping[str, Mapping[str, Any]] | None = None, mode: str = "direct",
              say: Callable[[str], None] | None = None) -> dict:
    """:func:`rig_steps` outside any Prefect flow (``mode`` as in
    :func:`tasks.steps.run_context`)."""
    from anatomorph.tasks.steps import run_context

    with run_context(store, "simulate", mode=mode):
        return rig_steps(store, refs, jaw_degs=jaw_degs, targets=targets, jobs=jobs, params=params,
                         say=say)


def export_rig(store: Store, res: Mapping, out_dir) -> list:
    """Write a :func:`rig_model` result into ``out_dir``: ``rig.glb``, ``rig.json``,
    ``preview.png``, ``obj/<target>.obj`` and ``obj/neutral.obj``. Returns the paths."""
    from pathlib import Path

    from anatomorph.tasks.store import atomic_write_bytes

    out = Path(out_dir)
    names = {"glb": "rig.glb", "rig_json": "rig.json", "preview": "preview.png"}
    written = []
    old = out / "obj"
    if old.is_dir():  # a rig of other targets before: no stale shapes left beside these
        for p in old.glob("*.obj"):
            p.unlink()
    for k, v in res.items():
        if not isinstance(v, Ref):
            continue
        p = out / (names[k] if k in names else f"{k}.obj")
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(p, store.get_bytes(v))
        written.append(p)
    return written
