"""The size limit of ingest (decimate with a warning, or refuse), and the limit helpers."""

from __future__ import annotations

import errno
import logging

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.store import Store, encode_ply
from tests.hardening.meshgen import run_cli


def _ball(path, sub=3):
    m = trimesh.creation.icosphere(subdivisions=sub)  # 1280 triangles
    path.write_bytes(encode_ply(np.asarray(m.vertices), np.asarray(m.faces)))
    return path


def test_oversize_target_is_decimated_with_a_warning(tmp_path, caplog):
    from anatomorph.tasks.steps import run_context
    from anatomorph.tasks.target.ingest.task import ingest, scan_input

    store = Store(tmp_path / "cache")
    scan = scan_input(_ball(tmp_path / "ball.ply"))
    with caplog.at_level(logging.WARNING, logger="anatomorph"), run_context(store, "ball", mode="direct"):
        small = ingest(scan=scan, max_faces=300)["mesh"]
        same = ingest(scan=scan)["mesh"]  # under the default limit: untouched
    V, F, _ = store.load_mesh(small)
    assert 100 <= len(F) <= 300
    assert len(store.load_mesh(same)[1]) == 1280
    assert small != same  # the limit is a parameter: part of the cache key
    warn = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warn) == 1 and "1,280 triangles is above the size limit ingest.max_faces=300" in warn[0]
    # deterministic: the same decimation again (a fresh store) gives the same bytes
    store2 = Store(tmp_path / "cache2")
    with run_context(store2, "ball", mode="direct"):
        assert ingest(scan=scan, max_faces=300)["mesh"] == small


@pytest.mark.parametrize("sets, hint", [
    (["ingest.max_faces=300", "ingest.oversize=refuse"], "above the size limit ingest.max_faces=300"),
    (["ingest.oversize=maybe"], "ingest.oversize='maybe': expected one of decimate, refuse"),
    (["ingest.max_faces=10"], "ingest.max_faces=10: expected a whole number of at least 100"),
])
def test_refused_or_bad_size_options_are_one_line_before_any_step(tmp_path, sets, hint):
    scan = _ball(tmp_path / "ball.ply")
    argv = ["run", str(scan), "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"),
            "--until", "landmarks"]
    for s in sets:
        argv += ["--set", s]
    rc, so, se = run_cli(argv)
    errs = [ln for ln in se.splitlines() if ln.startswith("anatomorph: error:")]
    assert rc == 2 and len(errs) == 1 and "Traceback" not in se, se
    assert str(scan) in errs[0] and hint in errs[0], errs
    assert not (tmp_path / "cache" / "steps").exists()  # refused before ingest ran
    assert not (tmp_path / "out").exists()


def test_bad_limit_values_are_one_line(tmp_path):
    scan = _ball(tmp_path / "ball.ply")
    for opt, val, hint in (("--max-memory", "0", "above 0 GB"), ("--step-timeout", "x", "invalid float")):
        rc, so, se = run_cli(["run", str(scan), "--out", str(tmp_path / "o"), opt, val])
        assert rc == 2 and hint in se and "Traceback" not in se, se


def test_environment_errors_are_one_line_messages():
    from anatomorph.tasks.limits import environment_error

    msg = environment_error(OSError(errno.ENOSPC, "No space left on device", "/out/x/report.json"))
    assert msg.startswith("/out/x/report.json: No space left on device; free some space")
    assert environment_error(OSError(errno.EROFS, "Read-only file system", "/ro")).startswith("/ro: Read-only")
    assert environment_error(ValueError("x")) is None
    assert environment_error(OSError(errno.EBADF, "Bad file descriptor")) is None  # a bug, not the user's
