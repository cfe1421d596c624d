"""``anatomorph simulate --rig`` refuses the options of a single simulation with one line."""

from __future__ import annotations

from anatomorph.flows.cli import main


def test_rig_takes_no_preset(tmp_path, capsys):
    assert main(["simulate", str(tmp_path), "--rig", "--preset", "smile"]) == 2
    err = capsys.readouterr().err
    assert "--rig" in err and "--preset" in err and "Traceback" not in err
