"""``anatomorph simulate OUT/<name>`` runs on the exported flesh: the remeshed,
quality-checked tets of ``model/flesh.vtu``, with the morphed muscles embedded in them by
``template_embed`` and the neck cap fixed (taken from the template skin's ``is_cap``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from anatomorph.flows.cli import main
from anatomorph.tasks.simulation.simulate import task as st


def test_neck_cap_nodes_follow_the_bound_triangles():
    # 4 skin triangles; vertex 4 is the cap vertex (a fan around it = faces 2, 3)
    F = np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4], [3, 5, 4]])
    is_cap = np.array([0, 0, 0, 0, 1, 0])
    A = {"skin_face": np.array([0, 1, 2, 3, 3, 0])}
    assert st.neck_cap_nodes(A, is_cap, F).tolist() == [0, 0, 1, 1, 1, 0]


def test_neck_cap_nodes_of_another_topology_is_an_error():
    from anatomorph.tasks.errors import MeshError

    F = np.array([[0, 1, 2]])
    with pytest.raises(MeshError, match="neck cap"):
        st.neck_cap_nodes({"skin_face": np.array([0, 5])}, np.zeros(3), F)


@pytest.fixture(scope="module")
def demo_model(tmp_path_factory, sources_dir):
    """The demo model (coarse template; the session store: a cache hit when
    tests/flows/test_build_model.py built it already) and its ``simulate smile``."""
    out = tmp_path_factory.mktemp("simflesh")
    assert main(["demo", "--out", str(out)]) == 0
    folder = out / "demo"
    assert main(["simulate", str(folder), "--preset", "smile"]) == 0
    return folder


@pytest.mark.sources
@pytest.mark.slow
def test_target_simulation_runs_on_the_exported_flesh(demo_model):
    import meshio

    flesh = meshio.read(demo_model / "model" / "flesh.vtu")
    sim = meshio.read(demo_model / "simulate" / "smile" / "tets.vtu")
    # the simulated tets are the exported flesh's (same nodes and tets), not the
    # volume-morph tets
    assert len(sim.points) == len(flesh.points)
    assert len(sim.cells_dict["tetra"]) == len(flesh.cells_dict["tetra"])
    assert np.array_equal(np.sort(sim.cells_dict["tetra"], 1), np.sort(flesh.cells_dict["tetra"], 1))
    rest = sim.points - sim.point_data["displacement"]
    assert np.allclose(rest, flesh.points, atol=1e-6 * np.ptp(flesh.points, 0).max())
    rep = json.loads((demo_model / "simulate" / "smile" / "report.json").read_text())
    assert rep["converged"] and rep["rel_residual"] <= rep["tolerance_rel_residual"]
    assert rep["n_inverted"] == 0
    assert rep["n_tets"] == len(flesh.cells_dict["tetra"])
    assert rep["neck_cap_from"] == "cap_skin" and rep["neck_cap_nodes"] > 0
    assert rep["n_dirichlet"]["fixed"] > 0 and rep["n_dirichlet"]["jaw"] > 0
    assert rep["skin_max_displacement_mm"] > 0
    assert (sim.cell_data["activation"][0] > 0).any()


@pytest.mark.sources
@pytest.mark.slow
def test_model_built_until_volume_morph_is_refused_with_a_message(demo_model, tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--until", "volume_morph"]) == 0
    capsys.readouterr()
    assert main(["simulate", str(tmp_path / "demo"), "--preset", "smile"]) != 0
    err = capsys.readouterr().err
    assert "built only until volume_morph" in err and "Traceback" not in err
