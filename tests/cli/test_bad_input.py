"""Bad input: non-zero exit, one line naming the file and what is wrong, no traceback,
nothing left in the output folder."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from anatomorph.flows.cli import main

ROOT = Path(__file__).resolve().parents[2]


def _obj(V, F=()):
    lines = [f"v {x} {y} {z}" for x, y, z in V] + [f"f {a} {b} {c}" for a, b, c in F]
    return ("\n".join(lines) + "\n").encode()


def _grid_obj(n=12):
    V, F = [], []
    for i in range(n):
        for j in range(n):
            V.append((i, j, 0))
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j + 1
            F += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return V, F


def _cases():
    rng = np.random.default_rng(1)
    V, F = _grid_obj()
    nanV = [list(v) for v in V]
    nanV[3][1] = "nan"
    return {
        "empty.obj": (b"", "empty"),
        "random.ply": (rng.bytes(4096), ""),
        "nan.obj": (_obj(nanV, F), "nan"),
        "badindex.obj": (_obj(V, F[:-1] + [(1, 2, 999)]), "range"),
        "points.obj": (_obj(V), "face"),
        "two.obj": (_obj([(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0)], [(1, 2, 3), (2, 4, 3)]), ""),
        "mesh.xyz": (b"0 0 0\n", "unsupported file type"),
    }


CASES = _cases()


@pytest.mark.parametrize("fname", sorted(CASES))
def test_bad_input_one_line_error(fname, tmp_path, capsys):
    data, hint = CASES[fname]
    scan = tmp_path / fname
    scan.write_bytes(data)
    out = tmp_path / "out"
    rc = main(["run", str(scan), "--out", str(out), "--cache", str(tmp_path / "cache")])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [l for l in err.splitlines() if l.startswith("anatomorph: error")]
    assert len(lines) == 1, err
    assert str(scan) in lines[0]
    assert hint.lower() in lines[0].lower()
    assert "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_missing_file(tmp_path, capsys):
    rc = main(["run", str(tmp_path / "nope.obj"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and "nope.obj: no such file" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_bad_input_in_a_real_process(tmp_path):
    scan = tmp_path / "nan.obj"
    scan.write_bytes(CASES["nan.obj"][0])
    env = dict(os.environ, ANATOMORPH_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, "-m", "anatomorph.flows.cli", "run", str(scan), "--out", str(tmp_path / "out")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith(f"anatomorph: error: {scan}:")
    assert "Traceback" not in r.stderr and r.stdout == ""


def test_unknown_parameter_is_refused(tmp_path, capsys):
    scan = tmp_path / "g.obj"
    scan.write_bytes(_obj(*_grid_obj()))
    rc = main(["run", str(scan), "--set", "clean.nope=1", "--out", str(tmp_path / "o")])
    assert rc == 2 and "has no parameter 'nope'" in capsys.readouterr().err
