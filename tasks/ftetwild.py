"""The one fTetWild call (``pytetwild.tetrahedralize``), made deterministic.

Every step that tetrahedralizes (template_tets, remesh) calls :func:`tetrahedralize`,
through :mod:`anatomorph.tasks.tetwild`'s flesh pipelines; nothing else imports pytetwild.

Why fTetWild is not deterministic by itself
--------------------------------------------
fTetWild shuffles the order in which it inserts the input triangles with a
``std::mt19937`` seeded from ``std::random_device`` (``sort_input_faces``), so two runs
on the same input give different tets (different counts, not just another order); the
pytetwild API has no seed and no switch for it. Its thread count does not enter: with the
seed fixed, one thread and all threads give the same bytes.

What this module does
---------------------
Each call runs fTetWild in a fresh Python process (it keeps state between calls in one
process: a second call on the same input gives other tets). In that process, for the
duration of the call, the compiled module's import of ``std::random_device::_M_getval``
(its GOT slot, found from the ELF relocations) points at a function returning a fixed
sequence, so the insertion order is the same in every run; the slot is restored
afterwards. The patch is only made where it can be made safely (a 64-bit ELF module that
imports the symbol through a writable slot); elsewhere fTetWild runs unseeded and
:func:`tetrahedralize` says so (``TetwildRun.seeded`` False, ``reason``).

Fixed settings: one thread (``num_threads = 1``: the result does not depend on it with
the seed fixed, and a single thread keeps it that way should a parallel stage ever start
to depend on scheduling), ``quiet``.
"""

from __future__ import annotations

import ctypes
import os
import struct
import tempfile
import threading
from dataclasses import dataclass

import numpy as np

from anatomorph.tasks.errors import MeshError

__all__ = ["TetwildRun", "tetrahedralize", "NUM_THREADS", "SEED"]

#: fTetWild threads (module docstring)
NUM_THREADS = 1
#: the first value the patched ``std::random_device`` returns; each further draw in the
#: same call returns the next integer
SEED = 12345

_SYMBOL = b"_ZNSt13random_device9_M_getvalEv"  # std::random_device::_M_getval()
_LOCK = threading.Lock()
_GETVAL = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)


@dataclass
class TetwildRun:
    """What :func:`tetrahedralize` reports besides the tets.

    ``seeded``: fTetWild's random device was replaced by the fixed sequence (the output
    is then a function of the input and settings); ``draws``: how many values it drew.
    """

    seeded: bool
    draws: int
    num_threads: int
    reason: str = ""


def _elf_slots(path: str, symbol: bytes) -> tuple[list[int], str, int] | str:
    """(GOT slot offsets of ``symbol``'s relocations, name and ``st_value`` of the module's
    ``PyInit_*`` symbol) in the 64-bit little-endian ELF ``path``, or why not."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
        return "not a 64-bit little-endian ELF module"
    shoff, = struct.unpack_from("<Q", data, 0x28)
    shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    SHT_RELA, SHT_DYNSYM = 4, 11
    dynsym = next((s for s in secs if s[1] == SHT_DYNSYM), None)
    if dynsym is None:
        return "no dynamic symbol table"
    strtab = secs[dynsym[6]]

    def name(off):
        start = strtab[4] + off
        return data[start:data.index(b"\0", start)]

    syms = [struct.unpack_from("<IBBHQQ", data, dynsym[4] + k * 24) for k in range(dynsym[5] // 24)]
    init = next(((name(s[0]).decode(), s[4]) for s in syms
                 if name(s[0]).startswith(b"PyInit_") and s[4]), None)
    if init is None:
        return "no PyInit_ symbol"
    target = {k for k, s in enumerate(syms) if name(s[0]) == symbol}
    if not target:
        return "the module does not import std::random_device::_M_getval"
    slots = []
    for s in secs:
        if s[1] == SHT_RELA and s[6] == secs.index(dynsym):
            for k in range(s[5] // 24):
                r_offset, r_info, _ = struct.unpack_from("<QQq", data, s[4] + k * 24)
                if (r_info >> 32) in target and (r_info & 0xFFFFFFFF) in (6, 7):  # GLOB_DAT, JUMP_SLOT
                    slots.append(r_offset)
    return (slots, *init) if slots else "no GOT slot for std::random_device::_M_getval"


def _writable(addr: int) -> bool:
    """Whether ``addr`` lies in a writable mapping of this process."""
    try:
        with open("/proc/self/maps") as f:
            for line in f:
                lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
                if lo <= addr < hi:
                    return "w" in line.split()[1]
    except OSError:
        pass
    return False


class _SeededRandomDevice:
    """Context manager: the extension module's ``std::random_device`` draws return
    ``SEED, SEED + 1, ...`` inside the block (module docstring)."""

    def __init__(self, module):
        self.module = module
        self.draws = 0
        self.reason = ""
        self._saved: list[tuple[int, int]] = []
        self.patched = False

        def getval(_this):
            v = (SEED + self.draws) & 0xFFFFFFFF
            self.draws += 1
            return v

        self._fn = _GETVAL(getval)   # kept alive while patched

    def __enter__(self):
        path = getattr(self.module, "__file__", None)
        if not path or os.name != "posix" or struct.calcsize("P") != 8:
            self.reason = "not a 64-bit POSIX extension module"
            return self
        try:
            found = _elf_slots(path, _SYMBOL)
        except (OSError, struct.error, ValueError, IndexError) as e:
            found = f"cannot read the module's ELF tables: {e}"
        if isinstance(found, str):
            self.reason = found
            return self
        slots, init_name, init_value = found
        try:
            # the loaded module (dlopen of the same path returns the same mapping): its
            # load address is where its PyInit_ symbol is minus that symbol's value
            lib = ctypes.CDLL(path)
            base = ctypes.cast(getattr(lib, init_name), ctypes.c_void_p).value - init_value
        except (OSError, AttributeError, TypeError) as e:
            self.reason = f"cannot locate the loaded module: {e}"
            return self
        addrs = [base + off for off in slots]
        if not all(_writable(a) and _writable(a + 7) for a in addrs):
            self.reason = "the GOT slot is read-only (full RELRO)"
            return self
        new = ctypes.cast(self._fn, ctypes.c_void_p).value
        for a in addrs:
            cell = ctypes.c_uint64.from_address(a)
            self._saved.append((a, cell.value))
            cell.value = new
        self.patched = True
        return self

    def __exit__(self, *exc):
        for a, v in self._saved:
            ctypes.c_uint64.from_address(a).value = v
        self._saved = []
        return False


def _run_here(V, F, opts: dict) -> tuple[np.ndarray, np.ndarray, TetwildRun]:
    """fTetWild in this process, its random device seeded (the child's work)."""
    import pytetwild
    from pytetwild import PyfTetWildWrapper

    with _LOCK, _SeededRandomDevice(PyfTetWildWrapper) as seed:
        TV, TT = pytetwild.tetrahedralize(
            np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int32),
            num_threads=NUM_THREADS, quiet=opts["loglevel"] >= 6, **opts)
    return (np.asarray(TV, np.float64), np.asarray(TT, np.int64),
            TetwildRun(seeded=seed.patched, draws=seed.draws, num_threads=NUM_THREADS,
                       reason=seed.reason))


def _child(folder: str) -> None:
    """Entry point of the fresh process: ``in.npz`` + ``opts.json`` -> ``out.npz`` +
    ``run.json`` in ``folder`` (also fTetWild's working directory)."""
    import json

    with np.load(os.path.join(folder, "in.npz")) as z:
        V, F = z["V"], z["F"]
    with open(os.path.join(folder, "opts.json")) as f:
        opts = json.load(f)
    TV, TT, run = _run_here(V, F, opts)
    np.savez(os.path.join(folder, "out.npz"), TV=TV, TT=TT)
    with open(os.path.join(folder, "run.json"), "w") as f:
        json.dump(run.__dict__, f)


def tetrahedralize(V, F, *, edge_abs: float, epsilon: float, stop_energy: float = 10.0,
                   num_opt_iter: int = 80, simplify: bool = True, coarsen: bool = False,
                   loglevel: int = 6) -> tuple[np.ndarray, np.ndarray, TetwildRun]:
    """fTetWild on the closed surface ``(V, F)``, deterministic where it can be made so.

    Each call runs in a fresh Python process: fTetWild keeps state between calls in one
    process (a second call on the same input gives other tets), so only the first call
    of a process is a function of its input; the fresh process also keeps fTetWild's
    working-directory file and any abort of the library out of the caller.

    Parameters
    ----------
    V : (n, 3) float64
    F : (m, 3) int64
    edge_abs : float
        ideal edge length (absolute, the units of ``V``).
    epsilon : float
        envelope, relative to the bounding-box diagonal.
    stop_energy, num_opt_iter, simplify, coarsen, loglevel
        passed to ``pytetwild.tetrahedralize``.

    Returns
    -------
    TV : (N, 3) float64
    TT : (T, 4) int64
    run : :class:`TetwildRun`
    """
    import json
    import subprocess
    import sys

    opts = {"edge_length_abs": float(edge_abs), "epsilon": float(epsilon),
            "stop_energy": float(stop_energy), "num_opt_iter": int(num_opt_iter),
            "simplify": bool(simplify), "coarsen": bool(coarsen), "loglevel": int(loglevel)}
    with tempfile.TemporaryDirectory(prefix="anatomorph-tetwild-") as tmp:
        np.savez(os.path.join(tmp, "in.npz"), V=np.asarray(V, np.float64),
                 F=np.asarray(F, np.int64))
        with open(os.path.join(tmp, "opts.json"), "w") as f:
            json.dump(opts, f)
        code = ("import sys, json; sys.path[:0] = json.loads(sys.argv[1]); "
                "from anatomorph.tasks.ftetwild import _child; _child(sys.argv[2])")
        r = subprocess.run([sys.executable, "-c", code, json.dumps(sys.path), tmp], cwd=tmp,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if r.returncode != 0 or not os.path.exists(os.path.join(tmp, "out.npz")):
            last = (r.stderr.strip().splitlines() or ["no message"])[-1]
            raise MeshError(f"fTetWild failed (exit {r.returncode}): {last}")
        with np.load(os.path.join(tmp, "out.npz")) as z:
            TV, TT = z["TV"].astype(np.float64), z["TT"].astype(np.int64)
        with open(os.path.join(tmp, "run.json")) as f:
            run = TetwildRun(**json.load(f))
    if len(TT) == 0:
        raise MeshError("fTetWild produced no tets (is the skin closed and the bones inside it?)")
    return TV, TT, run
