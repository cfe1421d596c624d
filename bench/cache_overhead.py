"""What a cache hit costs, per step, and the demo cold vs warm.

    .venv/bin/python bench/cache_overhead.py [--repeats 20] [--template default|coarse]

Prints:
1. per-step cost of a verified cache hit (key + record read + re-hash of the outputs),
   measured in-process over repeated resolves of the demo flow;
2. the same hits run as Prefect tasks under a local Prefect server (per-task wall time
   of an all-hit flow run, i.e. including Prefect's own overhead);
3. wall time of `anatomorph demo` as a fresh process: cold (empty cache, sources already
   downloaded), warm (every step reused, no orchestration needed), and warm with
   `--orchestrate always` (every step a Prefect task, temporary server started).

Goal: a verified cache hit costs <= 50 ms per step (the slowest step's median). Records
bench/results/cache_overhead.json / .md (bench/harness.py); the exit code is 1 when the
goal is missed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def _cli(args, env):
    t0 = time.perf_counter()
    r = subprocess.run([str(Path(sys.executable).with_name("anatomorph")), *args], env=env,
                       capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        sys.exit(f"anatomorph {' '.join(args)} failed:\n{r.stderr}")
    return dt, r.stderr


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--template", default=None, help="the template the demo uses (default: $ANATOMORPH_TEMPLATE "
                    "or the default template; the cold run builds it)")
    a = ap.parse_args(argv)
    if a.template:
        os.environ["ANATOMORPH_TEMPLATE"] = a.template
    res = Result("cache_overhead").tee()

    work = Path(tempfile.mkdtemp(prefix="anatomorph-bench-"))
    state = work / "state"
    os.environ["ANATOMORPH_STATE"] = str(state)
    os.environ.pop("PREFECT_API_URL", None)
    from anatomorph.flows import _runtime

    _runtime.configure()
    from anatomorph.tasks.store import Store, default_root

    cache = work / "cache"
    cache.mkdir()
    src = default_root() / "sources"
    if src.exists():
        (cache / "sources").symlink_to(src, target_is_directory=True)
    env = dict(os.environ)
    out = work / "out"

    print(f"machine: {os.cpu_count()} cores; work folder {work}")
    print("\n3. `anatomorph demo` as a fresh process (wall seconds)")
    cold, _ = _cli(["demo", "--cache", str(cache), "--out", str(out)], env)
    warm = [_cli(["demo", "--cache", str(cache), "--out", str(out)], env)[0] for _ in range(3)]
    always, log = _cli(["demo", "--cache", str(cache), "--out", str(out), "--orchestrate", "always"], env)
    print(f"   cold (empty cache, sources present)        {cold:7.2f} s")
    print(f"   warm (all reused, no orchestration)        {statistics.median(warm):7.2f} s  (median of 3)")
    print(f"   warm, --orchestrate always (Prefect)       {always:7.2f} s")
    print(f"   cold / warm ratio                          {cold / statistics.median(warm):7.1f}x")
    res.figures["demo_wall_s"] = {"cold": round(cold, 2), "warm_median": round(statistics.median(warm), 2),
                                  "warm_orchestrate_always": round(always, 2)}

    from anatomorph.flows.api import resolve_params
    from anatomorph.flows.build_model import STEPS
    from anatomorph.flows.demo import DEMO_STEPS, demo
    from anatomorph.tasks.steps import resolving

    params = resolve_params(os.environ.get("ANATOMORPH_TEMPLATE", "default"), {}, STEPS + DEMO_STEPS)

    store = Store(cache)
    per: dict[str, list[float]] = {}
    for _ in range(a.repeats):
        with resolving(store, "demo") as rc:
            demo.fn(params=params)
        for ev in rc.events:
            per.setdefault(ev.step, []).append(ev.seconds)
    print(f"\n1. verified cache hit per step, in-process (median of {a.repeats}; goal <= 50 ms)")
    for name, xs in per.items():
        size = sum(store.path(r).stat().st_size for r in
                   store.read_record(next(e.key for e in rc.events if e.step == name))["outputs"].values())
        print(f"   {name:<10} {1e3 * statistics.median(xs):8.2f} ms   outputs {size / 1e6:7.2f} MB")
        res.figures.setdefault("hit_ms", {})[name] = round(1e3 * statistics.median(xs), 3)
    res.goal("slowest verified cache hit per step (ms, median)", max(res.figures.get("hit_ms", {None: None}).values()),
             "<=", 50)

    from anatomorph.flows._runtime import prefect_api
    from anatomorph.tasks.steps import run_context

    with prefect_api():
        walls = []
        for _ in range(max(3, a.repeats // 4)):
            with run_context(store, "demo") as rc:
                t0 = time.perf_counter()
                demo(params=params)
                walls.append(time.perf_counter() - t0)
            assert all(e.status == "reused" for e in rc.events)
        n = len(rc.events)
        print(f"\n2. all-hit flow run under Prefect ({n} tasks; median of {len(walls)} runs)")
        print(f"   flow wall {statistics.median(walls):.3f} s  ->  {1e3 * statistics.median(walls) / n:.1f} ms per step "
              "(Prefect flow + task bookkeeping included)")
        res.figures["prefect_all_hit"] = {"tasks": n, "flow_wall_s": round(statistics.median(walls), 3),
                                          "ms_per_step": round(1e3 * statistics.median(walls) / n, 2)}
        _runtime.flush_prefect()
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
