"""Which HM08 vertex a landmark rule finds: the template-vertex pick of
``templates/hm08_landmarks.json``.

A fixed landmark of the template is an HM08 vertex id, and the target's landmark is found
by a rule; the morph pairs the two, so they must name the same point. For each named
landmark this script runs the rule (``detect_landmarks``, as ``bench/landmarks.py`` calls
it) on unremeshed HM08 heads of seeds the landmark bench does not use, takes the HM08
vertex nearest to the rule's point on each head, and prints the vertex found most often
(ties: the least median distance), with the median distance of the rule's point to it and
to the vertex the table names now.

Only landmarks whose rule matches the real-head ground truth (``bench/landmarks.py`` part
(b), the Multi-PIE-68 points the table describes) should be re-picked: elsewhere a pick
would only fit the template to the rule.

Run: ``nice -n 10 .venv/bin/python bench/landmark_vertices.py nose_bridge [--seeds 5000:5016]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("landmarks", nargs="+")
    ap.add_argument("--seeds", default="5000:5016", help="first:stop of the HM08 head seeds")
    a = ap.parse_args(argv)
    res = Result("landmark_vertices").tee()

    from scipy.spatial import cKDTree

    from anatomorph.templates import template_file
    from anatomorph.tasks.heads.core import load_head_data, make_head, random_spec
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.target.clean.core import clean_mesh
    from anatomorph.tasks.target.landmarks.core import detect_landmarks
    from _common import sources_dir

    table = json.loads(template_file("hm08_landmarks.json").read_text())["landmarks"]
    data = load_head_data(acquire("anny", sources_dir()))
    lo, hi = (int(x) for x in a.seeds.split(":"))
    found = {k: [] for k in a.landmarks}
    rule_pts = {k: [] for k in a.landmarks}
    heads = []
    for seed in range(lo, hi):
        h = make_head(data, random_spec(seed, pose="identity", modifiers=data.modifiers))
        ok = h.hm08_vid >= 0
        tree = cKDTree(h.V[ok])
        hv = h.hm08_vid[ok]
        c = clean_mesh(h.V, h.F)
        L = detect_landmarks(c.V, c.F, filled=c.orig_fid < 0)
        for k in a.landmarks:
            d, j = tree.query(L[k].position)
            found[k].append((int(hv[j]), 1000.0 * float(d)))
            rule_pts[k].append(L[k].position)
        heads.append(h)
        print(f"  seed {seed}: " + ", ".join(f"{k} -> {found[k][-1][0]}" for k in a.landmarks))
    for k in a.landmarks:
        count = collections.Counter(v for v, _ in found[k])
        best = sorted(count, key=lambda v: (-count[v], np.median([d for u, d in found[k] if u == v])))[0]
        now = int(table[k]["hm08_vid"])

        def dist(vid):
            return float(np.median([1000.0 * np.linalg.norm(p - h.V[h.hm08_vid == vid][0])
                                    for p, h in zip(rule_pts[k], heads)]))
        print(f"{k}: table vertex {now} (rule's point {dist(now):.2f} mm from it, median); "
              f"most often nearest: {best} ({count[best]} of {len(found[k])} heads, "
              f"{dist(best):.2f} mm); all: {dict(count.most_common(5))}")
        res.figures[k] = {"table_vid": now, "picked_vid": int(best), "picked_count": int(count[best]),
                          "heads": len(found[k]), "rule_to_table_vertex_mm": dist(now),
                          "rule_to_picked_vertex_mm": dist(best)}
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
