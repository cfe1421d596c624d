"""Cached ``sources`` step: the pinned template source wheels, verified and unpacked."""

from __future__ import annotations

import json

from anatomorph.tasks.steps import step
from anatomorph.tasks.sources import core


def sources_root(store):
    """Where unpacked source trees live inside a store."""
    return store.root / "sources"


@step("sources", 1)
def sources(ctx, package: str, version: str, sha256: str) -> dict:
    """Fetch (once) and verify one pinned wheel; the output is its file manifest."""
    pin = core.PINS[package]
    if (pin.version, pin.sha256) != (version, sha256):
        raise ValueError(f"sources: pin mismatch for {package}")
    tree = core.acquire(package, sources_root(ctx.store))
    manifest = json.loads((tree / core.MANIFEST_NAME).read_text())
    ctx.log(f"{package} {version}: {len(manifest.get('files', manifest))} files in {tree}")
    return {"manifest": ctx.store.put_json({"package": package, "version": version,
                                            "sha256": sha256, "tree": tree.name,
                                            "manifest": manifest})}


def pin_params(package: str) -> dict:
    """The ``sources`` step parameters for one entry of :data:`tasks.sources.core.PINS`."""
    pin = core.PINS[package]
    return {"package": package, "version": pin.version, "sha256": pin.sha256}
