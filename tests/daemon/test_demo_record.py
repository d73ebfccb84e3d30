"""The demo's recording sessions give the same recordings in one process or in two."""

from __future__ import annotations

import numpy as np

from reflexd.daemon.cli import commands
from reflexd.daemon.cli.commands import main
from reflexd.sim_backend.demonstrator import config


def test_the_demo_records_the_same_files_in_one_process_or_two(tmp_path, monkeypatch, capsys):
    labels = config.condition_labels()[:3]  # ordinary and two reactive conditions: enough to interleave
    monkeypatch.setattr(config, "condition_labels", lambda: labels)
    runs = {}
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}"
        out.mkdir()
        (out / "stale-000.mcap").write_bytes(b"from an earlier demo")  # a demo folder starts afresh
        runs[jobs] = commands._demo_record(out, 1, 3, jobs)
        lines = capsys.readouterr().out.splitlines()
        # printed in the sessions' order, whichever process ended first
        assert [ln.split()[0] for ln in lines] == ["calibration", *(lb.key for lb in labels)]
        assert sorted(p.name for p in out.glob("*.mcap")) == sorted(p.name for p in runs[jobs][0])
    (paths1, trials1), (paths2, trials2) = runs[1], runs[2]
    names = [p.name for p in paths1]
    assert names == ["calibration-000.mcap", "ordinary-000.mcap", "short-low-left-000.mcap",
                     "short-low-forward-000.mcap"]
    assert [p.name for p in paths2] == names
    for a, b in zip(paths1, paths2, strict=True):
        assert a.read_bytes() == b.read_bytes(), a.name
    # the trials read back come with them, in the same order
    assert [t.trial_id for t in trials1] == [t.trial_id for t in trials2] == [n[:-5] for n in names]
    for a, b in zip(trials1, trials2, strict=True):
        np.testing.assert_array_equal(a.p_board_tool_m, b.p_board_tool_m)
        np.testing.assert_array_equal(a.emg, b.emg)


def test_demo_refuses_no_processes(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--jobs", "0"]) == 2
    assert "--jobs: need at least 1 process" in capsys.readouterr().err
    assert not list(out.rglob("*.mcap"))
