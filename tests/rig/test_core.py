"""The rig writer on a tiny mesh made in code: the .glb holds the neutral mesh and every
morph target (read back by trimesh and by parsing the file's own chunks), the Khronos
glTF validator finds no error, the OBJs carry the same shapes, and the target list has
one entry per preset, per muscle (both sides and each side) and per jaw angle."""

from __future__ import annotations

import io
import json
import shutil
import struct
import subprocess

import numpy as np
import pytest
import trimesh

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.simulation.rig import core

#: the Khronos glTF validator from the npm registry (checked: Apache-2.0, no dependencies)
GLTF_VALIDATOR = "gltf-validator@2.0.0-dev.3.10"


def _mesh():
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def _targets(V):
    up = V + np.array([0.0, 0.01, 0.0])                      # a translation
    wide = V * np.array([1.2, 1.0, 1.0])                    # a stretch along x
    bump = V + 0.02 * np.maximum(V[:, 1:2], 0) / 0.1 * V / 0.1  # the upper half pushed out
    return [("up", up), ("wide", wide), ("bump", bump)]


@pytest.fixture(scope="module")
def rig():
    V, F = _mesh()
    T = _targets(V)
    return V, F, T, core.glb_bytes(V, F, T)


def _json_chunk(data):
    ln, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A
    return json.loads(data[20:20 + ln])


def test_glb_container_is_aligned_and_sized(rig):
    V, F, T, data = rig
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert (magic, version, total) == (0x46546C67, 2, len(data))
    jl = struct.unpack_from("<I", data, 12)[0]
    assert jl % 4 == 0
    bl, bk = struct.unpack_from("<II", data, 20 + jl)
    assert bk == 0x004E4942 and bl % 4 == 0 and 28 + jl + bl == len(data)
    js = _json_chunk(data)
    assert js["buffers"] == [{"byteLength": bl}]
    assert all(v["byteOffset"] % 4 == 0 for v in js["bufferViews"])


def test_every_morph_target_round_trips(rig):
    V, F, T, data = rig
    js = _json_chunk(data)
    mesh = js["meshes"][0]
    prim = mesh["primitives"][0]
    assert mesh["extras"]["targetNames"] == ["up", "wide", "bump"]
    assert mesh["weights"] == [0.0, 0.0, 0.0]
    assert len(prim["targets"]) == 3
    for t in prim["targets"]:
        a = js["accessors"][t["POSITION"]]
        assert a["count"] == len(V) and a["type"] == "VEC3" and a["componentType"] == 5126
        assert len(a["min"]) == 3 and len(a["max"]) == 3
    back = core.read_glb(data)
    assert np.array_equal(back["F"], F)
    assert np.array_equal(back["V"], V.astype(np.float32).astype(np.float64))
    for name, Vt in T:
        D = back["targets"][name]
        # the stored displacement is that of the float32 positions
        assert np.abs(back["V"] + D - Vt).max() < 1e-7
        a = js["accessors"][prim["targets"][back["names"].index(name)]["POSITION"]]
        assert np.array_equal(np.float32(a["min"]), D.min(0).astype(np.float32))
        assert np.array_equal(np.float32(a["max"]), D.max(0).astype(np.float32))
    assert np.allclose(back["targets"]["up"], [0.0, 0.01, 0.0], atol=1e-7)
    # normals: unit, and the target normal = base + delta matches the target's own normals
    assert np.allclose(np.linalg.norm(back["N"], axis=1), 1.0, atol=1e-6)
    Nw = back["N"] + back["normal_targets"]["wide"]
    assert np.allclose(Nw, core._unit_normals(T[1][1], F), atol=1e-6)
    assert np.allclose(back["normal_targets"]["up"], 0.0, atol=1e-6)


def test_trimesh_reads_the_neutral_mesh(rig):
    V, F, T, data = rig
    sc = trimesh.load(io.BytesIO(data), file_type="glb", process=False)
    geoms = list(sc.geometry.values()) if isinstance(sc, trimesh.Scene) else [sc]
    assert len(geoms) == 1
    g = geoms[0]
    assert np.array_equal(np.asarray(g.faces), F)
    assert np.allclose(np.asarray(g.vertices), V, atol=1e-7)


def test_uv_is_written_when_given():
    V, F = _mesh()
    uv = np.stack([V[:, 0], V[:, 1]], 1) * 5 + 0.5
    back = core.read_glb(core.glb_bytes(V, F, _targets(V)[:1], uv=uv, normals=False))
    assert back["N"] is None and back["normal_targets"] == {}
    assert np.allclose(back["uv"], uv, atol=1e-6)


def test_bad_inputs_fail_with_one_line():
    V, F = _mesh()
    with pytest.raises(MeshError, match="unique"):
        core.glb_bytes(V, F, [("a", V), ("a", V)])
    with pytest.raises(MeshError, match="target 'b'"):
        core.glb_bytes(V, F, [("b", V[:-1])])
    with pytest.raises(MeshError, match="faces"):
        core.glb_bytes(V, F + len(V), [])
    with pytest.raises(MeshError, match="glTF 2.0"):
        core.read_glb(b"x" * 40)


def test_obj_holds_the_same_shape():
    V, F = _mesh()
    txt = core.obj_bytes(V, F, comment="neutral")
    m = trimesh.load(io.BytesIO(txt), file_type="obj", process=False)
    assert np.array_equal(np.asarray(m.faces), F)
    assert np.allclose(np.asarray(m.vertices), V, rtol=1e-6, atol=1e-9)


def test_rig_targets_presets_muscles_sides_jaw():
    presets = {"neutral": {"activations": {}, "jaw_deg": 0.0},
               "brow_raise": {"activations": {"frontalis": 1.0}, "jaw_deg": 0.0},
               "jaw_open": {"activations": {}, "jaw_deg": 15.0},
               "mix": {"activations": {"frontalis_left": 1.0, "frontalis_right": 1.0}, "jaw_deg": 0.0}}
    muscles = [("frontalis", True), ("procerus", False)]
    plan = core.rig_targets(presets, muscles, (5, 15, 40), (0.0, 30.0))
    names = [t["name"] for t in plan]
    assert names == ["brow_raise", "jaw_open", "mix", "frontalis", "frontalis_left", "frontalis_right",
                     "procerus", "jaw_5deg", "jaw_15deg"]  # neutral is the base; 40 deg is out of range
    by = {t["name"]: t for t in plan}
    assert by["frontalis_left"]["activations"] == {"frontalis_left": 1.0}
    assert by["jaw_5deg"]["jaw_deg"] == 5.0 and by["jaw_5deg"]["activations"] == {}
    # the same load is solved once: both spellings of both frontalis sides, and the jaw
    assert by["mix"]["same_as"] == "brow_raise"
    assert by["frontalis"]["same_as"] == "brow_raise"
    assert by["jaw_15deg"]["same_as"] == "jaw_open"
    assert by["frontalis_left"]["same_as"] is None and by["brow_raise"]["same_as"] is None


def test_activation_key_spells_paired_muscles_as_their_sides():
    paired = {"zygomaticus_major": True, "procerus": False}
    k = core.activation_key({"zygomaticus_major": 0.5}, 0.0, paired)
    assert k == core.activation_key({"zygomaticus_major_left": 0.5, "zygomaticus_major_right": 0.5,
                                     "procerus": 0.0}, 0.0, paired)
    assert k != core.activation_key({"zygomaticus_major_left": 0.5}, 0.0, paired)
    assert k != core.activation_key({"zygomaticus_major": 0.5}, 5.0, paired)


@pytest.fixture(scope="session")
def gltf_validator(tmp_path_factory):
    """``node`` and the pinned glTF validator installed once per session; skip only
    without node/npm."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("the glTF validator needs node and npm (not on PATH)")
    d = tmp_path_factory.mktemp("gltf_validator")
    r = subprocess.run([npm, "install", "--prefix", str(d), "--no-audit", "--no-fund", GLTF_VALIDATOR],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"npm install {GLTF_VALIDATOR} failed: {r.stderr[-2000:]}"
    script = d / "validate.js"
    script.write_text(
        "const v = require('gltf-validator'); const fs = require('fs');\n"
        "const buf = fs.readFileSync(process.argv[2]);\n"
        "v.validateBytes(new Uint8Array(buf), {maxIssues: 0})\n"
        "  .then(r => { console.log(JSON.stringify(r)); })\n"
        "  .catch(e => { console.error(String(e)); process.exit(3); });\n")

    def validate(path):
        out = subprocess.run([node, str(script), str(path)], capture_output=True, text=True, timeout=600,
                             cwd=d)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    return validate


@pytest.mark.slow
def test_khronos_validator_finds_no_error(rig, tmp_path, gltf_validator):
    V, F, T, data = rig
    p = tmp_path / "rig.glb"
    p.write_bytes(data)
    rep = gltf_validator(p)
    iss = rep["issues"]
    assert iss["numErrors"] == 0, iss["messages"]
    assert iss["numWarnings"] == 0, iss["messages"]
    info = rep["info"]
    assert info["hasMorphTargets"] is True
    assert (info["totalVertexCount"], info["totalTriangleCount"]) == (len(V), len(F))
    # a broken file is caught (the check can fail): a morph target's max that is wrong
    js = _json_chunk(data)
    acc = js["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]
    js["accessors"][acc]["max"] = [0.0, 0.0, 0.0]
    raw = json.dumps(js, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 4)
    jl = struct.unpack_from("<I", data, 12)[0]
    bad = data[:12] + struct.pack("<II", len(raw), 0x4E4F534A) + raw + data[20 + jl:]
    bad = bad[:8] + struct.pack("<I", len(bad)) + bad[12:]
    (tmp_path / "bad.glb").write_bytes(bad)
    assert gltf_validator(tmp_path / "bad.glb")["issues"]["numErrors"] > 0
