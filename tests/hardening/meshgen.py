"""Hostile input meshes made in code, for the fuzz suite (tests/hardening/test_fuzz.py)
and bench/fuzz.py.

A case is a small dict of plain values (what hypothesis draws, see :func:`case_strategy`);
:func:`make_case` turns it into file bytes deterministically (numpy generator seeded
from the case). Shapes: sphere, cube, blob (a bumpy "bunny-like" sphere), torus, an open
sheet, a head-like ellipsoid with a nose and a partial (cut) one, many tiny components.
Defects: degenerate and duplicated triangles, non-manifold fins and a bow-tie vertex,
inside-out, self-intersection, holes, many components. Extreme scales 1e-6 .. 1e6,
formats PLY (binary and ASCII), OBJ, STL, OFF, truncated files.
"""

from __future__ import annotations

import io

import numpy as np
import trimesh

SHAPES = ("sphere", "cube", "blob", "torus", "sheet", "headlike", "partial_head", "components")
DEFECTS = ("degenerate", "duplicate", "nonmanifold", "bowtie", "inside_out", "self_intersect", "holes",
           "many_components", "nan")
FORMATS = ("ply", "ply_ascii", "obj", "stl", "off")
SCALES = (1e-6, 1e-3, 1.0, 1e3, 1e6)


def _vf(m: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(m.vertices, dtype=np.float64).copy(), np.asarray(m.faces, dtype=np.int64).copy()


def _sphere(sub: int) -> tuple[np.ndarray, np.ndarray]:
    return _vf(trimesh.creation.icosphere(subdivisions=sub))


def shape(name: str, size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(V, F)`` of a base shape about 1 unit across; ``size`` 0..5 sets the triangle
    count (sphere: 80 * 4**size)."""
    sub = int(np.clip(size, 0, 5))
    if name == "sphere":
        return _sphere(max(sub, 1))
    if name == "cube":
        V, F = _vf(trimesh.creation.box(extents=(1.0, 1.0, 1.0)))
        for _ in range(max(sub, 2)):
            V, F = trimesh.remesh.subdivide(V, F)
        return np.asarray(V, float), np.asarray(F, np.int64)
    if name == "blob":  # a lumpy closed surface, like a bunny made of low-frequency bumps
        V, F = _sphere(max(sub, 2))
        d = V / np.linalg.norm(V, axis=1, keepdims=True)
        r = np.ones(len(V))
        for _ in range(6):
            c = rng.normal(size=3)
            c /= np.linalg.norm(c)
            r += rng.uniform(0.1, 0.5) * np.exp(-8.0 * np.sum((d - c) ** 2, axis=1))
        return V * r[:, None], F
    if name == "torus":
        m = trimesh.creation.torus(major_radius=0.5, minor_radius=0.2, major_sections=8 * (sub + 2),
                                   minor_sections=4 * (sub + 2))
        return _vf(m)
    if name == "sheet":  # open, no volume
        n = 4 * (sub + 3)
        x, y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
        V = np.column_stack([x.ravel(), y.ravel(), 0.05 * np.sin(6 * x.ravel())])
        a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
        F = np.vstack([np.column_stack([a, a + 1, a + n]), np.column_stack([a + 1, a + n + 1, a + n])])
        return V, F.astype(np.int64)
    if name in ("headlike", "partial_head"):  # an ellipsoid skull with a nose, chin and ears
        V, F = _sphere(max(sub, 3))
        V = V * np.array([0.075, 0.095, 0.115])
        nose = np.exp(-((V[:, 0] / 0.02) ** 2 + ((V[:, 2] - 0.0) / 0.03) ** 2)) * (V[:, 1] > 0)
        V[:, 1] += 0.03 * nose
        for s in (-1, 1):  # ears
            ear = np.exp(-(((V[:, 1]) / 0.015) ** 2 + ((V[:, 2] - 0.01) / 0.025) ** 2)) * (s * V[:, 0] > 0)
            V[:, 0] += s * 0.012 * ear
        if name == "partial_head":  # cut off below the nose: an open, partial scan
            keep = V[F].mean(axis=1)[:, 2] > rng.uniform(-0.06, 0.0)
            F = F[keep]
        return V, F
    if name in ("hm08", "hm08_partial"):  # a real generated head (needs the pinned sources)
        V, F = _hm08(int(rng.integers(0, 1000)))
        if name == "hm08_partial":  # the lower part cut away below the nose: a partial scan
            z = V[F].mean(axis=1)[:, 1]
            lo, hi = np.percentile(z, [0, 100])
            F = F[z > lo + rng.uniform(0.3, 0.45) * (hi - lo)]
        return V, F
    if name == "components":  # many small closed parts, none dominant
        Vs, Fs, off = [], [], 0
        for _ in range(20 + 10 * sub):
            v, f = _sphere(1)
            Vs.append(v * rng.uniform(0.02, 0.08) + rng.uniform(-1, 1, 3))
            Fs.append(f + off)
            off += len(v)
        return np.vstack(Vs), np.vstack(Fs)
    raise ValueError(name)


_HM08 = {}


def _hm08(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """An HM08 head of tasks/heads (random gender/age, metres), from the pinned sources
    of the checkout's cache (bench only; tests use in-code shapes)."""
    if "data" not in _HM08:
        from anatomorph.tasks.store import default_root
        from anatomorph.tasks.heads.core import load_head_data
        from anatomorph.tasks.sources.core import acquire

        _HM08["data"] = load_head_data(acquire("anny", default_root() / "sources"))
    from anatomorph.tasks.heads.core import Spec, make_head

    r = np.random.default_rng(seed)
    h = make_head(_HM08["data"], Spec(gender=float(r.uniform(0.1, 0.9)), age=float(r.uniform(0.3, 0.7)), unit="m"))
    return np.asarray(h.V, np.float64), np.asarray(h.F, np.int64)


def defect(name: str, V: np.ndarray, F: np.ndarray, rng: np.random.Generator):
    """Apply one defect; returns the new ``(V, F)``."""
    n, m = len(V), len(F)
    if m == 0:
        return V, F
    if name == "degenerate":  # repeated-vertex, collinear and zero-size triangles
        k = max(1, m // 10)
        i = rng.integers(0, n, k)
        j = rng.integers(0, n, k)
        deg = np.column_stack([i, i, j])
        c0 = V[rng.integers(0, n)]
        line = c0 + np.outer(np.arange(3), np.array([1e-3, 0, 0]))
        col = np.array([[n, n + 1, n + 2]])
        zero = np.array([[n + 3, n + 3, n + 3]])
        V = np.vstack([V, line, c0[None]])
        return V, np.vstack([F, deg, col, zero])
    if name == "duplicate":  # the same triangles again, also reversed
        idx = rng.choice(m, size=max(1, m // 5), replace=False)
        return V, np.vstack([F, F[idx], F[idx][:, ::-1]])
    if name == "nonmanifold":  # fins: edges shared by three triangles
        idx = rng.choice(m, size=max(1, m // 50), replace=False)
        cen = V[F[idx]].mean(axis=1)
        nrm = np.cross(V[F[idx, 1]] - V[F[idx, 0]], V[F[idx, 2]] - V[F[idx, 0]])
        tip = cen + 0.5 * nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-30) * \
            np.ptp(V, axis=0).max() * 0.05
        newv = n + np.arange(len(idx))
        return np.vstack([V, tip]), np.vstack([F, np.column_stack([F[idx, 0], F[idx, 1], newv])])
    if name == "bowtie":  # a second copy touching the first at one vertex
        k = int(np.argmax(V[:, 0]))
        V2 = 2 * V[k] - V  # point reflection through vertex k: shares exactly that point
        return np.vstack([V, V2]), np.vstack([F, F[:, ::-1] + n])
    if name == "inside_out":
        return V, F[:, ::-1].copy()
    if name == "self_intersect":  # an overlapping shifted copy, and a patch pushed through
        sh = V + 0.3 * np.ptp(V, axis=0)
        out = V.copy()
        c = V.mean(axis=0)
        sel = rng.choice(n, size=max(1, n // 20), replace=False)
        out[sel] = c - 0.5 * (V[sel] - c)
        return np.vstack([out, sh]), np.vstack([F, F + n])
    if name == "holes":
        keep = rng.random(m) > 0.08
        return V, F[keep]
    if name == "many_components":
        Vs, Fs, off = [V], [F], n
        span = np.ptp(V, axis=0).max() or 1.0
        for _ in range(40):
            v, f = _sphere(1)
            Vs.append(V.mean(axis=0) + v * span * 0.01 + rng.uniform(-1, 1, 3) * span)
            Fs.append(f + off)
            off += len(v)
        return np.vstack(Vs), np.vstack(Fs)
    if name == "nan":
        V = V.copy()
        V[rng.integers(0, n)] = np.nan
        return V, F
    raise ValueError(name)


def encode(V: np.ndarray, F: np.ndarray, fmt: str) -> tuple[bytes, str]:
    """File bytes and extension (without dot)."""
    if fmt == "ply":
        from anatomorph.tasks.store import encode_ply

        return encode_ply(V, F), "ply"
    if fmt == "obj":
        lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in F.tolist()]
        return ("\n".join(lines) + "\n").encode(), "obj"
    if fmt == "off":
        lines = ["OFF", f"{len(V)} {len(F)} 0"] + [f"{x!r} {y!r} {z!r}" for x, y, z in V.tolist()]
        lines += [f"3 {a} {b} {c}" for a, b, c in F.tolist()]
        return ("\n".join(lines) + "\n").encode(), "off"
    m = trimesh.Trimesh(V, F, process=False, validate=False)
    if fmt == "stl":
        return trimesh.exchange.stl.export_stl(m), "stl"
    if fmt == "ply_ascii":
        return trimesh.exchange.ply.export_ply(m, encoding="ascii"), "ply"
    raise ValueError(fmt)


def make_case(case: dict) -> tuple[bytes, str]:
    """The file ``(bytes, extension)`` of one drawn case."""
    rng = np.random.default_rng(int(case.get("seed", 0)))
    V, F = shape(case["shape"], int(case.get("size", 2)), rng)
    for d in case.get("defects", ()):
        V, F = defect(d, V, F, rng)
    with np.errstate(all="ignore"):
        V = V * float(case.get("scale", 1.0)) + np.asarray(case.get("offset", (0.0, 0.0, 0.0))) * \
            float(case.get("scale", 1.0))
    data, ext = encode(V, F, case.get("fmt", "ply"))
    t = case.get("truncate")
    if t is not None:
        data = data[: int(len(data) * float(t))]
    return data, ext


def case_strategy(max_size: int = 3):
    """A hypothesis strategy of case dicts."""
    from hypothesis import strategies as st

    return st.fixed_dictionaries({
        "shape": st.sampled_from(SHAPES),
        "size": st.integers(0, max_size),
        "defects": st.lists(st.sampled_from(DEFECTS), max_size=3, unique=True),
        "scale": st.sampled_from(SCALES),
        "offset": st.sampled_from([(0.0, 0.0, 0.0), (5.0, -3.0, 100.0)]),
        "fmt": st.sampled_from(FORMATS),
        "truncate": st.one_of(st.none(), st.none(), st.floats(0.0, 0.999)),
        "seed": st.integers(0, 2 ** 16),
    })


def case_name(i: int, case: dict) -> str:
    return f"case{i:03d}_{case['shape']}"


# -- running a case through the CLI, in process ---------------------------------------

#: cheap settings for the fuzz runs: a coarse level set grid (the robustness of the
#: steps does not depend on it) and a per-step time limit that counts as a hang
FUZZ_SET = ("levelset.resolution=24", "orient.n_samples=4000")
FUZZ_TIMEOUT = 120


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``flows.cli.main(argv)`` with stdout/stderr captured: ``(exit code, out, err)``."""
    import contextlib

    from anatomorph.flows.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code if isinstance(e.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


def check_case(scan, out, cache, *, until: str | None = "landmarks", extra: tuple[str, ...] = FUZZ_SET,
               timeout: float = FUZZ_TIMEOUT) -> dict:
    """Run ``anatomorph run scan`` and check the hardening contract: exit 0 with the
    outputs, or exit 2 with exactly one ``anatomorph: error:`` line naming the file;
    never a traceback or an internal error; no step past the time limit; afterwards every
    object in the store hashes to its name. Returns ``{"rc", "error", "hang",
    "objects", "corrupt"}``; raises AssertionError (with the log) otherwise."""
    from pathlib import Path

    from anatomorph.tasks.store import Store
    from anatomorph.tasks.target.export.publish import safe_name

    scan, out = Path(scan), Path(out)
    argv = ["run", str(scan), "--out", str(out), "--cache", str(cache), "--step-timeout", str(timeout)]
    if until:
        argv += ["--until", until]
    for s in extra:
        argv += ["--set", s]
    rc, so, se = run_cli(argv)
    log = f"exit {rc}\n--- stdout ---\n{so}\n--- stderr ---\n{se}"
    assert "Traceback" not in so + se, log
    assert "internal error" not in se, log
    errs = [ln for ln in se.splitlines() if ln.startswith("anatomorph: error:")]
    hang = any("exceeded the time limit" in ln for ln in errs)
    folder = out / safe_name(scan.stem)
    if rc == 0:
        assert not errs, log
        files = ("clean.ply", "head.ply", "landmarks.json", "orientation.json", "report.json", "run.json")
        for f in files if until == "landmarks" else ("report.json", "run.json", "model/flesh.vtu"):
            assert (folder / f).is_file(), f"{f} missing\n{log}"
    else:
        assert rc == 2, log
        assert len(errs) == 1, log
        assert str(scan) in errs[0], log
        assert "\n" not in errs[0]
        assert not folder.exists() or not any(folder.iterdir()), log
    n, bad = Store(cache).verify_objects()
    assert not bad, f"corrupt objects {bad}\n{log}"
    return {"rc": rc, "error": errs[0] if errs else "", "hang": hang, "objects": n, "corrupt": len(bad)}


def random_case(rng: np.random.Generator, max_size: int = 3) -> dict:
    """One case drawn with numpy (bench/fuzz.py): the same space as :func:`case_strategy`."""
    nd = int(rng.integers(0, 4))
    t = rng.random()
    return {"shape": str(rng.choice(SHAPES)), "size": int(rng.integers(0, max_size + 1)),
            "defects": [str(d) for d in rng.choice(DEFECTS, size=nd, replace=False)],
            "scale": float(rng.choice(SCALES)),
            "offset": [(0.0, 0.0, 0.0), (5.0, -3.0, 100.0)][int(rng.integers(0, 2))],
            "fmt": str(rng.choice(FORMATS)), "truncate": float(rng.random()) if t < 0.33 else None,
            "seed": int(rng.integers(0, 2 ** 16))}
