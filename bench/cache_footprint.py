"""Which cached steps an edit of a file invalidates (the cache footprint of the layout).

A step's cache key hashes every ``.py`` file of its folder and the project modules they
import (tasks/steps.py); so where a file lives decides how much an edit of it throws
away. For each file given (default: one of each kind — a preview, the demo-head
generator, a geometry primitive, the model export, a template step, the remesh), this
lists the steps whose code hash covers it, over every step of the template, per-target,
demo and simulation DAGs; and per step the files, lines and folders its key hashes.

Run: ``.venv/bin/python bench/cache_footprint.py [FILE ...]`` (paths relative to the
checkout). Records bench/results/cache_footprint.json / .md (bench/harness.py). Works
on checkouts from before the ``anatomorph`` package name too (``--old``: imports the
flows as ``flows.*``), so a before/after table can be made from two worktrees.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

DEFAULT_FILES = ("tasks/previews/surface.py", "tasks/heads/core.py", "tasks/geometry.py",
                 "tasks/target/export/model.py", "tasks/template/skin/core.py", "tasks/target/remesh/core.py",
                 "tasks/tetmesh.py", "tasks/tetwild.py", "tasks/template/tets/core.py")


def all_steps(old: bool = False) -> list:
    """Every step object of the DAGs, each once, in DAG order."""
    import importlib

    pre = "" if old else "anatomorph."
    mods = {n: importlib.import_module(f"{pre}flows.{n}") for n in ("build_template", "build_model", "demo", "simulate")}
    seen, out = set(), []
    for group in (mods["build_template"].TEMPLATE_STEPS, mods["build_model"].STEPS, mods["demo"].DEMO_STEPS,
                  mods["simulate"].SIMULATE_STEPS):
        for s in group:
            if s.name not in seen:
                seen.add(s.name)
                out.append(s)
    return out


def footprint(files: list[str], steps) -> dict[str, list[str]]:
    """file -> names of the steps whose code hash covers it."""
    code = {s.name: {Path(f).resolve() for f in s.code} for s in steps}
    return {f: [n for n, fs in code.items() if (ROOT / f).resolve() in fs] for f in files}


def main(argv=None) -> int:
    from harness import Result

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", default=list(DEFAULT_FILES))
    ap.add_argument("--old", action="store_true", help="a checkout whose modules import as flows.* / tasks.*")
    a = ap.parse_args(argv)
    steps = all_steps(a.old)
    fp = footprint(a.files, steps)
    lines = [f"{len(steps)} steps; file -> steps an edit of it re-runs", ""]
    lines += ["| file | steps invalidated | which |", "|---|---|---|"]
    for f, names in fp.items():
        lines.append(f"| `{f}` | {len(names) if (ROOT / f).is_file() else 'absent'} | {', '.join(names) or '—'} |")
    lines.append("")
    lines.append("lines hashed per step (its folder and the project modules it imports):")
    hashed = {}
    for s in steps:
        n = sum(len(Path(f).read_text(encoding='utf-8').splitlines()) for f in s.code if f.endswith(".py"))
        folders = sorted({str(Path(f).resolve().parent.relative_to(ROOT)) for f in s.code})
        hashed[s.name] = {"files": len(s.code), "lines": n, "folders": folders}
        lines.append(f"  {s.name:<24} {n:6d} lines in {len(s.code):3d} files, {len(folders)} folders")
    text = "\n".join(lines)
    print(text)
    res = Result("cache_footprint")
    res.figures = {"steps": len(steps), "files": fp, "hashed": hashed}
    res.text = lines
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
