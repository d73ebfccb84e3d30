"""The command line's small frictions: recordings never silently replaced,
``--duration-s`` an upper bound, messages in the CLI's words, ``--help`` complete,
no PyBullet banner, quiet progress bars off a terminal, ``reflexd plot``."""

from __future__ import annotations

from pathlib import Path

import pytest

from reflexd.daemon.cli.commands import main

# ---------------------------------------------------------------- 1. recordings never overwritten

def test_synth_refuses_to_replace_a_recorded_trial(tmp_path: Path, capsys) -> None:
    out = tmp_path / "demos"
    assert main(["record", "--arm", "sim", "--label", "ordinary", "--trials", "1", "--out", str(out)]) == 0
    recorded = out / "ordinary-000.mcap"
    before = recorded.read_bytes()
    capsys.readouterr()
    assert main(["synth", "--out", str(out), "--trials", "1"]) == 2
    err = capsys.readouterr().err
    assert str(recorded) in err and "--overwrite" in err
    assert recorded.read_bytes() == before
    assert sorted(p.name for p in out.glob("*.mcap")) == ["ordinary-000.mcap"]  # nothing half-written
    assert main(["synth", "--out", str(out), "--trials", "1", "--overwrite"]) == 0
    assert recorded.read_bytes() != before and len(list(out.glob("*.mcap"))) == 13


def test_record_after_synth_numbers_its_trials_after_the_folders(tmp_path: Path) -> None:
    out = tmp_path / "demos"
    assert main(["synth", "--out", str(out), "--trials", "1"]) == 0
    before = (out / "ordinary-000.mcap").read_bytes()
    assert main(["record", "--arm", "sim", "--label", "ordinary", "--trials", "1", "--out", str(out)]) == 0
    assert (out / "ordinary-000.mcap").read_bytes() == before
    assert (out / "ordinary-001.mcap").exists()


def test_the_writer_refuses_an_existing_file_when_asked(tmp_path: Path) -> None:
    from reflexd.daemon.recording.trials import read_trial, write_trial
    from reflexd.sim_backend.demonstrator.trials import synthesize

    t = synthesize(trials_per_condition=1, seed=1)[0]
    p = tmp_path / "t.mcap"
    p.write_bytes(b"keep")
    with pytest.raises(FileExistsError, match="t.mcap"):
        write_trial(p, t, overwrite=False)
    assert p.read_bytes() == b"keep"
    write_trial(p, t)  # the library's default replaces
    assert read_trial(p).trial_id == t.trial_id


def test_record_calibrate_refuses_an_existing_file_before_recording(tmp_path: Path, capsys) -> None:
    p = tmp_path / "calib.mcap"
    p.write_bytes(b"keep")
    assert main(["record", "--calibrate", "--arm", "sim", "-o", str(p)]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "--overwrite" in err and p.read_bytes() == b"keep"
