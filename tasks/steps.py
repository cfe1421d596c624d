"""The one cached-step recipe.

A *step* is a function ``fn(ctx, **inputs) -> dict[str, Ref]`` wrapped by :func:`step`.
Its inputs are :class:`~tasks.store.Ref` artifacts, :class:`FileInput` files, and plain
JSON parameters. Its cache key is::

    sha256(step name, step version, sha256 of the step's own source files (every .py
    file in its folder tasks/<step>/, plus any extra modules it names), input digests,
    parameters, versions of the numeric libraries that change results)

A record ``key -> outputs`` is written after the outputs are stored; a hit needs the
record *and* every output object present with the right digest, otherwise the step runs
again (a killed run, a deleted or tampered object are all recomputed, never trusted).
Two processes that reach the same key serialise on an advisory lock (released by the
kernel if the holder dies), so the second one reuses the first one's result.

Calling a step
--------------
Inside a Prefect flow run a step call goes through a Prefect task (so the dashboard shows
every step; a hit finishes in state ``Cached``). Outside one it runs directly. In
*resolve* mode (:func:`resolving`) a call that would have to compute raises
:class:`NeedsCompute` instead: that is how a run finds out, without starting Prefect,
that every step is already in the cache.
"""

from __future__ import annotations

import contextvars
import hashlib
import importlib.metadata
import inspect
import json
import logging
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterator, Mapping

from anatomorph.tasks.store import Ref, Store, canonical_json, sha256_bytes, sha256_file
from anatomorph.tasks.errors import InputError, StepError

log = logging.getLogger("anatomorph")

#: Libraries whose versions change numeric results: part of every cache key.
DEFAULT_LIBS = ("numpy", "scipy", "trimesh", "pymeshlab", "libigl", "pytetwild", "scikit-image")


@dataclass(frozen=True)
class FileInput:
    """A file outside the store, keyed by its content (not its path)."""

    path: str
    digest: str

    @classmethod
    def of(cls, path: str | Path) -> "FileInput":
        p = Path(path)
        return cls(str(p.resolve()), sha256_file(p))

    def read_bytes(self) -> bytes:
        """The file's bytes, checked against the digest the step was keyed by (a file
        changed since then would give a result under the wrong key); one-line
        :class:`InputError` naming the file otherwise."""
        p = Path(self.path)
        try:
            data = p.read_bytes()
        except OSError as e:
            raise InputError(p, f"cannot read the file ({e.strerror})") from None
        if sha256_bytes(data) != self.digest:
            raise InputError(p, "the file changed while it was being read; run again")
        return data


class NeedsCompute(Exception):
    """Raised in resolve mode by the first step that is not in the cache."""

    def __init__(self, step: str, why: str):
        self.step, self.why = step, why
        super().__init__(f"{step}: {why}")


@dataclass
class RunEvent:
    step: str
    status: str  # "ran" | "reused"
    seconds: float
    key: str
    why: str = ""
    outputs: dict[str, str] = field(default_factory=dict)
    #: the step's own wall-clock parts (``StepContext.time``) from the run that computed it
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class RunContext:
    """Per-run state shared by the steps of one flow run (or one direct run)."""

    store: Store
    slot: str = ""  # identity of the target (its output name); used to explain re-runs
    mode: str = "auto"  # "auto" | "direct" | "resolve"
    events: list[RunEvent] = field(default_factory=list)
    on_event: Callable[[RunEvent], None] | None = None


_RUN: contextvars.ContextVar[RunContext | None] = contextvars.ContextVar("anatomorph_run", default=None)


def current_run() -> RunContext:
    rc = _RUN.get()
    if rc is None:
        rc = RunContext(store=Store())
        _RUN.set(rc)
    return rc


@contextmanager
def run_context(store: Store, slot: str = "", mode: str = "auto",
                on_event: Callable[[RunEvent], None] | None = None) -> Iterator[RunContext]:
    rc = RunContext(store=store, slot=slot, mode=mode, on_event=on_event)
    token = _RUN.set(rc)
    try:
        yield rc
    finally:
        _RUN.reset(token)


@contextmanager
def resolving(store: Store, slot: str = "") -> Iterator[RunContext]:
    with run_context(store, slot, mode="resolve") as rc:
        yield rc


class StepContext:
    """What a step function gets besides its inputs."""

    def __init__(self, step: "Step", store: Store):
        self.step = step
        self.store = store
        self.timings: dict[str, float] = {}

    def time(self, part: str, seconds: float) -> None:
        """Record how long a part of the step took. Timings go into the step's record and
        the run's events (run.json), never into an artifact: an artifact's bytes must
        depend only on the inputs, or every step after it re-runs for nothing."""
        self.timings[part] = round(float(seconds), 4)

    def untimed(self, report: Any, keys: tuple[str, ...] = ("seconds",), path: str = "") -> Any:
        """``report`` (nested dicts and lists) without its timing entries (``keys`` at any
        depth): each number under them goes to :meth:`time`, named by its path
        (``attempts.0.seconds.total``), so a core's report can be stored as it is."""
        if isinstance(report, dict):
            out = {}
            for k, v in report.items():
                name = f"{path}{k}"
                if k in keys:
                    self._time_all(v, name)
                else:
                    out[k] = self.untimed(v, keys, name + ".")
            return out
        if isinstance(report, list):
            return [self.untimed(v, keys, f"{path}{i}.") for i, v in enumerate(report)]
        return report

    def _time_all(self, v: Any, name: str) -> None:
        if isinstance(v, dict):
            for k, x in v.items():
                self._time_all(x, f"{name}.{k}")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            self.time(name, v)

    def log(self, msg: str) -> None:
        log.info("  %s: %s", self.step.name, msg)

    def progress(self, frac: float, msg: str = "") -> None:
        log.info("  %s: %3.0f%% %s", self.step.name, 100.0 * frac, msg)


_CODE_HASHES: dict[tuple[str, ...], str] = {}


def _code_hash(files: tuple[str, ...]) -> str:
    h = _CODE_HASHES.get(files)
    if h is None:
        d = hashlib.sha256()
        for f in files:
            d.update(Path(f).name.encode())
            d.update(Path(f).read_bytes())
        h = _CODE_HASHES[files] = d.hexdigest()
    return h


_LIB_VERSIONS: dict[str, str] = {}


def lib_versions(libs: tuple[str, ...]) -> dict[str, str]:
    out = {}
    for lib in libs:
        if lib not in _LIB_VERSIONS:
            try:
                _LIB_VERSIONS[lib] = importlib.metadata.version(lib)
            except importlib.metadata.PackageNotFoundError:
                _LIB_VERSIONS[lib] = "absent"
        out[lib] = _LIB_VERSIONS[lib]
    return out


def _slot_path(store: Store, slot: str) -> Path:
    return store.root / "slots" / (hashlib.sha256(slot.encode()).hexdigest()[:24] + ".json")


def explain(prev: Mapping[str, Any] | None, cur: Mapping[str, Any]) -> str:
    """Say in words what differs between two key-component dicts."""
    if not prev:
        return "not in the cache (no earlier run of this target)"
    reasons = []
    if prev.get("version") != cur.get("version"):
        reasons.append(f"step version {prev.get('version')} -> {cur.get('version')}")
    if prev.get("code") != cur.get("code"):
        reasons.append("step code changed")
    for k in sorted(set(prev.get("inputs", {})) | set(cur.get("inputs", {}))):
        a, b = prev.get("inputs", {}).get(k), cur.get("inputs", {}).get(k)
        if a != b:
            reasons.append(f"input '{k}' changed")
    for k in sorted(set(prev.get("params", {})) | set(cur.get("params", {}))):
        a, b = prev.get("params", {}).get(k), cur.get("params", {}).get(k)
        if a != b:
            reasons.append(f"parameter '{k}' {json.dumps(a)} -> {json.dumps(b)}")
    for k in sorted(set(prev.get("libs", {})) | set(cur.get("libs", {}))):
        a, b = prev.get("libs", {}).get(k), cur.get("libs", {}).get(k)
        if a != b:
            reasons.append(f"{k} {a} -> {b}")
    return "; ".join(reasons) or "cached result missing or corrupt"


class Step:
    """A cached step (see module docstring). Create with :func:`step`."""

    def __init__(self, fn: Callable[..., dict[str, Ref]], name: str, version: int,
                 code: tuple[str, ...], libs: tuple[str, ...]):
        self.fn = fn
        self.name = name
        self.version = version
        self.code = code
        self.libs = libs
        self.signature = inspect.signature(fn)
        self._task = None
        self.__doc__ = fn.__doc__
        self.__name__ = name

    def __repr__(self) -> str:
        return f"<step {self.name} v{self.version}>"

    # -- key
    def components(self, inputs: Mapping[str, Any]) -> dict[str, Any]:
        bound = self.signature.bind(None, **inputs)
        bound.apply_defaults()
        args = dict(bound.arguments)
        args.pop(next(iter(self.signature.parameters)))  # ctx
        refs, params = {}, {}
        for k, v in args.items():
            if isinstance(v, (Ref, FileInput)):
                refs[k] = v.digest
            elif isinstance(v, Mapping) and v and all(isinstance(x, Ref) for x in v.values()):
                refs[k] = {kk: x.digest for kk, x in sorted(v.items())}
            else:
                params[k] = v
        return {
            "step": self.name,
            "version": self.version,
            "code": _code_hash(self.code),
            "inputs": refs,
            "params": json.loads(canonical_json(params)),
            "libs": lib_versions(self.libs),
        }

    @staticmethod
    def key_of(components: Mapping[str, Any]) -> str:
        return hashlib.sha256(canonical_json(components)).hexdigest()

    # -- execution
    def lookup(self, store: Store, key: str) -> dict[str, Ref] | None:
        rec = self._record(store, key)
        return None if rec is None else rec["outputs"]

    @staticmethod
    def _record(store: Store, key: str) -> dict | None:
        """The step record of ``key`` if every output it names is intact, else None."""
        rec = store.read_record(key)
        if rec is None or not all(store.verify(r) for r in rec["outputs"].values()):
            return None
        return rec

    def execute(self, inputs: Mapping[str, Any], rc: RunContext | None = None) -> tuple[dict[str, Ref], RunEvent]:
        rc = rc or current_run()
        store = rc.store
        t0 = time.perf_counter()
        comps = self.components(inputs)
        key = self.key_of(comps)
        rec = self._record(store, key)
        if rec is None and rc.mode == "resolve":
            raise NeedsCompute(self.name, explain(self._previous(store, rc.slot), comps))
        if rec is not None:
            outs = rec["outputs"]
            ev = RunEvent(self.name, "reused", time.perf_counter() - t0, key,
                          timings=dict(rec.get("timings") or {}))
        else:
            with store.lock(key):
                rec = self._record(store, key)  # another process may have finished it
                if rec is not None:
                    outs = rec["outputs"]
                    ev = RunEvent(self.name, "reused", time.perf_counter() - t0, key,
                                  why="computed by a concurrent run", timings=dict(rec.get("timings") or {}))
                else:
                    why = explain(self._previous(store, rc.slot), comps)
                    log.info("  %-10s running  (%s)", self.name, why)
                    from anatomorph.tasks.limits import step_guard

                    ctx = StepContext(self, store)
                    with step_guard(self.name):  # time limit, MemoryError -> one line
                        outs = self.fn(ctx, **inputs)
                    if not isinstance(outs, dict) or not all(isinstance(v, Ref) for v in outs.values()):
                        raise StepError(f"step {self.name} must return a dict of Refs")
                    store.write_record(key, {"step": self.name, "components": comps,
                                             "outputs": outs,
                                             "seconds": round(time.perf_counter() - t0, 4),
                                             "timings": ctx.timings})
                    ev = RunEvent(self.name, "ran", time.perf_counter() - t0, key, why=why,
                                  timings=dict(ctx.timings))
        ev.outputs = {k: str(v) for k, v in outs.items()}
        if rc.slot:
            self._remember(store, rc.slot, comps)
        rc.events.append(ev)
        if rc.on_event:
            rc.on_event(ev)
        return outs, ev

    def _previous(self, store: Store, slot: str) -> dict | None:
        if not slot:
            return None
        try:
            return json.loads(_slot_path(store, slot).read_bytes()).get(self.name)
        except (FileNotFoundError, ValueError):
            return None

    def _remember(self, store: Store, slot: str, comps: Mapping[str, Any]) -> None:
        p = _slot_path(store, slot)
        with store.lock("slot-" + p.stem):
            try:
                d = json.loads(p.read_bytes())
            except (FileNotFoundError, ValueError):
                d = {"slot": slot}
            if d.get(self.name) != comps:
                d[self.name] = comps
                from anatomorph.tasks.store import atomic_write_bytes
                atomic_write_bytes(p, canonical_json(d))

    # -- Prefect
    def prefect_task(self):
        if self._task is None:
            from prefect import task
            from prefect.cache_policies import NO_CACHE

            step = self

            def run_step(inputs: dict[str, Any]) -> dict[str, Ref]:
                from prefect.states import Completed

                outs, ev = step.execute(inputs)
                if ev.status == "reused":
                    return Completed(data=outs, name="Cached", message="reused from the content-addressed cache")
                return outs

            run_step.__doc__ = self.fn.__doc__
            self._task = task(run_step, name=self.name, task_run_name=self.name,
                              cache_policy=NO_CACHE, persist_result=False)
        return self._task

    def __call__(self, **inputs: Any) -> dict[str, Ref]:
        rc = _RUN.get()
        if rc is not None and rc.mode in ("direct", "resolve"):
            return self.execute(inputs, rc)[0]
        if _in_prefect_flow():
            state = self.prefect_task()(inputs, return_state=True)
            return state.result(raise_on_failure=True)
        return self.execute(inputs)[0]


def _in_prefect_flow() -> bool:
    if "prefect" not in sys.modules:
        return False
    from prefect.context import FlowRunContext

    return FlowRunContext.get() is not None


_TASKS_ROOT = Path(__file__).resolve().parent
_PACKAGE = ["anatomorph", "tasks"]  # the import name of _TASKS_ROOT
#: infrastructure modules whose edits must not invalidate every cached result (the
#: package's own top-level ones, by path: a step folder may hold a file of the same name)
_NOT_HASHED = {_TASKS_ROOT / n for n in ("store.py", "steps.py", "errors.py", "__init__.py")}


def _imported_files(path: Path) -> list[Path]:
    """Project files named by the ``tasks.*`` imports of one source file."""
    import ast

    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names = []
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[:2] == _PACKAGE:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.split(".")[:2] == _PACKAGE]
        for mod in names:
            parts = mod.split(".")[2:]
            if not parts:  # ``from anatomorph.tasks import x``: only x names a module
                continue
            rel = Path(*parts)
            for cand in (_TASKS_ROOT / rel.with_suffix(".py"), _TASKS_ROOT / rel / "__init__.py"):
                if cand.is_file() and cand not in _NOT_HASHED and cand.name != "__init__.py":
                    out.append(cand.resolve())
    return out


def project_sources(files: list[Path]) -> list[Path]:
    """``files`` plus every project module they import, transitively (stable order)."""
    seen: dict[Path, None] = {}
    todo = [Path(f).resolve() for f in files]
    while todo:
        f = todo.pop(0)
        if f in seen:
            continue
        seen[f] = None
        todo.extend(_imported_files(f))
    return list(seen)


def step(name: str, version: int, *, extra_modules: tuple[ModuleType | str, ...] = (),
         libs: tuple[str, ...] = DEFAULT_LIBS) -> Callable[[Callable[..., dict[str, Ref]]], Step]:
    """Make a cached step from ``fn(ctx, **inputs) -> dict[str, Ref]``.

    The code hash covers every ``.py`` file in the folder of the module that defines
    ``fn`` (``tasks/<step>/``: task, core and helpers), every ``tasks.*`` module those
    files import (transitively; the store/step/error infrastructure excepted), and
    ``extra_modules`` (modules or file paths, e.g. data files); bump ``version`` for
    changes the code hash cannot see.
    """

    def deco(fn: Callable[..., dict[str, Ref]]) -> Step:
        src = Path(inspect.getsourcefile(fn)).resolve()
        files = project_sources(sorted(src.parent.glob("*.py")))  # own folder + what it imports
        for m in extra_modules:
            p = Path(m if isinstance(m, str) else inspect.getsourcefile(m)).resolve()
            if p not in files:
                files.append(p)
        return Step(fn, name, version, tuple(str(f) for f in files), libs)

    return deco
