"""What the cache saves: cold run, cache-hit re-run, re-run after a one-point curve edit,
and a batch of N targets sharing one template (the logic of bench/rerun.py).

    nice -n 10 .venv/bin/python bench/cache.py [--batch 3] [--seed 4000]

Targets: HM08 heads (tasks/heads ``random_spec(seed + i, remesh=True, pose="random")``,
~24k triangles). The store is fresh and holds only the template (bench/_common.py
``template_store``: the shared store's template step records and objects hard-linked
in), so the first run of a head computes every per-target step while every template step
-- including the factorised surface-Poisson system (template_surface_system) and the 2D
image system of the curves (template_curves) -- is a verified cache hit. Each run is
the per-target chain of flows/build_model.py up to surface_morph (ingest ... curves ->
[curves_edit] -> surface_morph; direct mode, the same step functions; the steps after it
work on the template-resolution morphed skin and are not re-run here, see
bench/end_to_end.py). The curve edit is what a person does in ``OUT/<name>/curves.json``:
the middle point of ``jaw_left`` moved 2 mm (template scale) along +Y in the scan's frame,
its face/bary deleted; it is applied by the curves_edit step (``anatomorph rerun``).

Columns: wall seconds of the run in this process; steps that ran / were reused
(per-target and template separately); the template's recorded build seconds (from the
step records of the shared store: what building it cost once) vs the per-target cost.

In-process runs (a fresh ``anatomorph`` process adds its imports). Records
bench/results/cache.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _common import TARGET_STEPS, load, target_chain, template_store  # noqa: E402
from anatomorph.tasks.store import encode_ply  # noqa: E402


def make_heads(folder: Path, seed: int, n: int) -> list[Path]:
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire

    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    out = []
    for i in range(n):
        h = make_head(data, random_spec(seed + i, remesh=True, pose="random", modifiers=data.modifiers))
        p = folder / f"head_{i}.ply"
        p.write_bytes(encode_ply(h.V, h.F))
        out.append((p, len(h.F)))
    return out


def split(events):
    tgt = [e for e in events if e.step in TARGET_STEPS]
    tpl = [e for e in events if e.step not in TARGET_STEPS]
    return ([e.step for e in tgt if e.status == "ran"], sum(e.status == "reused" for e in tgt),
            sum(e.status == "ran" for e in tpl), sum(e.status == "reused" for e in tpl),
            sum(e.seconds for e in tpl))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=3)
    ap.add_argument("--seed", type=int, default=4000)
    a = ap.parse_args(argv)
    res = Result("cache").tee()
    print(f"start {time.strftime('%H:%M:%S UTC', time.gmtime())}, {load()}", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="anatomorph-cache-"))
    store, build_s = template_store(tmp / "cache")
    heads = make_heads(tmp, a.seed, 1 + a.batch)
    from _common import surface_template

    surface_template(store)  # resolved (computed if missing) before the timed runs
    # the system's build time: its step record (the stored system holds no timings)
    fact = float(build_s.get("template_surface_system", float("nan")))
    rows = []

    def run(label, scan, slot, edits=None):
        t0 = time.perf_counter()
        refs, ev = target_chain(store, scan, slot=slot, edits=edits)
        dt = time.perf_counter() - t0
        ran, reused, tran, treused, tsec = split(ev)
        rows.append((label, dt, ran, reused, tran, treused, tsec))
        print(f"  {label}: {dt:.1f} s, ran {ran}, template {treused} reused / {tran} ran "
              f"({1e3 * tsec:.0f} ms)", flush=True)
        return refs

    p0, n0 = heads[0]
    refs = run(f"cold: head 0 ({n0} tri), empty per-target cache", p0, "head0")
    run("cache-hit re-run of head 0 (nothing changed)", p0, "head0")
    cj = store.load_json(refs["curves"])
    name = "jaw_left" if "jaw_left" in cj["curves"] else sorted(cj["curves"])[0]
    c = cj["curves"][name]
    o = store.load_json(refs["orientation"])
    scale = float(np.cbrt(abs(np.linalg.det(np.asarray(o["T_canonical_to_target"])[:3, :3]))))
    mid = len(c["points"]) // 2
    c["points"][mid] = (np.asarray(c["points"][mid]) + [0, 0.002 * scale, 0]).tolist()
    c.pop("face", None), c.pop("bary", None)
    ed = tmp / "curves.json"
    ed.write_text(json.dumps(cj, indent=1))
    run(f"re-run after moving 1 point of {name} by 2 mm", p0, "head0", edits={"curves": ed})
    run("cache-hit re-run of the edited head 0", p0, "head0", edits={"curves": ed})
    for i, (p, n) in enumerate(heads[1:], 1):
        run(f"batch target {i}/{a.batch}: head {i} ({n} tri), cold", p, f"head{i}")
    print(f"\n{'run':<52} {'wall s':>7} {'ran':>4} {'reused':>6} {'tpl reused':>10} {'tpl ran':>7}  per-target steps that ran")
    for label, dt, ran, reused, tran, treused, tsec in rows:
        print(f"{label:<52} {dt:7.1f} {len(ran):4d} {reused:6d} {treused:10d} {tran:7d}  {', '.join(ran) or '-'}")
    batch = rows[-a.batch:]
    per = np.mean([r[1] for r in batch])
    print(f"\ntemplate (built once, recorded seconds): " + ", ".join(f"{k} {v:.0f} s" for k, v in build_s.items())
          + f"; total {sum(build_s.values()):.0f} s (the template steps the surface morph needs)")
    print(f"surface-Poisson system (template_surface_system, constraints + factorization): {fact:.2f} s;"
          f" in every target's run the template steps are reused hits ({np.mean([r[6] for r in batch]) * 1e3:.0f} ms "
          f"together per target)")
    print(f"batch of {a.batch}: {sum(r[1] for r in batch):.1f} s, {per:.1f} s per target "
          f"(vs {sum(build_s.values()):.0f} s to build those template steps once)")
    print(f"end {time.strftime('%H:%M:%S UTC', time.gmtime())}, {load()}")
    res.figures = {"runs": [{"run": label, "wall_s": round(dt, 2), "ran": ran, "reused": reused,
                             "template_ran": tran, "template_reused": treused, "template_s": tsec}
                            for label, dt, ran, reused, tran, treused, tsec in rows],
                   "template_build_s": build_s, "surface_system_s": fact,
                   "batch_s_per_target": float(per)}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
