"""Code-health figures anyone can run: what a newcomer pays for the layout.

Counts, over the project's own sources (``tasks/``, ``flows/``):

* **cross-step private imports**: a module in one step folder (``tasks/<a>/``) importing a
  name or module with a leading underscore from another step folder (``tasks/<b>/``).
  File placement decides what a step's cache key covers, and a private name is free to
  change without notice, so each one is a hidden dependency. Imports of shared top-level
  modules with an underscored name (``tasks/_x.py``) are counted apart: a shared library
  should have a public name.
* **longest functions** (lines from ``def`` to the last line of the body);
* **files over 800 lines** (all, and the step cores ``tasks/[<group>/]<step>/core.py``);
* **repeated blocks**: windows of six consecutive non-blank lines, whitespace-normalised,
  that occur in more than one place (copies that should be one helper).

Run: ``.venv/bin/python bench/code_health.py [--json OUT]``; prints the figures and the
worst offenders and records them (bench/harness.py: bench/results/code_health.json /
.md). Goals: no cross-step private import, no function over 120 lines, no step core over
800 lines; the exit code is 1 while one is missed.
"""

from __future__ import annotations

import argparse
import ast
import collections
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

WINDOW = 6
BIG_FILE = 800


def sources() -> list[Path]:
    return sorted(p for d in ("tasks", "flows") for p in (ROOT / d).rglob("*.py")
                  if "__pycache__" not in p.parts)


#: folders under tasks/ that group step folders (the two DAGs and the simulation)
GROUPS = ("template", "target", "simulation")


def _unit(parts: list[str]) -> tuple[str | None, list[str]]:
    """(the step folder or library package a ``tasks/...`` path lies in, the parts
    inside it): ``tasks/target/clean/core`` -> ``("target/clean", ["core"])``; a shared
    top-level module (``tasks/geometry``) -> ``(None, ...)``."""
    if len(parts) < 2 or parts[0] != "tasks":
        return None, []
    if parts[1] in GROUPS and len(parts) >= 3:
        unit, rest = f"{parts[1]}/{parts[2]}", parts[3:]
    else:
        unit, rest = parts[1], parts[2:]
    return (unit, rest) if (ROOT / "tasks" / unit).is_dir() else (None, [])


def step_of(path: Path) -> str | None:
    """``tasks/[<group>/]<step>/...`` -> its folder (``target/clean``, ``heads``); None
    for shared top-level modules and flows."""
    rel = list(path.relative_to(ROOT).with_suffix("").parts)
    return _unit(rel)[0]


def _parts(mod: str) -> list[str]:
    """``anatomorph.tasks.x.y`` -> ``["tasks", "x", "y"]`` (the folder path under ROOT)."""
    parts = mod.split(".")
    return parts[1:] if parts[0] == "anatomorph" else parts


def private_imports(path: Path, tree: ast.AST) -> tuple[list[str], list[str]]:
    """(cross-step private imports, imports of the shared underscored modules)."""
    here = step_of(path)
    cross, shared = [], []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            mod = node.module
            parts = _parts(mod)
            if len(parts) >= 2 and parts[0] == "tasks" and parts[1].startswith("_") and parts[1] != "__init__":
                shared.append(mod)
                continue
            other, rest = _unit(parts)
            if other is None or other == here:
                continue
            names = [a.name for a in node.names if a.name.startswith("_")]
            if any(p.startswith("_") and p != "__init__" for p in rest):
                names.append(mod)
            cross += [f"{mod}.{n}" if n != mod else n for n in names]
    # a module of another step bound to a name, then a private attribute read off it
    alias = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if _other_step(full, here):
                    alias[a.asname or a.name] = full
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and _other_step(a.name, here):
                    alias[a.asname] = a.name
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in alias and node.attr.startswith("_") and not node.attr.startswith("__")):
            cross.append(f"{alias[node.value.id]}.{node.attr}")
    return sorted(set(cross)), shared


def _other_step(mod: str, here: str | None) -> bool:
    """``mod`` is a module path inside another step folder than ``here``."""
    unit, rest = _unit(_parts(mod))
    return unit is not None and unit != here and bool(rest)


def functions(tree: ast.AST) -> list[tuple[int, str, int]]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out.append((node.end_lineno - node.lineno + 1, node.name, node.lineno))
    return out


def repeated_blocks(files: dict[Path, list[str]]) -> tuple[int, list]:
    """Windows of WINDOW normalised non-blank lines seen in more than one place."""
    seen = collections.defaultdict(list)
    for p, lines in files.items():
        body = [(i + 1, re.sub(r"\s+", " ", s.strip())) for i, s in enumerate(lines)]
        body = [(i, s) for i, s in body if s and not s.startswith(("#", "import ", "from ", '"""', "@"))]
        for j in range(len(body) - WINDOW + 1):
            win = tuple(s for _, s in body[j:j + WINDOW])
            if sum(len(s) for s in win) < 120:  # closing brackets, short returns: not a copy
                continue
            seen[win].append((p, body[j][0]))
    dup = {w: locs for w, locs in seen.items() if len(locs) > 1}
    # distinct copy sites: a run of overlapping windows counts once per place
    sites = set()
    for locs in dup.values():
        for p, ln in locs:
            sites.add((p, ln // WINDOW))
    worst = sorted(dup.items(), key=lambda kv: -len(kv[1]))[:5]
    return len(sites), worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--json", type=Path, help="also write the figures here")
    a = ap.parse_args(argv)
    texts = {p: p.read_text(encoding="utf-8").splitlines() for p in sources()}
    cross, shared, funcs = [], [], []
    for p, lines in texts.items():
        tree = ast.parse("\n".join(lines), filename=str(p))
        c, s = private_imports(p, tree)
        rel = str(p.relative_to(ROOT))
        cross += [(rel, x) for x in c]
        shared += [(rel, x) for x in s]
        funcs += [(n, f"{rel}:{ln} {name}") for n, name, ln in functions(tree)]
    big = sorted(((len(v), str(p.relative_to(ROOT))) for p, v in texts.items() if len(v) > BIG_FILE), reverse=True)
    big_cores = [b for b in big if b[1].endswith("/core.py") and step_of(ROOT / b[1])]
    n_rep, worst = repeated_blocks(texts)
    funcs.sort(reverse=True)
    fig = {"files": len(texts), "lines": sum(len(v) for v in texts.values()),
           "cross_step_private_imports": len(cross),
           "shared_underscored_module_imports": len(shared),
           "longest_function_lines": funcs[0][0] if funcs else 0,
           "functions_over_120_lines": sum(1 for n, _ in funcs if n > 120),
           "files_over_800_lines": len(big), "step_cores_over_800_lines": len(big_cores),
           "repeated_block_sites": n_rep}
    out = ["code health (tasks/, flows/)"]
    out += [f"  {k:<36} {v}" for k, v in fig.items()]
    out += ["", "cross-step private imports:"] + [f"  {rel:<44} {x}" for rel, x in sorted(cross)]
    out += ["", "longest functions:"] + [f"  {n:5d}  {where}" for n, where in funcs[:10]]
    out += ["", "files over 800 lines:"] + [f"  {n:5d}  {rel}" for n, rel in big]
    out += ["", f"most repeated {WINDOW}-line blocks:"]
    for win, locs in worst:
        places = ", ".join(f"{p.relative_to(ROOT)}:{ln}" for p, ln in locs[:4])
        out.append(f"  x{len(locs)}  {win[0][:60]!r}  ({places})")
    print("\n".join(out))
    if a.json:
        a.json.write_text(json.dumps(fig | {"cross": cross, "big_files": big}, indent=1))
    sys.path.insert(0, str(ROOT / "bench"))
    from harness import Result

    res = Result("code_health", figures=fig | {"cross": cross, "big_files": big}, text=out)
    res.goal("cross-step private imports", fig["cross_step_private_imports"], "<=", 0)
    res.goal("longest function (lines)", fig["longest_function_lines"], "<=", 120)
    res.goal("step cores over 800 lines", fig["step_cores_over_800_lines"], "<=", 0)
    return res.publish()


if __name__ == "__main__":
    sys.exit(main())
