"""Robustness of clean -> orient -> landmarks on damaged / partial / expressive HM08 heads:
per case, the orientation axis error and the landmark errors (mm), or the error
message. The same cases as tests/landmarks/test_robustness.py, with the figures printed.

Run: ``.venv/bin/python bench/robustness.py``. Records bench/results/robustness.json /
.md (bench/harness.py).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from anatomorph.tasks.errors import MeshError  # noqa: E402
from tests.landmarks import test_robustness as R  # noqa: E402


def cases(data):
    V, F, truth, T = R._skin(data)
    yield "open neck (no cap)", V, F, truth, T
    Vc = R._canonical(V, T)
    C = Vc[F].mean(1)
    cheek = Vc[np.argmin(np.linalg.norm(Vc - [0.06, -0.03, 0.05], axis=1))]
    scalp = Vc[np.argmin(np.linalg.norm(Vc - [0.0, 0.12, 0.02], axis=1))]
    m = (np.linalg.norm(C - cheek, axis=1) > 0.012) & (np.linalg.norm(C - scalp, axis=1) > 0.02)
    yield "holes (cheek, scalp)", *R._keep(V, F, m), truth, T
    yield "front-only scan", *R._keep(V, F, C[:, 0] > 0.0), truth, T
    yield "open mouth (jawOpen 1)", *R._skin(data, expressions={"jawOpen": 1.0})
    yield "closed eyes (blink 1)", *R._skin(data, expressions={"eyeBlinkLeft": 1.0,
                                                                 "eyeBlinkRight": 1.0})


def main(argv=None) -> int:
    import argparse

    from harness import Result

    argparse.ArgumentParser(description=__doc__.splitlines()[0]).parse_args(argv)
    res = Result("robustness").tee()
    res.figures["cases"] = {}
    from anatomorph.tasks.heads.core import load_head_data
    from anatomorph.tasks.sources.core import acquire
    from _common import sources_dir
    data = load_head_data(acquire("anny", sources_dir()))
    for name, V, F, truth, T in cases(data):
        t0 = time.perf_counter()
        try:
            P, o = R._analyse(V, F)
        except MeshError as e:
            print(f"{name:24s} ERROR {e}")
            res.figures["cases"][name] = {"error": str(e)}
            continue
        s = np.cbrt(np.linalg.det(T[:3, :3]))
        Rt = (T[:3, :3] / s).T
        A = o.T_target_to_canonical[:3, :3] / o.scale
        ax = np.degrees(np.arccos(np.clip((A * Rt).sum(1), -1, 1))).max()
        err = {k: 1000.0 * np.linalg.norm(P[k] - truth[k]) / s for k in R.TOL}
        worst = sorted(err.items(), key=lambda kv: -kv[1])[:4]
        print(f"{name:24s} axis {ax:5.2f} deg, conf {o.confidence:.2f}, median "
              f"{np.median(list(err.values())):.1f} mm, worst "
              + ", ".join(f"{k} {v:.1f}" for k, v in worst)
              + f"  ({time.perf_counter() - t0:.1f} s)")
        res.figures["cases"][name] = {"axis_deg": float(ax), "confidence": float(o.confidence),
                                      "median_mm": float(np.median(list(err.values()))),
                                      "errors_mm": {k: float(v) for k, v in err.items()},
                                      "seconds": round(time.perf_counter() - t0, 2)}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
