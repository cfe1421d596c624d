"""Target names with spaces, unicode, leading dots, ``..``; symlinks out of the scan
folder, ``--name ../../x``: every output lands under OUT (the file system around OUT is
walked before and after)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from tests.hardening.meshgen import run_cli

LM = ["--until", "landmarks"]


def _tree(root: Path) -> set[str]:
    """Every path (files, folders, links) under root, relative, without following links."""
    out = set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for n in dirnames + filenames:
            out.add(os.path.relpath(os.path.join(dirpath, n), root))
    return out


@pytest.mark.sources
def test_names_and_links_never_write_outside_out(tmp_path, hardening_heads, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    head = hardening_heads["e"]  # the bytes of the head other tests computed: cache hits
    box = tmp_path / "box"
    scans = box / "scans dir"
    (scans / "a").mkdir(parents=True)
    outside = box / "outside"
    outside.mkdir()
    (outside / "x.ply").write_bytes(head)
    (box / "b.ply").write_bytes(head)
    (scans / "head one.ply").write_bytes(head)  # a space
    (scans / "tête ünï 头.ply").write_bytes(head)  # unicode
    (scans / "..foo.ply").write_bytes(head)  # leading dots: hidden, skipped by the batch
    (scans / "...ply").write_bytes(head)
    (scans / "x.ply").symlink_to("../outside/x.ply")  # a link to a scan outside DIR
    (scans / "a" / "b.ply").symlink_to("../../b.ply")  # a/../../b
    (scans / "up").symlink_to("../..", target_is_directory=True)  # a folder loop: not followed
    (scans / "bad name .obj").write_bytes(b"v 0 0 0\nf 1 1 1\n")  # fails: only an error log
    out = box / "out"
    before = _tree(box)

    rc, so, se = run_cli(["batch", str(scans), "--out", str(out), "--recursive", *LM, "--jobs", "2"])
    assert rc == 3, se  # the bad file fails, the rest are done
    s = json.loads((out / "summary.json").read_text())
    names = {t["name"]: t["status"] for t in s["targets"]}
    assert names["head_one"] == "done" and names["x"] == "done" and names["b"] == "done", names
    assert names["bad_name"] == "failed"
    assert not any(n.startswith(".") or "/" in n or ".." in n for n in names)
    # `run` with hostile --name values and a dotted file name
    for name in ("../../evil", "/tmp/abs evil", "..", "a/../../b"):
        rc, so, se = run_cli(["run", str(scans / "head one.ply"), "--out", str(out), "--name", name, *LM])
        assert rc == 0, se
    rc, so, se = run_cli(["run", str(scans / "..foo.ply"), "--out", str(out), *LM])
    assert rc == 0, se

    after = _tree(box)
    new = {p for p in after - before}
    outside_out = sorted(p for p in new if not (box / p).resolve().is_relative_to(out.resolve())
                         and not p.startswith("out"))
    assert outside_out == [], outside_out  # nothing new outside OUT
    for p in new:  # and inside OUT, nothing is a link that leads out
        q = box / p
        assert q.resolve().is_relative_to(out.resolve()), p
    assert not Path("/tmp/abs evil").exists()
    top = sorted(p.name for p in out.iterdir())
    assert all(not n.startswith(".") for n in top), top
    assert {"evil", "tmp_abs_evil", "target", "a_.._.._b", "foo"} <= set(top), top
