"""`anatomorph template preview`: the three preview PNGs of the built (coarse) template."""

from __future__ import annotations

import numpy as np
import pytest

from anatomorph.flows.cli import main

NAMES = ("skin.png", "anatomy.png", "muscles.png")


def test_template_preview_needs_a_built_template(tmp_path, capsys):
    empty = tmp_path / "cache"
    empty.mkdir()
    out = tmp_path / "preview"
    assert main(["template", "preview", "--template", "coarse", "--cache", str(empty),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the template is not built" in err and "run `anatomorph template build`" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.sources
@pytest.mark.slow
def test_template_preview_writes_three_pngs(tmp_path, monkeypatch, capsys):
    import matplotlib.image as mpimg

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    coarse = ["--template", "coarse"]
    # the session store's coarse template (a cache hit once tests/flows/test_template.py ran)
    assert main(["template", "build", *coarse]) == 0
    capsys.readouterr()
    out = tmp_path / "preview"
    assert main(["template", "preview", *coarse, "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(out / n) for n in NAMES]
    assert sorted(p.name for p in out.iterdir()) == sorted(NAMES)  # no temporary files left
    for n in NAMES:
        p = out / n
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", n
        assert p.stat().st_size > 20_000, n
        img = mpimg.imread(p)
        assert img.ndim == 3 and img.shape[0] >= 400 and img.shape[1] >= 800, (n, img.shape)
        rgb = img[..., :3].reshape(-1, 3)
        assert rgb.std(0).max() > 0.1, n  # not a single colour
        colours = np.unique((rgb * 255).round().astype(np.uint8), axis=0)
        assert len(colours) > 200, (n, len(colours))
