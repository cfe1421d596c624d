"""Fuzz the input: hostile meshes through the CLI (in process, ``--until landmarks``).

Every case must end with exit 0 and the outputs, or exit 2 and exactly one
``anatomorph: error:`` line naming the file; never a traceback, never a step past the time
limit, and every object in the store still hashes to its name afterwards (see
:func:`tests.hardening.meshgen.check_case`). The hand-picked corner cases run in the quick
subset; hypothesis draws the others (derandomized: the same cases every run; marked slow).
The count is printed at the end of the module (``-s`` shows it).
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings

from tests.hardening import meshgen

TALLY = {"cases": 0, "ok": 0, "error": 0, "objects": 0}
_COUNTER = itertools.count()


@pytest.fixture(scope="module")
def fuzz_root(tmp_path_factory) -> Path:
    """One folder (and one store, ``cache/``) for every case; the closing figures are
    printed when the module ends (a report, not a check: every case is checked as it runs,
    see :func:`_run`)."""
    yield tmp_path_factory.mktemp("fuzz")
    t = TALLY
    sys.__stderr__.write(f"\nfuzz: {t['cases']} cases ({t['ok']} ran to landmarks, {t['error']} one-line "
                         f"errors; {t['objects']} objects verified in the store)\n")


def _run(case: dict, root: Path) -> dict:
    i = next(_COUNTER)
    data, ext = meshgen.make_case(case)
    d = root / f"c{i:03d}"
    d.mkdir()
    scan = d / f"{meshgen.case_name(i, case)}.{ext}"
    scan.write_bytes(data)
    TALLY["cases"] += 1
    try:  # no traceback or internal error, the outputs or one line, no corrupt object
        r = meshgen.check_case(scan, d / "out", root / "cache")
    except AssertionError as e:
        raise AssertionError(f"case {case}: {e}") from None
    assert not r["hang"], (case, r)
    TALLY["ok" if r["rc"] == 0 else "error"] += 1
    TALLY["objects"] = r["objects"]
    return r


_SETTINGS = settings(max_examples=16, derandomize=True, deadline=None, database=None, print_blob=True,
                     phases=(Phase.generate,),  # no shrinking: bounded time
                     suppress_health_check=list(HealthCheck))

#: the corners hypothesis may not reach in a few examples: extreme scales, a big mesh,
#: a partial head, inside-out, truncated files of each format (``make test-fast`` runs
#: those not in ``_LONG``; the drawn cases are slow)
CORNERS = [
    {"shape": "headlike", "size": 3, "defects": [], "scale": 1e6, "offset": (5.0, -3.0, 100.0),
     "fmt": "ply", "truncate": None, "seed": 1},
    {"shape": "partial_head", "size": 3, "defects": ["holes"], "scale": 1e-6,
     "offset": (0.0, 0.0, 0.0), "fmt": "obj", "truncate": None, "seed": 2},
    {"shape": "sphere", "size": 4, "defects": ["inside_out", "duplicate"], "scale": 1.0,
     "offset": (0.0, 0.0, 0.0), "fmt": "stl", "truncate": None, "seed": 3},
    {"shape": "blob", "size": 3, "defects": ["nonmanifold", "self_intersect", "degenerate"],
     "scale": 1e3, "offset": (0.0, 0.0, 0.0), "fmt": "off", "truncate": None, "seed": 4},
    {"shape": "components", "size": 1, "defects": ["bowtie"], "scale": 1.0,
     "offset": (0.0, 0.0, 0.0), "fmt": "ply_ascii", "truncate": None, "seed": 5},
    {"shape": "headlike", "size": 3, "defects": [], "scale": 1.0, "offset": (0.0, 0.0, 0.0),
     "fmt": "ply", "truncate": 0.6, "seed": 6},
    {"shape": "cube", "size": 2, "defects": [], "scale": 1.0, "offset": (0.0, 0.0, 0.0),
     "fmt": "obj", "truncate": 0.5, "seed": 7},
    {"shape": "torus", "size": 2, "defects": ["many_components"], "scale": 1.0,
     "offset": (0.0, 0.0, 0.0), "fmt": "stl", "truncate": 0.3, "seed": 8},
    {"shape": "sheet", "size": 0, "defects": ["nan"], "scale": 1.0, "offset": (0.0, 0.0, 0.0),
     "fmt": "off", "truncate": None, "seed": 9},
]


#: the corner cases that run the whole analysis (the head-like one reaches the landmarks,
#: the blob the face prior) take most of the module's time: slow, with the drawn cases
_LONG = (1, 4)


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c["seed"] in _LONG else c
                                  for c in CORNERS],
                         ids=[f"{c['shape']}-{c['fmt']}-{c['seed']}" for c in CORNERS])
def test_fuzz_corner_cases_give_a_model_or_one_line(case, fuzz_root):
    _run(case, fuzz_root)


@pytest.mark.slow  # 16 drawn cases, each a run to the landmarks or to its error
@_SETTINGS
@given(case=meshgen.case_strategy(max_size=2))
def test_fuzz_inputs_give_a_model_or_one_line(case, fuzz_root):
    _run(case, fuzz_root)
