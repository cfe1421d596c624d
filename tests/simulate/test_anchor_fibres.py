"""brow_raise on every target: the fibres of a morphed model turn with the morph
(:func:`tasks.simulation.simulate.core.push_fibres`), and the frontalis's origin end (galea) is
anchored to the cranium (``tasks.simulation.simulate.task.ANCHOR_ORIGINS``), so a sheet muscle in a
thin flesh layer lifts its insertion instead of pulling its origin end down. Tiny models
made in code."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.tasks.simulation.simulate import core
from anatomorph.tasks.simulation.simulate import task as st
from tests.simulate._block import block

JOINT = {"condyle_left": [0.0, 0.0, -1.0], "condyle_right": [0.0, 0.0, 1.0], "axis": [0.0, 0.0, 1.0]}


def _model(TV, TT, fixed, fibre, on, *, skin_nodes, TV_template=None, names=("m_left",)):
    """Arrays as ``tasks.simulation.simulate.task.run`` takes them (one muscle, weight 1 where ``on``)."""
    t = len(TT)
    A = {"TV": TV, "TT": TT, "bone_nodes": np.asarray(fixed, np.int64),
         "bone_id": np.zeros(len(fixed), np.int64)}
    if TV_template is not None:
        A["TV_template"] = TV_template
    fib = np.zeros((t, 1, 3))
    fib[on, 0] = fibre
    E = {"muscle_id": np.where(on, 0, -1)[:, None], "weight": on.astype(float)[:, None], "fibre": fib,
         "skin_tri": np.repeat(np.asarray(skin_nodes)[:, None], 3, 1),
         "skin_tri_bary": np.tile([1.0, 0.0, 0.0], (len(skin_nodes), 1))}
    return A, E, list(names)


def _run(A, E, names, acts, **kw):
    res, Us, dmask, _, _ = st.run(A, E, names, JOINT, A["TV"][E["skin_tri"][:, 0]], activations=acts,
                                  jaw_deg=0.0, tol=1e-8, max_iter=30, fix_neck=False,
                                  material=core.Material(), **kw)
    assert res.report["converged"] and res.report["n_inverted"] == 0
    return res, Us, dmask


def test_push_fibres_is_the_affine_map():
    TV, TT = block(2, 1, 1)
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
    F *= np.sign(np.linalg.det(F))
    a = rng.standard_normal((len(TT), 2, 3))
    a /= np.linalg.norm(a, axis=2, keepdims=True)
    a[0, 1] = 0.0  # no muscle in that slot: stays zero
    out = core.push_fibres(TV, TV @ F.T + 0.1, TT, a)
    want = a @ F.T
    want /= np.maximum(np.linalg.norm(want, axis=2, keepdims=True), 1e-300)
    np.testing.assert_allclose(out, want, atol=1e-12)
    assert not out[0, 1].any()


def test_morphed_bar_contracts_along_its_morphed_fibre():
    """The template bar lies along X with its fibre along X; the morphed model is that
    bar turned 90 degrees to lie along Y (same topology, ``TV_template`` kept). Its
    fibre must run along Y too: the free end moves towards the clamped one. With the
    template's X fibre the bar would be squeezed across instead (its end barely moves)."""
    L = 0.04
    TV0, TT = block(8, 2, 2, size=(L, 0.01, 0.01))
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # X -> Y
    TV = TV0 @ R.T
    fixed = np.flatnonzero(TV0[:, 0] < 1e-9)
    end = np.flatnonzero(TV0[:, 0] > L - 1e-9)
    A, E, names = _model(TV, TT, fixed, [1.0, 0.0, 0.0], np.ones(len(TT), bool), skin_nodes=end,
                         TV_template=TV0)
    res, Us, _ = _run(A, E, names, {"m": 1.0})
    dy = float(np.mean(Us[:, 1]))
    assert dy < -0.2 * core.Material().max_contraction * L, dy  # shortened along Y (~ -c L)
    assert res.report["fibre_turn_deg"]["median"] == pytest.approx(90.0, abs=1e-6)
    res0, Us0, _ = _run(A, E, names, {"m": 1.0}, morph_fibres=False)  # the old behaviour
    assert float(np.mean(Us0[:, 1])) > 0.1 * dy  # hardly moves along the bar (or gets longer)


def _forehead():
    """A flesh slab 6 mm thick (X: 0 at the bone, 6 mm at the skin), 60 mm high (Y),
    20 mm wide (Z), bonded to the cranium on its inner face above Y = 18 mm (below it:
    the orbit, no bone). A 2 mm muscle sheet in the middle of the layer runs from its
    origin at the top (u = 0, Y = 58 mm) to its insertion in the brow (u = 1, Y = 8 mm)."""
    H, T, W = 0.06, 0.006, 0.02
    TV, TT = block(3, 15, 2, size=(T, H, W))
    fixed = np.flatnonzero((TV[:, 0] < 1e-9) & (TV[:, 1] > 0.018 - 1e-9))
    skin = np.flatnonzero(TV[:, 0] > T - 1e-9)
    y0, y1, x0, x1 = 0.058, 0.008, 0.002, 0.004
    L = np.array([[[[x0, y, 0.0], [x1, y, 0.0]], [[x0, y, W], [x1, y, W]]] for y in (y0, y1)])
    mus = {"muscles": [{"name": "sheet_left", "side": "left", "shape": "sheet", "table": "sheet",
                        "degree": [1, 1, 1], "periodic_u": False, "control_points": L.tolist()}]}
    C = TV[TT].mean(1)
    on = (C[:, 0] > x0 - 1e-9) & (C[:, 0] < x1 + 1e-9) & (C[:, 1] > y1) & (C[:, 1] < y0)
    A, E, names = _model(TV, TT, fixed, [0.0, 1.0, 0.0], on, skin_nodes=skin, names=("sheet_left",))
    return A, E, names, mus, skin


def test_anchored_origin_lifts_the_insertion_and_keeps_the_top():
    """Brow raise on a tiny forehead. Without the origin anchor the uniformly activated
    sheet shortens towards its middle and pulls the upper forehead skin DOWN (as
    measured on ict_dev_1); with the origin end anchored the top stays and the brow rises more."""
    A, E, names, mus, skin = _forehead()
    Vs = A["TV"][skin]
    top = Vs[:, 1] > 0.045
    brow = (Vs[:, 1] > 0.008) & (Vs[:, 1] < 0.02)
    anchors = {"sheet": 0.15}
    res, Us, dmask = _run(A, E, names, {"sheet": 1.0}, muscles=mus, anchor_origins=anchors)
    res0, Us0, _ = _run(A, E, names, {"sheet": 1.0}, muscles=mus, anchor_origins={})
    rep = res.report["origin_anchors"]
    assert rep["sheet_left"]["tets"] > 0 and rep["n_nodes"] > 0
    assert (dmask == 1).sum() > len(A["bone_nodes"])  # the anchor nodes are Dirichlet nodes
    dy_top, dy_brow = np.median(Us[top, 1]), np.median(Us[brow, 1])
    dy0_top, dy0_brow = np.median(Us0[top, 1]), np.median(Us0[brow, 1])
    assert dy0_top < -2e-4, dy0_top  # the failure: the top pulled down (metres)
    assert dy_top > -0.1 * abs(dy0_top), (dy_top, dy0_top)
    assert dy_brow > 1e-3 and dy_brow > dy0_brow, (dy_brow, dy0_brow)


def test_anchor_of_an_unknown_muscle_is_an_input_error():
    from anatomorph.tasks.errors import InputError

    A, E, names, mus, _ = _forehead()
    with pytest.raises(InputError, match="no such muscle"):
        _run(A, E, names, {"sheet": 1.0}, muscles=mus, anchor_origins={"frontalis": 0.15})
