"""How much of each eyeball shows through the lids, seen from the front, at rest and with
the ``eyes_closed`` and ``eyes_open`` presets, on a built model.

Usage::

    nice -n 10 .venv/bin/python bench/lids.py OUT/<name> [--cache DIR] [--n-across 64]
        [--presets eyes_closed,eyes_open] [--out DIR]

The presets are solved through ``anatomorph.simulate`` (cached ``simulate`` steps, the
same solve ``anatomorph simulate OUT/<name> --preset P`` makes; it writes
``OUT/<name>/simulate/<preset>/``). The figure is
:func:`tasks.simulation.metrics.visible_eyeball_fraction`: parallel rays from in front of
the face (the canonical +X of ``model/model.json``, carried into the scan's frame) on a
grid over each eyeball's outline; of the rays that reach the eyeball's front half, the
fraction that meets it before any skin triangle (``model/skin.ply`` at rest, the preset's
``skin.ply`` otherwise; the eyeballs do not move).

Goals: with ``eyes_closed`` at most 0.02 of each eyeball's front half shows; ``eyes_open``
shows at least as much as the rest state. Records bench/results/lids.json / .md
(bench/harness.py; ``--out`` elsewhere); exit code 1 when a goal is missed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="a built model's folder, OUT/<name>")
    ap.add_argument("--cache", default=None, help="cache root for the solves")
    ap.add_argument("--presets", default="eyes_closed,eyes_open")
    ap.add_argument("--n-across", type=int, default=64, help="rays per side of each eye's grid")
    ap.add_argument("--out", default=None, help="results folder (default bench/results/)")
    a = ap.parse_args(argv)
    result = Result("lids").tee()
    import numpy as np
    import trimesh

    import anatomorph
    from anatomorph.tasks.simulation.metrics import visible_eyeball_fraction

    folder = Path(a.model)
    model = json.loads((folder / "model" / "model.json").read_text())
    T = np.asarray(model["T_canonical_to_target"], np.float64)
    front = T[:3, :3] @ np.array([1.0, 0.0, 0.0])

    def load(p):
        m = trimesh.load(p, process=False, force="mesh")
        return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)

    eyes = {side: load(folder / "model" / f"eye_{side}.ply") for side in ("left", "right")}
    states = {"rest": folder / "model" / "skin.ply"}
    solves = {}
    for p in [x for x in a.presets.split(",") if x]:
        r = anatomorph.simulate(folder, p, cache=a.cache)
        states[p] = r.folder / "skin.ply"
        solves[p] = {k: r.report.get(k) for k in ("newton_iterations", "rel_residual", "converged",
                                                  "n_inverted", "skin_max_displacement_mm")}
    print(f"model {folder}; {a.n_across}^2 rays per eye")
    print(f"{'state':<14}{'left':>8}{'right':>8}  solve")
    fig = {}
    for name, path in states.items():
        SV, SF = load(path)
        fr = {side: visible_eyeball_fraction(EV, EF, SV, SF, front, n_across=a.n_across)
              for side, (EV, EF) in eyes.items()}
        fig[name] = {side: {"fraction": x["fraction"], "visible_rays": x["visible"],
                            "rays_on_eye": x["rays_on_eye"]} for side, x in fr.items()}
        if name in solves:
            fig[name]["solve"] = solves[name]
        s = solves.get(name)
        how = "" if s is None else (f"{s['newton_iterations']} Newton its, rel residual "
                                   f"{s['rel_residual']:.1e}, {s['n_inverted']} inverted, max skin "
                                   f"{s['skin_max_displacement_mm']:.1f} mm")
        print(f"{name:<14}{fr['left']['fraction']:>8.3f}{fr['right']['fraction']:>8.3f}  {how}")
    result.figures = {"model": str(folder), "n_across": a.n_across, "visible_fraction": fig}
    if "eyes_closed" in fig:
        for side in ("left", "right"):
            result.goal(f"eyes_closed visible fraction, {side} eye",
                        fig["eyes_closed"][side]["fraction"], "<=", 0.02)
    if "eyes_open" in fig:
        for side in ("left", "right"):
            result.goal(f"eyes_open minus rest visible fraction, {side} eye",
                        fig["eyes_open"][side]["fraction"] - fig["rest"][side]["fraction"], ">=", 0.0)
    return result.publish(None if a.out is None else Path(a.out))


if __name__ == "__main__":
    sys.exit(main())
