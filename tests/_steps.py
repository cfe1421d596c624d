"""Every cached step the package defines, for the tests that check what steps' keys cover."""

from __future__ import annotations


def all_steps() -> dict:
    """{name: Step} over every module under anatomorph.tasks (imported here)."""
    import importlib
    import pkgutil

    import anatomorph.tasks as pkg
    from anatomorph.tasks.steps import Step

    steps = {}
    for info in pkgutil.walk_packages(pkg.__path__, "anatomorph.tasks."):
        for obj in vars(importlib.import_module(info.name)).values():
            if isinstance(obj, Step):
                steps.setdefault(obj.name, obj)
    return steps
