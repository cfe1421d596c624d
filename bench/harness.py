"""The bench harness: every figure a bench script prints is also written, with where and how
it was measured, to ``bench/results/<script>.json`` and ``.md``; a script's goals decide
its exit code.

A bench script builds a :class:`Result` (figures, goals, the printed text) and ends with
``sys.exit(main())``, ``main`` returning ``result.publish()``; ``Result(...).tee()`` keeps
everything the script prints from then on as the record's text (so a script only prints). The record holds the commit (and whether the tree had
uncommitted changes), the UTC time, the machine (CPUs, memory, platform), the load
averages before and after, the Python and package versions, and the command line; the
figures are the script's own, never copied by hand. A goal is a figure with a bound; a
missed goal makes the script exit 1 (the figures are still written), so a goal is checked
wherever the script runs.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
PACKAGES = ("numpy", "scipy", "trimesh", "pymeshlab", "libigl", "pytetwild", "scikit-image",
            "prefect", "ai-edge-litert")

__all__ = ["Goal", "Result", "machine"]


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def machine() -> dict:
    """Where and with what a figure was measured."""
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem = round(int(line.split()[1]) / 2 ** 20, 1)
    except OSError:
        pass
    versions = {}
    for p in PACKAGES:
        try:
            versions[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            versions[p] = None
    return {"commit": _git("rev-parse", "HEAD"), "dirty": bool(_git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!bench/results")),
            "cpus": os.cpu_count(), "memory_gib": mem, "platform": platform.platform(),
            "python": platform.python_version(), "packages": versions}


@dataclasses.dataclass
class Goal:
    """``value`` must be ``op`` (``"<="`` or ``">="``) ``bound``."""

    name: str
    value: float
    op: str
    bound: float

    @property
    def met(self) -> bool:
        if self.value is None or not math.isfinite(float(self.value)):
            return False
        return self.value <= self.bound if self.op == "<=" else self.value >= self.bound

    def line(self) -> str:
        v = "n/a" if self.value is None else f"{self.value:.4g}"
        return f"{'met   ' if self.met else 'MISSED'} {self.name}: {v} (goal {self.op} {self.bound:g})"


@dataclasses.dataclass
class Result:
    """One bench run: ``script`` (its file stem), ``figures`` (JSON-able), ``goals``,
    ``text`` (what it printed, kept in the .md)."""

    script: str
    figures: dict = dataclasses.field(default_factory=dict)
    goals: list = dataclasses.field(default_factory=list)
    text: list = dataclasses.field(default_factory=list)
    load_before: list = dataclasses.field(default_factory=_load)
    started: str = dataclasses.field(
        default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"))

    def tee(self) -> "Result":
        """From now until :meth:`publish`, every line printed to ``sys.stdout`` is also
        kept in :attr:`text`. Returns ``self``."""
        if not isinstance(sys.stdout, _Tee):
            sys.stdout = _Tee(sys.stdout, self.text)
        return self

    def untee(self) -> None:
        if isinstance(sys.stdout, _Tee):
            sys.stdout.flush_partial()
            sys.stdout = sys.stdout.stream

    def goal(self, name: str, value, op: str, bound: float) -> Goal:
        g = Goal(name, None if value is None else float(value), op, float(bound))
        self.goals.append(g)
        return g

    def publish(self, out: Path | None = None) -> int:
        """Write ``<script>.json`` / ``.md`` under ``out`` (default bench/results/), print
        the goals, and return the exit code (1 when a goal is missed)."""
        self.untee()
        out = RESULTS if out is None else Path(out)
        out.mkdir(parents=True, exist_ok=True)
        meta = machine() | {"started": self.started, "load_before": self.load_before,
                            "load_after": _load(), "argv": sys.argv[1:]}
        rec = {"script": self.script, "meta": meta, "figures": self.figures,
               "goals": [dataclasses.asdict(g) | {"met": g.met} for g in self.goals]}
        tmp = out / f".{self.script}.json.tmp"
        tmp.write_text(json.dumps(rec, indent=1, default=_jsonable) + "\n", encoding="utf-8")
        tmp.replace(out / f"{self.script}.json")
        md = [f"# bench/{self.script}.py", "",
              f"Generated by `bench/{self.script}.py {' '.join(sys.argv[1:])}`; do not edit.", "",
              f"- commit `{meta['commit'][:12]}`{' (uncommitted changes)' if meta['dirty'] else ''}, {self.started}",
              f"- {meta['cpus']} CPUs, {meta['memory_gib']} GiB, {meta['platform']}, Python {meta['python']}",
              f"- load before {self.load_before}, after {meta['load_after']}",
              "- " + ", ".join(f"{k} {v}" for k, v in meta["packages"].items() if v), ""]
        if self.goals:
            md += ["## Goals", ""] + [f"- {g.line()}" for g in self.goals] + [""]
        md += ["## Output", "", "```", *self.text, "```", ""]
        tmp = out / f".{self.script}.md.tmp"
        tmp.write_text("\n".join(md), encoding="utf-8")
        tmp.replace(out / f"{self.script}.md")
        for g in self.goals:
            print(g.line())
        print(f"results: {out / self.script}.json, .md")
        return 0 if all(g.met for g in self.goals) else 1


class _Tee:
    """A text stream writing through to ``stream`` and appending each complete line to
    ``lines`` (a trailing partial line is kept until its newline or the end)."""

    def __init__(self, stream, lines: list):
        self.stream, self.lines, self._part = stream, lines, ""

    def write(self, s: str) -> int:
        self.stream.write(s)
        *done, self._part = (self._part + s).split("\n")
        self.lines.extend(x.rstrip("\r") for x in done)
        return len(s)

    def flush(self) -> None:
        self.stream.flush()

    def flush_partial(self) -> None:
        if self._part:
            self.lines.append(self._part)
            self._part = ""
        self.stream.flush()

    def __getattr__(self, name):
        return getattr(self.stream, name)


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)
