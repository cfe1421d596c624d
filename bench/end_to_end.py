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

Measured 2026-12-12 21:00-21:35 UTC on the 2-core dev box, heavily shared (load average
9-11: this process got ~20 % of one core, so wall times are ~5x CPU times); HM08 head 0,
template 64702 tets; export with a scale-10 similarity; no embedding (--embed not run):

    run                                  vmorph collis remesh export  peak MB  tets   inv min dih <5  skin dev mm
    A  eps 2e-3, 20 passes, 8 thr, 3 deg   8.6   40.8 1085.2   14.1    587   65211   8   0.16  15    1.07
    B  eps 4e-3, 10 passes, 1 thr, 0 deg   0.2*   0.0* 654.5    9.0    430   45225   0  13.24   0    2.38
    C  eps 4e-3, 10 passes, 1 thr, 3 deg   0.2*  151.3  405.2    5.0    468   45607   0   5.15   0    2.68
    D  head 1, final code (defaults)       0.1*   49.7  109.7    1.7    395   49927   0   6.19   0    3.01
    (* cache hits; A and B ran before the closing repair (peeling); D is the committed
     code: eps 4e-3, 10 passes, 1 thread, 3 deg opening ("auto": the template's lips are
     < 0.5 mm apart at 77 skin vertices), jaw nodes rotated back, cranium nodes kept.
     An intermediate version that projected cranium nodes onto the cranium gave 10
     inverted tets on head 1 -- all-cranium-node tets flattened.)
D: remesh seconds open 5.9, tetwild 99.9, close+relax 3.5 (the box was less loaded);
collisions: cranium 108 -> 0 samples across (largest move 4.8 mm), lower teeth 17 -> 0,
upper teeth 166 -> 59, tongue 20 -> 0.

CPU time of run B (whole process, remesh ~ all of it): 142 s user. fTetWild dominates
(remesh seconds in C: open 37, tetwild 352, close+relax 15). Volume-morphed tets: 3
inverted, min dihedral 0.05 deg; collisions (C): cranium 105 -> 0 samples across the
skin (largest move 10 mm, before capping the margin growth at 8x), eyes 184/180 -> 0,
lower teeth 37 -> 0, upper teeth 137 -> 51 (not resolved), tongue 4 -> 0; 3.8 % of the
muscle-surface vertices lie outside the morphed skin (not handled here).

2026-12-13 02:46-03:21 UTC (quality work: muscles confined to the skin in
volume_morph, collisions driven by all samples, remesh quality pass), HM08 heads 0 and 1,
defaults, no embedding; the box shared (load 8-10 in run 1, 4-5 in runs 2-3):

    run                                  vmorph collis remesh export  peak MB  tets   inv min dih <5  across mus out
    1  head 0, muscles+collisions new,    42.8   49.1#  336.5   3.1    582   47229   0    0.49   2     0   0.000
       remesh of before (no quality pass)
    1  head 1, same                       35.2   31.3#  431.3   6.4    669   50044   0    9.33   0     0   0.000
    2  head 0, final code (quality pass)   0.0*   0.0*  136.0   1.3    469   47783   0    6.05   0     0   0.000
    2  head 1, final code                  0.0*   0.0*  134.2   1.9    561   49548   0    9.17   0     0   0.000
    3  head 0, final code (+ pass 4c)     0.0*   0.0*   99.8   1.8    470   45232   0    5.63   0     0   0.000
    3  head 1, final code                  0.0*   0.0*  100.4   1.3    553   49536   0    9.99   0     0   0.000
    (* cache hits; # collisions seconds of the same step run just before, in a script.
     Runs 2 and 3 have identical remesh inputs yet 47783 vs 45232 tets on head 0:
     fTetWild's output varies from run to run even with one thread, so the minimum
     dihedral does too: 0.49 / 6.05 / 5.63 deg on head 0 over three runs; an offline
     re-run of run 1's head 0 inputs gave 47195 tets, min 10.7 deg.)
Before (the committed code, above): across 51 / 59 (upper teeth), mus out 0.038 (head 0),
0.040 (head 1), min dihedral 5.15 / 6.19. Run 2's cranium differs a little from run 1's
(the collisions code changed in between), so fTetWild's meshes differ; in run 2 the
quality pass found 3 / 4 tets under 5 deg after closing (run 3: 3 / 0), all inverted
with no free node (nothing to move): the existing closing peel removed them. Run 1 head
0's 0.49 deg is on a mesh where the peel left 2 tets under 5 deg; the pass after the
peel (4c) targets such tets, but that mesh could not be reproduced, so its effect on
real heads is not measured (on the volume-morphed tets of head 0: 3 -> 1 under 5 deg,
the one left has no free node).
Collisions in run 2: head 0 cranium 105 -> 0 samples across (largest move 1.64 mm),
eyes 184 / 180 -> 0, lower teeth 37 -> 0 (2.39 mm), upper teeth 137 -> 0 (12.1 mm),
tongue 4 -> 0; head 1 cranium 108 -> 0 (1.89 mm), lower teeth 17 -> 0, upper teeth 166
-> 0 (20.9 mm), tongue 20 -> 0. The upper teeth need 12-21 mm dents at the incisors'
edge (wedged between lip and gum, a slot narrower than the teeth): the template's own
upper teeth cross its skin (57 samples across, up to 4.2 mm; lower teeth 15 samples,
0.8 mm). Muscles: 4671 / 5297 grid samples outside before, 0 / 1 after; 0 surface
vertices outside; largest sample move 4.0 / 4.1 mm (levator palpebrae, mostly in the
template's eye pockets: 568 of the template's own 3.5 % outside); the confinement costs
33-39 s of the volume morph on this loaded box; 0.14 % of the muscle vertices are inside
the cranium or jaw (not handled).

2026-12-13 03:30-03:51 UTC (eyelids lifted apart during the remesh; remesh step
v3, ``parts=co["parts"]`` passed so the eyelid region is the skin within the eye radius +
8 mm of each eye), HM08 heads 0 and 1, defaults, no embedding, load 1.2-3. Columns of the
``eyelids`` line: ``risk`` = skin vertices of the eyelid region at fusion risk (facing
skin within twice the envelope); ``risk_opened`` = the same on the opened skin; probes at
the middle of each such vertex's gap (normal ray to the facing lid, ``gap_probes`` of
them); ``fused`` = probes covered by a new tet (0 = the gap is open there); ``d med`` =
the probes' median distance to the new boundary; off = ``--set remesh.lid_open_rel=0``
(jaw opening only: the code before):

    head  lids  lift mm  risk  risk_opened  fused/probes  gap med mm  d med mm  tets   inv  min dih  <5  remesh s
    0     off   -        25    -            2 / 24        1.87        0.554     45769  0     1.58    1    110
    0     on    1.39     25    1            0 / 24        1.87        0.586     44796  0     5.06    0    232*
    1     off   -        22    -            6 / 22        2.69        0.459     49418  0     6.57    0    109
    1     on    1.48     22    15           5 / 22        2.69        0.814     51616  0    11.10    0    253*
    (* heads 0 and 1 "on" ran in parallel.) An earlier "on" variant (each lid vertex
    pushed along its own normal, no harmonic extension) gave head 0: 17 / 25 probes 0.1
    mm outside the skin covered (off: 1 / 25), risk_opened 12; head 1: 5 / 22 fused,
    risk_opened 31 (the per-vertex push folded the skin at the lid margins). Head 1 is
    not solved: 15 of its 22 lid vertices stay at risk on the opened skin, 5 gap probes
    are meshed over (the gaps there are 2.5-2.9 mm, just under the 2.8 mm test; a
    bigger push, 1.5x / 2x, made the opened skin's risk worse offline: 26 / 39). The
    head 0 "off" min dihedral 1.58 (1 tet < 5 deg) is fTetWild's run-to-run variance on
    the code before (earlier runs of it: 0.49 / 6.05 / 5.63 / 1.05).

2026-12-13 08:49-09:50 UTC (quality guarantee + eyelid partners; remesh v3 code
changed), HM08 heads 0 and 1, defaults, no embedding; the box heavily shared (load 4-8:
the lead's 16-head batch, another engineer's runs; wall times ~3x CPU). New lines:
``mouth`` = the eyelid figures for the skin at risk outside the eyelid region (the lips),
``quality`` = the remesh attempts (tets, inverted, min dihedral, < 5 deg) and the sliver
repair's report. Runs: R = sliver repair only (old eyelid code); P = + facing partners
lifted; F = + the fold guard of the opened skin (final code):

    run head  collis remesh  tets   inv  min dih  <5  eyelids fused/probes  risk_opened  lifted (partners)  mouth fused/probes
    R   0     173.4   91.6   46483  0    10.04    0   0 / 24                1            25                 -
    R   1     726.0  231.2   49552  0     8.22    0   4 / 22                15           22                 -
    P   0      67.7  264.0   48602  0     9.80    0   0 / 24                0            60 (35)            112 / 265
    P   1     129.0  338.3   49901  0     5.27    0   2 / 22                7            69 (47)            108 / 347
    F   0     158.7  265.8   47021  0    10.46    0   0 / 24                0            60 (35)             82 / 265
    F   1      99.2  242.4   50114  0     7.56    0   3 / 22                4            69 (47)            119 / 347
    (collisions re-ran in every run: its code changed meanwhile -- not this work; its
     "across" figures, 36-256 upper-teeth samples, are that step's.) Peak MB 480-6280.
The P and F runs needed no sliver repair and no retry (``quality`` line: one attempt,
sliver_repair None; R's reports were not printed). The repair was measured on remesh
outputs that had tets under 5 deg:
- offline replays of HM08 head 0 (the step's inputs of 08:38, fTetWild output saved and
  replayed; old code -> new): run b 1 tet 4.56 deg -> min 7.57 (one boundary node slid on
  the skin), run c 1 inverted tet -> min 7.61 (a face flip + a slide); both tets at the
  lips (x 84, y -48 mm), four skin nodes, one boundary face, 23 / 38 deg opened, crushed
  by the closing. (A version without the flatness guard on boundary edge flips fixed both
  by flipping a surface edge at the lip margin; the guard now forbids that there.)
- the lead's batch (old code, /tmp/s6/out, min dihedral / tets < 5): creature_beast 2.70 /
  7, hm08_7000 1.46 / 3, hm08_7002 1.68 / 3, hm08_7004 3.13 / 1, hm08_7006 2.61 / 1,
  ict_dev_2 4.31 / 1 (9 other heads >= 5). The new remesh step run on the same cached
  inputs (fresh fTetWild draws): hm08_7000 14 tets under 5 (incl. inverted) before the
  repair -> 0, min 5.04; hm08_7002 8 (min 0.12) -> 0, min 5.02; ict_dev_1 1 (4.02) -> 0,
  min 9.37; hm08_7006 2 (2.55) -> 0, min 6.33; creature_beast (ears/horns) 5.64,
  hm08_7004 5.08, ict_dev_2 6.67, ict_dev_3 5.32, demo 5.52 (no repair needed). 0
  inverted everywhere; no attempt needed an fTetWild retry. statue_igea was not run (the
  batch had not reached its remesh). (The repair's own time was not measured separately
  on the heads; the tiny-mesh tests take < 0.1 s each.)
Eyelids, HM08 head 1: none of the 22 lid vertices at risk had its facing lid at risk
(fusion_risk is one-sided), so only one lid moved; lifting the facing skin too
(core.facing_partners, offline on the opening alone) opens every probe's ray gap to >=
3.7 mm on the opened skin (before: 3 of 22 under the 2.95 mm of twice the envelope). In
an offline remesh with partners (no fold guard) the 4 probes still meshed over were all
at y 15-17 mm, z +-32..40 mm: the upper lid's hooding crease (closed gaps 0.34 - 1.57 mm,
5-6 mm above the fissure), not the palpebral fissure (y 10-12 mm, open); the 3 of run F
(new ``fused_at_mm`` key) are at (72.0, 17.1, 32.5), (72.0, 17.4, -32.5), (69.0, 15.7,
-39.7) mm: the same crease.
Pushing the crease's floor 1.5 mm down folded the opened skin (triangles turned > 90
deg); the fold guard (core.lid_push ``max_fold_deg`` 60) halves the push there until no
triangle turns > 60 deg, which leaves the crease nearly unlifted (0.02 mm, offline: 4 of
22 ray gaps under 2.95 mm on the opened skin, all in the crease): those probes stay
meshed over. Head 1 eyelids are therefore NOT at fused = 0 (3 / 22 in run F). Mouth probes: ~90-112 of 265 are covered with the old code too
(offline, head 0 runs a/b/c); their closed gaps are 0.6 mm median, under the sag of 7 mm
boundary faces on the lips, so the probe test cannot tell fusion from sag there.

2026-12-13 16:08-16:12 UTC (session 8: template_bones v4, the refitted maxilla), HM08
heads 0 and 1, defaults, no embedding, box otherwise idle (load ~1):
``.venv/bin/python bench/end_to_end.py --heads 2`` (3 min 45 s wall in all)::

    head vmorph collis remesh export  total peak MB vm inv vm dih across   tets inv min dih  <5
       0    7.0   23.8   68.0    1.7  100.6     588      1   0.22     84  45863   0    9.03   0
       1    5.7   30.3   79.0    1.3  116.3     715      0   4.51    256  49758   0    7.33   0
    eyelid probes fused 0 / 24 and 4 / 22; mouth probes 67 / 265 and 144 / 347; remesh:
    fTetWild 60.9 / 71.2 s of 67.7 / 78.7 s, one attempt each, no sliver repair.

The whole real pipeline on a real head, same session: ``/usr/bin/time -v anatomorph run``
on ict_dev_0 scaled x1.0013 (67,058 triangles, so nothing was cached; template built),
load 0.5 -> 1.2: **158.7 s** (166.8 s wall with start-up), **847 MB** peak RSS. Steps:
ingest 0.04, clean 1.7, headcut 0.3, levelset 2.9, orient 2.6, curvature 0.4, landmarks
0.1, curves 1.9, surface_morph 4.3, volume_morph 9.4, ears_horns 0.1, collisions 19.3,
remesh 106.9, export 1.4 s. (Goal: <= 5 min for ~100k triangles on 2 cores.)

A ~100k-triangle head alone, session 9 (commit 75db4a2, 2026-12-13 18:59-19:02 UTC, box
otherwise idle, load 0.8 -> 1.1): the statue of shared/data decimated to 100,000 triangles
(pymeshlab ``meshing_decimation_quadric_edge_collapse``), ``/usr/bin/time -v anatomorph
run statue_100k.ply`` with the template built: **172.0 s** in the CLI (180.3 s wall with
start-up), **900 MB** peak RSS. Steps: ingest 0.05, clean 1.7, headcut 0.2, levelset 2.8,
orient 2.5, curvature 0.8, landmarks 0.3, curves 2.9, surface_morph 9.8, volume_morph
10.3, ears_horns 0.1, collisions 20.0, remesh 112.5, export 1.7 s. Its model (bench/models.py):
45,706 tets, 0 inverted, min dihedral 6.38 deg, 0 crossings, mouth 0/89 and lids 0/2 gaps
bridged.

Session 10 (commit 1cac38a, 21:47-21:49 UTC, box idle, load 0.5 -> 0.9): only the remesh
changed (the lid push's sliver rule, the gap peel and the removal of bridging tets), so
the same head re-run (a copy of the PLY with one more header comment: new ingest, every
step before the remesh reused) measures it alone: remesh **89.1 s** (fTetWild 80.1, open
3.0, close/relax/peel 4.7, carry 0.7), export 1.4 s, 102.5 s wall for the CLI with
start-up, 524 MB peak RSS. The steps before the remesh took 51.5 s in session 9 (their
code is unchanged); with them and session 9's 6.4 s of CLI overhead the whole run is
~148 s. Its model: 46,044 tets, 0 inverted, min dihedral 5.86 deg, 0
crossings, mouth 0/89 and lids 0/2 bridged (21 gaps bridged after closing, 0 at the end).

Session 11 (commit 5f1dc91, 2026-12-14 00:49-00:52 UTC, box idle, load 1.1): the whole
pipeline on the same 100k-triangle statue scaled x1.0013 (so nothing before the template
was cached), ``/usr/bin/time -v anatomorph run statue_100k_s11.ply`` with the template
built: **123.0 s** in the CLI (128.4 s wall with start-up), **812 MB** peak RSS. Steps:
ingest 0.05, clean 1.2, headcut 0.1, levelset 2.2, orient 2.0, curvature 0.6, landmarks
0.2, curves 1.7, surface_morph 7.7, volume_morph 7.6, ears_horns 0.1, collisions 17.1,
remesh 76.6 (fTetWild 67.4, open 2.8, close/relax/peel 5.2, carry 0.7; one attempt),
export 1.2 s. Its model (bench/models.py): 45,715 tets, 0 inverted, min dihedral 13.22
deg, 0 crossings, muscles 0.993 within 1 mm (none under its rule), mouth 0/80 and lids
0/9 gaps bridged. Goal (<= 5 min for ~100k triangles on 2 cores): met, 2.4x under.

Session 12 (commit 2183ba7, 2026-12-14 02:33-02:36 UTC, box idle, load 1.0): the same
statue scaled x1.0013 x 1.0001 (nothing before the template cached), with fTetWild's
envelope at 3e-3 instead of 4e-3 (tasks/target/remesh/task.py) and the collisions' retract
fallback: ``/usr/bin/time -v anatomorph run statue_100k_s12.ply``: **163.8 s** in the CLI
(169.3 s wall with start-up), **895,508 kB** peak RSS. Steps: ingest 0.04, clean 1.1,
headcut 0.1, levelset 2.3, orient 2.0, curvature 0.6, landmarks 0.2, curves 2.0,
surface_morph 8.2, volume_morph 7.6, ears_horns 0.1, collisions 15.7, remesh 118.1
(fTetWild 109.6, open 2.7, close/relax/peel 4.4, carry 0.75; one attempt), export 1.2 s.
The tighter envelope costs fTetWild 1.6x (67.4 -> 109.6 s). Its model (bench/models.py):
48,984 tets, 0 inverted, min dihedral 5.11 deg, 0 crossings, muscles 0.996 within 1 mm
(none under its rule), mouth 0/83 and lids 0/4 gaps bridged. Goal (<= 5 min for ~100k
triangles on 2 cores): met, 1.8x under.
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
    from anatomorph.tasks.template.tets import core as tc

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
    BF, _, _ = tc.boundary_faces(TT)
    d, _, _ = tc._closest(TV, BF, q)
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


def main(argv=None):
    ap = argparse.ArgumentParser()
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
    sets = parse_set(a.set)
    from anatomorph.tasks.target.collisions.task import collisions
    from anatomorph.tasks.target.export.model import export_model
    from anatomorph.tasks.heads.core import load_head_data, random_spec
    from anatomorph.tasks.target.remesh.task import remesh
    from anatomorph.tasks.sources.core import acquire
    from anatomorph.tasks.template.tets import core as tc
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
            with run_context(store, f"e2e-{seed}", mode="direct"):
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
            R = store.load_arrays(rm["tets_npz"])
            d, _, _ = tc._closest(Vn, F, R["TV"][R["skin_nodes"]])
            MS = store.load_arrays(vm["muscle_surfaces"])
            P = np.vstack([MS[k] for k in sorted(MS) if k.endswith("_V")])
            mout = float((tc.winding(Vn, F, P) < 0.5).mean())
            q = rr["quality"]
            across = sum(r["after"]["samples_across"] for r in cr.values())
            print(f"{seed:4d} {sec['volume_morph']:6.1f} {sec['collisions']:6.1f} {sec['remesh']:6.1f} "
                  f"{sec['export']:6.1f} {sum(sec.values()):6.1f} {peak_mb():7.0f} "
                  f"{vr['tets_after']['n_inverted']:6d} {vr['tets_after']['min_dihedral_deg']['min']:6.2f} "
                  f"{across:6d} {q['n_tets']:6d} {q['n_inverted']:3d} {q['min_dihedral_deg']['min']:7.2f} "
                  f"{q['n_below_5deg']:3d} {1e3 * d.max():11.3f} {mout:7.3f}", flush=True)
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


if __name__ == "__main__":
    main()
