"""bench/ is a suite: every script records through bench/harness.py and no docstring holds
copied figures (they live only in the generated bench/results/).

The scripts are parsed (ast), never imported or run: this stays fast and needs none of
the data the benches read.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
NOT_SCRIPTS = {"harness.py", "_common.py"}
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if p.name not in NOT_SCRIPTS)

#: a number, optionally signed / with a decimal part or an exponent
_NUM = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"
_NUMBER = re.compile(r"(?<![A-Za-z_\d.])" + _NUM + r"(?![A-Za-z_\d])")
_DECIMAL = re.compile(r"(?<![A-Za-z_\d.])[-+]?\d+\.\d+(?![\d.])")
#: a number with the unit of a measured time, size or error
_MEASURED = re.compile(_NUM + r"\s?(?:ms|s|mm|MB|GB|GiB|deg)(?![A-Za-z0-9_])")
_WORD = re.compile(r"[A-Za-z_]{2,}")
#: a date or a clock time: when a figure was measured
_WHEN = re.compile(r"\b20\d\d-\d\d-\d\d\b|\b\d\d:\d\d(?::\d\d)? UTC\b")


def figure_lines(doc: str) -> list[str]:
    """Lines of ``doc`` that look like a copied result: a ``|``-table row, a row with more
    numbers than words, three or more decimal numbers, three or more measured figures (a
    number with a unit of time, size or error), or a date / clock time. A line that states
    a goal or shows a command line (``bench/<script>.py ...``) is not a result."""
    out = []
    for line in doc.splitlines():
        s = line.strip()
        if not s or "goal" in s.lower() or re.search(r"bench/\w+\.py", s) and "--" in s:
            continue
        table_row = s.startswith("|") and s.endswith("|") and s.count("|") >= 3
        numbers = len(_NUMBER.findall(s))
        numeric_row = numbers >= 5 and numbers >= len(_WORD.findall(s))
        if (table_row or numeric_row or len(_DECIMAL.findall(s)) >= 3 or len(_MEASURED.findall(s)) >= 3
                or _WHEN.search(s)):
            out.append(line)
    return out


def docstrings(tree: ast.Module):
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            d = ast.get_docstring(node, clean=False)
            if d:
                yield getattr(node, "name", "module"), d


def test_the_suite_is_found():
    assert len(SCRIPTS) >= 20
    assert (BENCH / "harness.py").is_file()


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.name)
def test_script_records_through_the_harness(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    imports_harness = any(
        (isinstance(n, ast.ImportFrom) and n.module == "harness" and any(a.name == "Result" for a in n.names))
        for n in ast.walk(tree))
    assert imports_harness, f"{path.name}: does not import harness.Result"
    names = {n.func.id for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
    assert "Result" in names, f"{path.name}: never builds a Result"
    results = {n.args[0].value for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
               and n.func.id == "Result" and n.args and isinstance(n.args[0], ast.Constant)}
    assert results == {path.stem}, f"{path.name}: records as {results}, not as {path.stem!r}"
    publishes = any(isinstance(n, ast.Return) and isinstance(n.value, ast.Call)
                    and isinstance(n.value.func, ast.Attribute) and n.value.func.attr == "publish"
                    for n in ast.walk(tree))
    assert publishes, f"{path.name}: no `return <result>.publish()` (the exit code comes from the goals)"
    main_guard = [n for n in tree.body if isinstance(n, ast.If) and "__main__" in ast.unparse(n.test)]
    assert len(main_guard) == 1, f"{path.name}: one `if __name__ == '__main__':` entry point"
    assert ast.unparse(main_guard[0].body[-1]).replace(" ", "") == "sys.exit(main())", \
        f"{path.name}: the entry point ends with sys.exit(main())"


@pytest.mark.parametrize("path", SCRIPTS + [BENCH / n for n in sorted(NOT_SCRIPTS)], ids=lambda p: p.name)
def test_no_copied_figures_in_docstrings(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bad = [f"{where}: {line.strip()}" for where, doc in docstrings(tree) for line in figure_lines(doc)]
    assert not bad, f"{path.name}: docstring lines that look like copied results:\n" + "\n".join(bad)


@pytest.mark.parametrize("line", [
    "| run | wall s | ran |",
    "     neutral     5.7     5.5      0       0  0.0e+00    0  1.000    0.00",
    "    sources (anny)               1.7 s ... template_bones 32.8 s, 87.4 s",
    "Last figures (2026-12-13 16:39-16:42 UTC, 2 cores)",
    "open mouth 0.31 deg, median 1.8 mm, worst chin 9.1 mm",
])
def test_figure_lines_catches_a_copied_result(line):
    assert figure_lines(line) == [line]


@pytest.mark.parametrize("line", [
    "Goals: median <= 1.2 mm, 90th percentile <= 3 mm.",
    "|k1| + |k2| relative to the exact 2/R for:",
    "seeds remeshed; seed k keeps the front 40 / 55 / 70 % for k mod 3 = 0 / 1 / 2) and prints",
    "Run: ``nice -n 10 .venv/bin/python bench/landmarks.py [--n 30] [--no-detector]``.",
    "canonical = 0.01 * (z, y, -x).",
])
def test_figure_lines_keeps_goals_and_usage(line):
    assert figure_lines(line) == []
