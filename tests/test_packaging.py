"""The project installs under one import name, ``anatomorph``: every package folder is
listed in pyproject.toml, no module imports the bare folder names, and a built wheel
(non-editable) holds nothing outside ``anatomorph/`` and runs from anywhere."""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: import name -> folder of the checkout, as pyproject.toml's package-dir maps them
TOPS = {"anatomorph.flows": "flows", "anatomorph.tasks": "tasks", "anatomorph.templates": "templates"}


def test_every_package_folder_is_listed_in_pyproject():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    assert PYPROJECT["tool"]["setuptools"]["package-dir"] == {"anatomorph": "anatomorph", **TOPS}
    found = {"anatomorph"}
    for name, folder in TOPS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((name, *rel)))
    assert found - listed == set(), "add these packages to pyproject.toml [tool.setuptools] packages"
    assert listed - found == set(), "pyproject.toml lists packages that do not exist"


def test_no_module_imports_the_bare_folder_names():
    """``import tasks`` / ``from flows ...`` would load a second copy of a module (and
    clash with any other project's ``tasks``): everything goes through ``anatomorph.``."""
    bad = []
    for d in ("anatomorph", "flows", "tasks", "templates", "tests", "bench"):
        for p in (ROOT / d).rglob("*.py"):
            for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
                mods = ([node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                        else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                bad += [f"{p.relative_to(ROOT)}:{node.lineno} {m}" for m in mods
                        if m.split(".")[0] in ("tasks", "flows", "templates")]
    assert bad == []


def test_import_anatomorph_is_cheap_and_names_the_api():
    code = ("import sys, anatomorph; heavy = [m for m in ('prefect', 'numpy') if m in sys.modules]; "
            "assert not heavy, heavy; "
            "assert callable(anatomorph.build_model) and callable(anatomorph.simulate); print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT / "tests")
    assert r.returncode == 0, r.stderr


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory):
    """The wheel built from this checkout, unpacked by pip into a folder of its own."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"  # a copy: the build writes build/ and *.egg-info beside its sources
    for folder in ("anatomorph", *TOPS.values()):
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    for f in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--disable-pip-version-check", "-q", "-w", str(tmp / "dist"), str(src)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    (whl,) = (tmp / "dist").glob("anatomorph-*.whl")
    target = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--disable-pip-version-check",
                        "-q", "--target", str(target), str(whl)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return whl, target


def _run_installed(target: Path, cwd: Path, *args: str, env: dict | None = None):
    # the installed copy comes first on the path; cwd is outside the checkout
    e = {**os.environ, "PYTHONPATH": str(target), **(env or {})}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd, env=e)


@pytest.mark.slow
def test_the_wheel_holds_only_the_anatomorph_package_and_its_data(installed_wheel):
    whl, _ = installed_wheel
    names = zipfile.ZipFile(whl).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"anatomorph", next(t for t in tops if t.endswith(".dist-info"))}
    for data in ("muscles.json", "curves.json", "hm08_landmarks.json", "tissue_depths.json", "presets/smile.json"):
        assert f"anatomorph/templates/{data}" in names
    assert "anatomorph/tasks/steps.py" in names and "anatomorph/flows/cli.py" in names
    ep = next(n for n in names if n.endswith("entry_points.txt"))
    assert "anatomorph = anatomorph.flows.cli:main" in zipfile.ZipFile(whl).read(ep).decode()


@pytest.mark.slow
def test_the_installed_wheel_runs_from_anywhere(installed_wheel, tmp_path):
    _, target = installed_wheel
    code = ("import anatomorph, anatomorph.tasks.steps, anatomorph.flows.api as api; "
            "from anatomorph.templates import template_file; "
            "print(anatomorph.__file__); print(template_file('presets/smile.json')); "
            "print(anatomorph.build_model is api.build_model)")
    r = _run_installed(target, tmp_path, "-c", code)
    assert r.returncode == 0, r.stderr
    init, smile, same = r.stdout.split()
    assert Path(init).is_relative_to(target) and Path(smile).is_relative_to(target) and same == "True"
    r = _run_installed(target, tmp_path, "-m", "anatomorph.flows.cli", "--help")
    assert r.returncode == 0 and "simulatable anatomical face model" in r.stdout, r.stderr


@pytest.mark.slow
@pytest.mark.sources
def test_the_installed_wheel_runs_the_demo_analysis(installed_wheel, tmp_path):
    """``anatomorph demo --until landmarks`` from the installed copy, with its own cache
    (the session's pinned sources linked in: no second download)."""
    _, target = installed_wheel
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "sources").symlink_to(Path(os.environ["ANATOMORPH_CACHE"]) / "sources", target_is_directory=True)
    r = _run_installed(target, tmp_path, "-m", "anatomorph.flows.cli", "demo", "--until", "landmarks",
                       "--out", str(tmp_path / "out"), "--cache", str(cache),
                       env={"ANATOMORPH_STATE": str(tmp_path / "state")})
    assert r.returncode == 0, r.stderr[-2000:]
    assert (tmp_path / "out" / "demo" / "landmarks.json").is_file()
    # the steps' code is the installed copy's: nothing from the checkout was imported
    assert str(ROOT / "tasks") not in r.stderr
