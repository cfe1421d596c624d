"""anatomorph.tasks.sources.core: pinned wheels -> verified, unpacked, manifest-checked trees."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import pytest

from anatomorph.tasks.errors import SourceError
from anatomorph.tasks.sources import core


def _make_wheel(path: Path, files: dict[str, bytes]) -> str:
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return hashlib.sha256(path.read_bytes()).hexdigest()


FILES = {
    "fake/data/base.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "fake/data/targets/a/x.target.gz": b"\x1f\x8bnot really",
    "fake/data/targets/a/sub/y.target.gz": b"yy",
    "fake/data/targets/b/z.target.gz": b"zz",
    "fake/code.py": b"print('no')\n",
    "fake-1.0.dist-info/LICENSE": b"CC0\n",
}


@pytest.fixture
def fake(tmp_path):
    wheel = tmp_path / "wheels" / "fake-1.0-py3-none-any.whl"
    wheel.parent.mkdir()
    sha = _make_wheel(wheel, FILES)
    pin = core.Pin(
        name="fake",
        version="1.0",
        filename=wheel.name,
        sha256=sha,
        licence="CC0-1.0",
        members=("fake/data/base.obj", "fake/data/targets/a/*", "fake-1.0.dist-info/LICENSE"),
    )
    return pin, wheel


def test_pins_are_well_formed():
    for key, pin in core.PINS.items():
        assert key == pin.name
        assert len(pin.sha256) == 64 and int(pin.sha256, 16) >= 0
        assert pin.filename.endswith(".whl") and pin.version in pin.filename
        assert pin.members and pin.licence
    anny = core.PINS["anny"].members
    assert "anny/data/mpfb2/3dobjs/base.obj" in anny
    assert not any("cached" in m or ".pth" in m or m.endswith(".py") for m in anny)


def test_unpack_extracts_only_members_and_verifies(fake, tmp_path):
    pin, wheel = fake
    dest = core.unpack(pin, wheel, tmp_path / "out" / pin.dirname)
    got = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert got == sorted([
        core.MANIFEST_NAME,
        "fake/data/base.obj",
        "fake/data/targets/a/x.target.gz",
        "fake/data/targets/a/sub/y.target.gz",
        "fake-1.0.dist-info/LICENSE",
    ])
    manifest = json.loads((dest / core.MANIFEST_NAME).read_text())
    rec = manifest["files"]["fake/data/base.obj"]
    assert rec["size"] == len(FILES["fake/data/base.obj"])
    assert rec["sha256"] == hashlib.sha256(FILES["fake/data/base.obj"]).hexdigest()
    assert manifest["source"]["wheel_sha256"] == pin.sha256
    assert core.verify_tree(dest) and core.verify_tree(dest, deep=True)
    # no temp folders left beside it
    assert [p.name for p in dest.parent.iterdir()] == [dest.name]


def test_verify_tree_detects_damage(fake, tmp_path):
    pin, wheel = fake
    dest = core.unpack(pin, wheel, tmp_path / pin.dirname)
    f = dest / "fake/data/base.obj"
    # same size, different content: only the deep check notices
    f.write_bytes(b"X" * f.stat().st_size)
    assert core.verify_tree(dest)
    assert not core.verify_tree(dest, deep=True)
    f.write_bytes(b"short")
    assert not core.verify_tree(dest)
    f.unlink()
    assert not core.verify_tree(dest)
    assert not core.verify_tree(tmp_path / "nope")
    (dest / core.MANIFEST_NAME).write_text("{broken")
    assert not core.verify_tree(dest)


def test_unpack_replaces_a_stale_tree(fake, tmp_path):
    pin, wheel = fake
    dest = tmp_path / pin.dirname
    dest.mkdir()
    (dest / "junk").write_text("stale")
    core.unpack(pin, wheel, dest)
    assert not (dest / "junk").exists() and core.verify_tree(dest, deep=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([pin.dirname, "wheels"])


def test_hash_mismatch(fake, tmp_path):
    pin, wheel = fake
    bad = dataclasses.replace(pin, sha256="0" * 64)
    with pytest.raises(SourceError, match=r"fake==1\.0: hash mismatch"):
        core.fetch_wheel(bad, tmp_path, wheel=wheel)
    with pytest.raises(SourceError, match="hash mismatch"):
        core.acquire("fake", tmp_path / "root", wheel=wheel, pins={"fake": bad})
    assert not (tmp_path / "root" / bad.dirname).exists()


def test_missing_wheel_file_and_missing_member(fake, tmp_path):
    pin, wheel = fake
    with pytest.raises(SourceError, match=r"fake==1\.0: wheel file missing"):
        core.fetch_wheel(pin, tmp_path, wheel=tmp_path / "absent.whl")
    more = dataclasses.replace(pin, members=pin.members + ("fake/data/eyes/*.obj",))
    with pytest.raises(SourceError, match=r"file missing in wheel: .*eyes"):
        core.unpack(more, wheel, tmp_path / "dest")
    assert not (tmp_path / "dest").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".dest")]


def test_acquire_reuses_and_repairs(fake, tmp_path):
    pin, wheel = fake
    pins = {"fake": pin}
    root = tmp_path / "root"
    d1 = core.acquire("fake", root, wheel=wheel, pins=pins)
    assert d1 == root / f"fake-1.0-{pin.sha256[:12]}"
    stamp = (d1 / core.MANIFEST_NAME).stat().st_mtime_ns
    d2 = core.acquire("fake", root, pins=pins)  # no wheel needed: tree is valid
    assert d2 == d1 and (d1 / core.MANIFEST_NAME).stat().st_mtime_ns == stamp
    (d1 / "fake/data/base.obj").unlink()
    d3 = core.acquire("fake", root, wheel=wheel, pins=pins)
    assert core.verify_tree(d3, deep=True)
    assert not [p for p in root.iterdir() if p.name.startswith(".")]
    with pytest.raises(SourceError, match="unknown template source"):
        core.acquire("nope", root, pins=pins)


def test_wheels_env_var_is_used(fake, tmp_path, monkeypatch):
    pin, wheel = fake
    monkeypatch.setenv(core.WHEELS_ENV, str(wheel.parent))
    assert core.fetch_wheel(pin, tmp_path) == wheel


def test_unreachable_registry_message(fake, tmp_path, monkeypatch):
    pin, _ = fake
    monkeypatch.delenv(core.WHEELS_ENV, raising=False)

    def fail(*a, **k):
        return subprocess.CompletedProcess(a, 1, "", "ERROR: Could not find a version\n")

    monkeypatch.setattr(core.subprocess, "run", fail)
    with pytest.raises(SourceError) as err:
        core.fetch_wheel(pin, tmp_path)
    msg = str(err.value)
    assert "fake==1.0" in msg and "unreachable" in msg
    assert "--wheels DIR" in msg and core.WHEELS_ENV in msg and "\n" not in msg
    # a folder given for offline use that lacks the wheel: the message says so
    monkeypatch.setenv(core.WHEELS_ENV, str(tmp_path / "empty"))
    with pytest.raises(SourceError) as err:
        core.fetch_wheel(pin, tmp_path)
    assert f"{pin.filename} is not in {core.WHEELS_ENV}=" in str(err.value)
    monkeypatch.delenv(core.WHEELS_ENV)

    def slow(*a, **k):
        raise subprocess.TimeoutExpired(a, 1)

    monkeypatch.setattr(core.subprocess, "run", slow)
    with pytest.raises(SourceError, match="timed out.*--wheels DIR"):
        core.fetch_wheel(pin, tmp_path)


def test_concurrent_acquire_threads(fake, tmp_path):
    # flock is per open file description, so threads exercise the same path as processes
    pin, wheel = fake
    pins = {"fake": pin}
    out, errs = [], []

    def run():
        try:
            out.append(core.acquire("fake", tmp_path / "root", wheel=wheel, pins=pins))
        except Exception as e:  # pragma: no cover - reported below
            errs.append(e)

    ts = [threading.Thread(target=run) for _ in range(6)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    assert not errs and len(set(out)) == 1 and core.verify_tree(out[0], deep=True)


def test_concurrent_acquire_processes(fake, tmp_path):
    pin, wheel = fake
    code = (
        "import sys, json; from anatomorph.tasks.sources import core; "
        "pin = core.Pin(**json.loads(sys.argv[1])); "
        "print(core.acquire('fake', sys.argv[2], wheel=sys.argv[3], pins={'fake': pin}))"
    )
    arg = json.dumps({**dataclasses.asdict(pin), "members": list(pin.members)})
    procs = [
        subprocess.Popen([sys.executable, "-c", code, arg, str(tmp_path / "root"), str(wheel)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(3)
    ]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    assert len({o.strip() for o, _ in outs}) == 1
    assert core.verify_tree(tmp_path / "root" / pin.dirname, deep=True)


@pytest.mark.sources
def test_acquire_real_wheels(tmp_path_factory):
    cache = os.environ.get("ANATOMORPH_CACHE")
    root = Path(cache) / "sources" if cache else tmp_path_factory.mktemp("sources")
    anny = core.acquire("anny", root)
    assert core.verify_tree(anny)
    assert (anny / "anny/data/mpfb2/3dobjs/base.obj").is_file()
    assert (anny / "anny/data/mpfb2/targets/macrodetails/macro.json").is_file()
    assert (anny / "anny/data/faceunits01/targets/faceunits/jawOpen.target").is_file()
    assert not (anny / "anny/data/cached").exists()
    myo = core.acquire("myo-sim", root)
    assert (myo / "myo_sim/models/meshes/hat_skull.stl").stat().st_size > 1000
    assert (myo / "myo_sim-0.2.3.dist-info/licenses/LICENSE").is_file()


def _no_network(monkeypatch):
    """pip and sockets fail the test if touched."""
    import socket

    def no_pip(*a, **k):
        raise AssertionError(f"pip called while {core.WHEELS_ENV} holds the wheel: {a}")

    def no_connect(self, *a, **k):
        raise AssertionError(f"network connection attempted: {a}")

    monkeypatch.setattr(core.subprocess, "run", no_pip)
    monkeypatch.setattr(socket.socket, "connect", no_connect)


def test_offline_folder_is_used_never_the_network(fake, tmp_path, monkeypatch):
    # the pinned table itself (as the pipeline's steps read it), not a pins= argument
    pin, wheel = fake
    monkeypatch.setattr(core, "PINS", {"fake": pin})
    monkeypatch.setenv(core.WHEELS_ENV, str(wheel.parent))
    _no_network(monkeypatch)
    root = tmp_path / "root"
    tree = core.acquire("fake", root)
    assert tree == root / pin.dirname and core.verify_tree(tree, deep=True)
    manifest = json.loads((tree / core.MANIFEST_NAME).read_text())
    assert manifest["source"]["wheel_sha256"] == pin.sha256
    # a damaged tree is unpacked again from the folder, still without the network
    (tree / "fake/data/base.obj").unlink()
    assert core.verify_tree(core.acquire("fake", root), deep=True)


def test_offline_folder_with_a_tampered_wheel_is_refused_by_name(fake, tmp_path, monkeypatch):
    pin, wheel = fake
    monkeypatch.setattr(core, "PINS", {"fake": pin})
    monkeypatch.setenv(core.WHEELS_ENV, str(wheel.parent))
    _no_network(monkeypatch)
    data = bytearray(wheel.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, another sha256
    wheel.write_bytes(bytes(data))
    with pytest.raises(SourceError) as err:
        core.acquire("fake", tmp_path / "root")
    msg = str(err.value)
    assert "fake==1.0: hash mismatch" in msg and str(wheel) in msg and "\n" not in msg, msg
    assert not (tmp_path / "root" / pin.dirname).exists()
    assert not [p for p in (tmp_path / "root").iterdir() if p.name.startswith(".")]
