"""The edit core: which curves an edit changed, and ``points`` winning over the derived
lists when a person adds or deletes a point."""

from __future__ import annotations

import copy

import numpy as np

from anatomorph.tasks.target.edits import core


def _curves():
    rng = np.random.default_rng(0)
    return {k: {"points": rng.normal(size=(n, 3)).tolist(), "canonical": rng.normal(size=(n, 3)).tolist(),
                "face": list(range(n)), "bary": [[1.0, 0.0, 0.0]] * n, "source": "transfer"}
            for k, n in (("nose_left", 5), ("jaw_left", 7))}


def test_changed_curves_sees_moves_counts_and_deletions_only():
    det = _curves()
    assert core.changed_curves(det, copy.deepcopy(det)) == []
    same = copy.deepcopy(det)
    same["jaw_left"]["canonical"][3][1] += core.UNCHANGED_TOL / 2  # round-off: not an edit
    assert core.changed_curves(det, same) == []
    moved = copy.deepcopy(det)
    moved["jaw_left"]["canonical"][3][1] += 0.002
    assert core.changed_curves(det, moved) == ["jaw_left"]
    fewer = copy.deepcopy(det)
    del fewer["nose_left"]["canonical"][0]
    assert core.changed_curves(det, fewer) == ["nose_left"]
    gone = copy.deepcopy(det)
    del gone["nose_left"]
    assert core.changed_curves(det, gone) == ["nose_left"]
    assert core.changed_curves(gone, det) == ["nose_left"]  # added back


def test_points_win_over_derived_lists_of_another_length():
    cj = {"frame": "target", "curves": _curves()}
    out, notes = core.reconcile_curve_lists(copy.deepcopy(cj))
    assert out == cj and notes == []  # consistent lists are left alone
    edited = copy.deepcopy(cj)
    del edited["curves"]["jaw_left"]["points"][2]
    edited["curves"]["nose_left"]["points"].append([0.0, 0.0, 0.0])
    out, notes = core.reconcile_curve_lists(edited, what="curves.json")
    for k in ("jaw_left", "nose_left"):
        c = out["curves"][k]
        assert not {"face", "bary", "canonical"} & set(c) and c["source"] == "transfer"
    assert len(notes) == 2
    assert any("curve 'jaw_left' has 6 points but face/bary/canonical" in n for n in notes)
    assert edited["curves"]["jaw_left"]["face"] == list(range(7))  # the input is not changed
    assert core.reconcile_curve_lists([1, 2]) == ([1, 2], [])  # left for the validator
