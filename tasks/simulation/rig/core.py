"""A blendshape rig: the neutral skin with one morph target per shape, as a binary glTF
2.0 file (``.glb``) and as OBJ files, and the list of the rig's targets.

Pure core: arrays in, bytes or arrays out (numpy only, no file I/O).

glTF layout (glTF 2.0 specification, "Binary glTF Layout", "Morph Targets")
---------------------------------------------------------------------------
One scene, one node, one mesh with one triangle primitive. The GLB container is a
12-byte header (magic ``glTF``, version 2, total length), a JSON chunk padded with
spaces to a multiple of 4 bytes and a BIN chunk padded with zeros. The BIN chunk holds,
each in its own buffer view (every element is 4 bytes wide, so every view starts on a
4-byte boundary as accessors require):

* ``indices``: uint32 triangle corners (``ELEMENT_ARRAY_BUFFER``);
* ``POSITION`` float32 VEC3 with ``min``/``max`` (mandatory for positions), optional
  ``NORMAL`` (unit float32 VEC3) and ``TEXCOORD_0`` (float32 VEC2);
* per morph target a ``POSITION`` displacement accessor (float32 VEC3, with ``min``/
  ``max``, mandatory for morph positions too) and, with normals, a ``NORMAL``
  displacement (the target's unit normal minus the base's).

``mesh.weights`` holds the default weights (all 0: the file opens neutral) and
``mesh.extras.targetNames`` the target names, the convention that Blender's importer
(shape key names) and three.js (``morphTargetDictionary``) read. ``min``/``max`` are
computed from the float32 values written, so they match the data exactly.

Coordinates are written as given (glTF assumes metres and +Y up; a rig in another unit
imports scaled by that unit).
"""

from __future__ import annotations

import json
import struct
from typing import Mapping, Sequence

import numpy as np

from anatomorph.tasks.errors import MeshError
from anatomorph.tasks.geometry import apply_transform, validate_mesh

__all__ = ["glb_bytes", "read_glb", "obj_bytes", "rig_targets", "activation_key", "to_frame"]

_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_FLOAT, _UINT32, _UINT16, _UINT8 = 5126, 5125, 5123, 5121
_GLB_MAGIC, _JSON_CHUNK, _BIN_CHUNK = 0x46546C67, 0x4E4F534A, 0x004E4942
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}
_DTYPE = {_FLOAT: np.float32, _UINT32: np.uint32, _UINT16: np.uint16, _UINT8: np.uint8}


def to_frame(P: np.ndarray, T: np.ndarray | None) -> np.ndarray:
    """Points ``P`` (n, 3) through the 4x4 affine ``T`` (None: unchanged)."""
    P = np.asarray(P, np.float64)
    if T is None:
        return P
    return apply_transform(T, P)


def _unit_normals(V, F) -> np.ndarray:
    """float32 unit vertex normals; a vertex with no area (unreferenced or degenerate
    fan) gets +Y, since glTF requires every NORMAL to be unit length."""
    from anatomorph.tasks.geometry import vertex_normals

    N = vertex_normals(V, F)
    bad = np.linalg.norm(N, axis=1) < 0.5
    N[bad] = (0.0, 1.0, 0.0)
    N = N.astype(np.float32)
    return N / np.linalg.norm(N, axis=1, keepdims=True).astype(np.float32)


def glb_bytes(V: np.ndarray, F: np.ndarray, targets: Sequence[tuple[str, np.ndarray]], *,
              normals: bool = True, uv: np.ndarray | None = None, name: str = "skin",
              generator: str = "anatomorph") -> bytes:
    """The rig as GLB bytes.

    Parameters
    ----------
    V : (n, 3) float64 neutral vertices; F : (m, 3) int64 triangles
    targets : ``[(name, Vt)]``, ``Vt`` (n, 3) the vertices of the target shape (the
        displacement ``Vt - V`` is stored); names must be unique and non-empty
    normals : write ``NORMAL`` for the neutral mesh and a normal displacement per target
    uv : (n, 2) texture coordinates (``TEXCOORD_0``), optional
    """
    V, F = validate_mesh(V, F, name="rig: the neutral mesh")
    n = len(V)
    names = [str(t[0]) for t in targets]
    if len(set(names)) != len(names) or not all(names):
        raise MeshError("rig: target names must be unique and non-empty")
    chunks: list[bytes] = []
    views: list[dict] = []
    accessors: list[dict] = []
    offset = [0]

    def add(arr: np.ndarray, kind: str, ctype: int, target: int, minmax: bool) -> int:
        data = np.ascontiguousarray(arr).tobytes()
        views.append({"buffer": 0, "byteOffset": offset[0], "byteLength": len(data), "target": target})
        chunks.append(data)
        offset[0] += len(data)  # every element is 4 bytes: views stay 4-byte aligned
        acc = {"bufferView": len(views) - 1, "componentType": ctype, "count": int(len(arr)), "type": kind}
        if minmax:
            a = np.asarray(arr).reshape(len(arr), -1)
            acc["min"] = [float(x) for x in a.min(0)]
            acc["max"] = [float(x) for x in a.max(0)]
        accessors.append(acc)
        return len(accessors) - 1

    i_idx = add(F.astype(np.uint32).reshape(-1), "SCALAR", _UINT32, _ELEMENT_ARRAY_BUFFER, False)
    V32 = V.astype(np.float32)
    attrs = {"POSITION": add(V32, "VEC3", _FLOAT, _ARRAY_BUFFER, True)}
    N0 = None
    if normals:
        N0 = _unit_normals(V, F)
        attrs["NORMAL"] = add(N0, "VEC3", _FLOAT, _ARRAY_BUFFER, False)
    if uv is not None:
        uv = np.asarray(uv, np.float64)
        if uv.shape != (n, 2) or not np.isfinite(uv).all():
            raise MeshError(f"rig: uv must be a finite ({n}, 2) array, got {uv.shape}")
        attrs["TEXCOORD_0"] = add(uv.astype(np.float32), "VEC2", _FLOAT, _ARRAY_BUFFER, False)
    prim_targets = []
    for tname, Vt in targets:
        Vt = np.asarray(Vt, np.float64)
        if Vt.shape != V.shape or not np.isfinite(Vt).all():
            raise MeshError(f"rig: target {tname!r} has shape {Vt.shape}, the neutral mesh {V.shape}")
        # the displacement of the float32 positions, so neutral + delta is the target's
        # float32 position up to one rounding
        D = (Vt.astype(np.float32).astype(np.float64) - V32.astype(np.float64)).astype(np.float32)
        t = {"POSITION": add(D, "VEC3", _FLOAT, _ARRAY_BUFFER, True)}
        if normals:
            t["NORMAL"] = add(_unit_normals(Vt, F) - N0, "VEC3", _FLOAT, _ARRAY_BUFFER, False)
        prim_targets.append(t)
    prim = {"attributes": attrs, "indices": i_idx, "mode": 4}
    mesh = {"name": name, "primitives": [prim]}
    if prim_targets:
        prim["targets"] = prim_targets
        mesh["weights"] = [0.0] * len(prim_targets)
        mesh["extras"] = {"targetNames": names}
    gltf = {"asset": {"version": "2.0", "generator": generator},
            "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": name}],
            "meshes": [mesh], "accessors": accessors, "bufferViews": views,
            "buffers": [{"byteLength": offset[0]}]}
    js = json.dumps(gltf, separators=(",", ":"), sort_keys=True).encode("utf-8")
    js += b" " * (-len(js) % 4)
    binary = b"".join(chunks)
    binary += b"\x00" * (-len(binary) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    return (struct.pack("<III", _GLB_MAGIC, 2, total) + struct.pack("<II", len(js), _JSON_CHUNK) + js
            + struct.pack("<II", len(binary), _BIN_CHUNK) + binary)


def _chunks(data: bytes) -> tuple[dict, bytes]:
    if len(data) < 20:
        raise MeshError("glb: shorter than its header")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != _GLB_MAGIC or version != 2:
        raise MeshError(f"glb: not a glTF 2.0 binary (magic {magic:#x}, version {version})")
    if total != len(data):
        raise MeshError(f"glb: header says {total} bytes, the data has {len(data)}")
    pos, js, binary = 12, None, b""
    while pos + 8 <= len(data):
        ln, kind = struct.unpack_from("<II", data, pos)
        body = data[pos + 8:pos + 8 + ln]
        if kind == _JSON_CHUNK:
            js = json.loads(body.decode("utf-8"))
        elif kind == _BIN_CHUNK:
            binary = body
        pos += 8 + ln
    if js is None:
        raise MeshError("glb: no JSON chunk")
    return js, binary


def _accessor(js: dict, binary: bytes, i: int) -> np.ndarray:
    a = js["accessors"][i]
    bv = js["bufferViews"][a["bufferView"]]
    k = _NCOMP[a["type"]]
    dt = np.dtype(_DTYPE[a["componentType"]])
    start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
    stride = bv.get("byteStride", k * dt.itemsize)
    if stride != k * dt.itemsize:
        raise MeshError("glb: interleaved buffer views are not read here")
    arr = np.frombuffer(binary, dtype=dt, count=a["count"] * k, offset=start)
    return arr.reshape(a["count"], k) if k > 1 else arr


def read_glb(data: bytes) -> dict:
    """The first mesh primitive of a GLB (what :func:`glb_bytes` writes): ``{"json",
    "V" (n, 3) float64, "F" (m, 3) int64, "N" (n, 3) or None, "uv" (n, 2) or None,
    "names" [str], "targets" {name: (n, 3) float64 displacement}, "normal_targets" {name:
    (n, 3)} (empty without normals), "weights" [float]}``."""
    js, binary = _chunks(data)
    mesh = js["meshes"][0]
    prim = mesh["primitives"][0]
    at = prim["attributes"]
    V = _accessor(js, binary, at["POSITION"]).astype(np.float64)
    F = _accessor(js, binary, prim["indices"]).astype(np.int64).reshape(-1, 3)
    N = _accessor(js, binary, at["NORMAL"]).astype(np.float64) if "NORMAL" in at else None
    uv = _accessor(js, binary, at["TEXCOORD_0"]).astype(np.float64) if "TEXCOORD_0" in at else None
    tg = prim.get("targets", [])
    names = list(mesh.get("extras", {}).get("targetNames", [f"target_{i}" for i in range(len(tg))]))
    targets = {nm: _accessor(js, binary, t["POSITION"]).astype(np.float64) for nm, t in zip(names, tg)}
    ntargets = {nm: _accessor(js, binary, t["NORMAL"]).astype(np.float64)
                for nm, t in zip(names, tg) if "NORMAL" in t}
    return {"json": js, "V": V, "F": F, "N": N, "uv": uv, "names": names, "targets": targets,
            "normal_targets": ntargets, "weights": list(mesh.get("weights", [0.0] * len(tg)))}


def obj_bytes(V: np.ndarray, F: np.ndarray, *, comment: str = "") -> bytes:
    """Wavefront OBJ text of a triangle mesh (``v`` lines with 7 significant digits, then
    1-based ``f`` lines; vertex order kept, so every OBJ of a rig has the same order)."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    head = "".join(f"# {line}\n" for line in comment.splitlines())
    v = "".join("v %.7g %.7g %.7g\n" % tuple(p) for p in V)
    f = "".join("f %d %d %d\n" % tuple(t) for t in (F + 1))
    return (head + v + f).encode("ascii")


def activation_key(activations: Mapping[str, float], jaw_deg: float,
                   paired: Mapping[str, bool]) -> tuple:
    """A hashable form of one solve's load in which a table name of a paired muscle is
    spelt as its two sides (``{"frontalis": 1}`` == ``{"frontalis_left": 1,
    "frontalis_right": 1}``) and zero activations are dropped: two targets with the same
    key are the same equilibrium, solved once."""
    full: dict[str, float] = {}
    for k in sorted(activations):
        a = float(activations[k])
        for m in ((k + "_left", k + "_right") if paired.get(k) else (k,)):
            full[m] = a
    return (tuple(sorted((m, a) for m, a in full.items() if a != 0.0)), float(jaw_deg))


def rig_targets(presets: Mapping[str, Mapping], muscles: Sequence[tuple[str, bool]],
                jaw_degs: Sequence[float], jaw_range: Sequence[float], *,
                skip_presets: Sequence[str] = ("neutral",)) -> list[dict]:
    """The rig's targets in order: ``{"name", "kind", "activations", "jaw_deg",
    "same_as"}``.

    * one per preset (``presets`` {name: {"activations", "jaw_deg"}}, in the given order;
      ``skip_presets``: the rest pose, which is the rig's neutral mesh, not a target);
    * one per muscle at full activation (``muscles`` [(table name, paired)]): a paired
      muscle gives ``<name>`` (both sides), ``<name>_left`` and ``<name>_right``;
    * the jaw alone at each angle of ``jaw_degs`` inside ``jaw_range`` ([lo, hi] degrees),
      named ``jaw_<angle>deg`` (angles outside the range are left out).

    ``same_as`` names the first earlier target with the same load
    (:func:`activation_key`), else None: that target's solve is reused.
    """
    out: list[dict] = []
    for name, p in presets.items():
        if name in skip_presets:
            continue
        out.append({"name": name, "kind": "preset", "activations": dict(p.get("activations", {})),
                    "jaw_deg": float(p.get("jaw_deg", 0.0))})
    for name, paired in muscles:
        out.append({"name": name, "kind": "muscle", "activations": {name: 1.0}, "jaw_deg": 0.0})
        if paired:
            for side in ("left", "right"):
                out.append({"name": f"{name}_{side}", "kind": "muscle",
                            "activations": {f"{name}_{side}": 1.0}, "jaw_deg": 0.0})
    lo, hi = float(jaw_range[0]), float(jaw_range[1])
    for a in jaw_degs:
        a = float(a)
        if lo <= a <= hi and a != 0.0:
            out.append({"name": f"jaw_{a:g}deg".replace(".", "p"), "kind": "jaw", "activations": {},
                        "jaw_deg": a})
    paired_map = {n: bool(p) for n, p in muscles}
    seen: dict[tuple, str] = {}
    names = set()
    for t in out:
        if t["name"] in names:
            raise MeshError(f"rig: two targets are named {t['name']!r}")
        names.add(t["name"])
        key = activation_key(t["activations"], t["jaw_deg"], paired_map)
        t["same_as"] = seen.get(key)
        seen.setdefault(key, t["name"])
    return out
