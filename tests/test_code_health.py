"""Layout rules the code must keep, measured by bench/code_health.py (their one home): no
step folder reads another step folder's private names (file placement decides what a
step's cache key covers, and a private name may change without notice)."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _health():
    spec = importlib.util.spec_from_file_location("code_health", ROOT / "bench" / "code_health.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_checker_sees_each_kind_of_cross_step_private_import():
    h = _health()
    path = ROOT / "tasks" / "target" / "collisions" / "core.py"  # only its folder matters
    src = ("from anatomorph.tasks.template.tets.core import _closest, boundary_faces\n"
           "from anatomorph.tasks.template.tets import core as tc\n"
           "import anatomorph.tasks.heads.core as hc\n"
           "from anatomorph.tasks.poisson import _linsolve\n"
           "from anatomorph.tasks.target.collisions.core import _own\n"  # its own folder: fine
           "from anatomorph.tasks._shared import Ref\n"          # a shared module with a private name: counted apart
           "x = tc._FACES\ny = hc._plane_section\nz = tc.boundary_faces\n")
    cross, shared = h.private_imports(path, ast.parse(src))
    assert cross == sorted(["anatomorph.tasks.template.tets.core._closest", "anatomorph.tasks.template.tets.core._FACES",
                            "anatomorph.tasks.heads.core._plane_section", "anatomorph.tasks.poisson._linsolve"])
    assert shared == ["anatomorph.tasks._shared"]


def test_no_step_imports_another_steps_private_names():
    h = _health()
    found = []
    for p in h.sources():
        cross, _ = h.private_imports(p, ast.parse(p.read_text(encoding="utf-8")))
        found += [f"{p.relative_to(ROOT)}: {x}" for x in cross]
    assert not found, "move these to a shared module (tasks/geometry.py, ...) under a public name:\n" + "\n".join(found)


#: steps whose only job is a picture: their key covers the drawing code
PICTURE_STEPS = {"preset_sheet"}


def test_previews_are_outside_every_computing_steps_key():
    """Editing a plot re-runs no computation: no step but a picture step hashes a file
    under tasks/previews/ or a module that imports matplotlib."""
    previews = ROOT / "tasks" / "previews"
    from tests._steps import all_steps

    steps = all_steps()
    assert {"curves", "surface_morph", "analysis", "export_model", "curves_preview"} <= set(steps)
    bad = {}
    for name, s in sorted(steps.items()):
        if name.endswith("_preview") or name in PICTURE_STEPS:
            continue
        drawn = [str(Path(f).relative_to(ROOT)) for f in s.code
                 if Path(f).is_relative_to(previews) or "import matplotlib" in Path(f).read_text()]
        if drawn:
            bad[name] = drawn
    assert not bad, bad
    # and the checker sees a drawing module in a key: the picture steps' own
    assert all(any(Path(f).is_relative_to(previews) for f in steps[n].code)
               for n in ("curves_preview", "surface_preview", "analysis_preview", "model_preview"))
