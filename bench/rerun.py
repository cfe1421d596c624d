"""Re-run time after a person edits one curve: cold run, warm re-run (nothing
changed), and the re-run after moving one point of one curve in ``curves.json``.

Usage::

    .venv/bin/python bench/rerun.py [--template coarse] [--cache DIR] [--out DIR]

Runs the built-in demo head through ``anatomorph demo`` (the template is built first if
the cache lacks it; that time is printed separately) and prints one row per run: wall
seconds, steps that ran, steps reused, and which ran. Figures depend on the machine's load.
Records bench/results/rerun.json / .md (bench/harness.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _run(argv: list[str]) -> tuple[float, dict]:
    from anatomorph.flows.cli import main

    t0 = time.perf_counter()
    rc = main(argv)
    dt = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"anatomorph {' '.join(argv)} failed with exit code {rc}")
    return dt, {}


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--template", default="coarse")
    ap.add_argument("--cache", default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res = Result("rerun").tee()
    out = Path(a.out or tempfile.mkdtemp(prefix="anatomorph-rerun-"))
    common = ["--template", a.template] + (["--cache", a.cache] if a.cache else [])
    folder = out / "demo"
    rows = []

    def steps():
        rep = json.loads((folder / "report.json").read_text())
        ran = [s["step"] for s in rep["steps"] if s["status"] == "ran"]
        return ran, len(rep["steps"]) - len(ran)

    t_tpl, _ = _run(["template", "build", *common])
    rows.append(("template build (or reuse)", t_tpl, None, None))
    dt, _ = _run(["demo", "--out", str(out), *common])
    rows.append(("demo, first run", dt, *steps()))
    dt, _ = _run(["rerun", str(folder), *common])
    rows.append(("rerun, nothing edited", dt, *steps()))
    cj = json.loads((folder / "curves.json").read_text())
    name = "jaw_left" if "jaw_left" in cj["curves"] else sorted(cj["curves"])[0]
    c = cj["curves"][name]
    o = json.loads((folder / "orientation.json").read_text())
    scale = float(np.linalg.norm(np.asarray(o["T_canonical_to_target"])[:3, 0]))
    mid = len(c["points"]) // 2
    c["points"][mid] = (np.asarray(c["points"][mid]) + [0, 0.002 * scale, 0]).tolist()
    c.pop("face", None), c.pop("bary", None)
    (folder / "curves.json").write_text(json.dumps(cj, indent=1))
    dt, _ = _run(["rerun", str(folder), *common])
    rows.append((f"rerun after moving 1 point of {name} by 2 mm", dt, *steps()))
    print(f"\n{'run':<44} {'wall s':>8} {'ran':>4} {'reused':>6}  steps that ran")
    for label, dt, ran, reused in rows:
        if ran is None:
            print(f"{label:<44} {dt:8.1f}")
        else:
            print(f"{label:<44} {dt:8.1f} {len(ran):4d} {reused:6d}  {', '.join(ran)}")
    print(f"outputs: {folder}")
    res.figures = {"template": a.template,
                   "runs": [{"run": label, "wall_s": round(dt, 2), "ran": ran, "reused": reused}
                            for label, dt, ran, reused in rows]}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
