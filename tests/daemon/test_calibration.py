"""EMG calibration from explicit calibration recordings: recording, reading, the
estimate, its refusals, and the learner's choice of calibration."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from reflexd.daemon.cli.commands import main as cli
from reflexd.daemon.cli.record import record_sim_calibration
from reflexd.daemon.recording.calibration import (
    SEGMENTS_META_KEY,
    CalibrationError,
    Segment,
    calibration_from_recordings,
    calibration_from_trials,
    choose_calibration,
    decode_segments,
    encode_segments,
)
from reflexd.daemon.recording.learn import learn_from_trials
from reflexd.daemon.recording.record import CalibrationProtocol, RecordError, RecordSettings, calibration_path
from reflexd.daemon.recording.trials import read_trial, read_trials, write_trial
from reflexd.drivers.types import EMG_RATE_HZ, TrialLabel
from reflexd.sim_backend.emg import SimEmg
from reflexd.sim_backend.emg_config import REST_ACTIVATION, SimEmgConfig
from reflexd.skills.emg import envelopes_offline, estimate_calibration

SHORT = CalibrationProtocol(rest_s=3.0, reps=2, hold_s=2.0, pause_s=2.0, tail_s=1.0)


@pytest.fixture(scope="module")
def calib(tmp_path_factory) -> Path:
    return record_sim_calibration(tmp_path_factory.mktemp("calib") / "calib.mcap", seed=4, protocol=SHORT)


@pytest.fixture(scope="module")
def demos(synthetic_trials):
    return [t for t in synthetic_trials if t.label.kind == "ordinary"][:2] + \
        [t for t in synthetic_trials if t.label.kind == "reactive"]


def steady_envelope(level: float, seed: int = 11, seconds: float = 6.0) -> np.ndarray:
    """(8,) mean zero-phase envelope of the simulated armband held at ``level``."""
    emg = SimEmg(SimEmgConfig(activation_level=level, seed=seed))
    with emg:
        b = emg.poll(int(seconds * 1e9))
    return envelopes_offline(b.samples, EMG_RATE_HZ)[200:].mean(axis=0)


# ------------------------------------------------------------------ the recording

def test_a_calibration_recording_is_a_recording_of_kind_calibration(calib: Path) -> None:
    t = read_trial(calib)
    assert t.label.kind == "calibration" and t.label.key == "calibration" and t.obstacle is None
    assert t.trial_id == "calib" and t.synthetic
    segs = decode_segments(t.meta[SEGMENTS_META_KEY])
    assert [(s.phase, s.rep) for s in segs] == [("rest", 0), ("mvc", 1), ("relax", 1), ("mvc", 2),
                                                ("relax", 2)]
    assert segs[1].end_s - segs[1].start_s == pytest.approx(2.0)
    # the protocol and the 0.15 s the session waits for late EMG after it
    assert t.emg.shape[0] == pytest.approx((SHORT.duration_s + 0.15) * EMG_RATE_HZ, abs=4)
    with open(calib, "rb") as f:
        md = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert md["reflexd"]["kind"] == "calibration"


def test_read_trials_leaves_calibrations_out_unless_asked(calib: Path, demos, tmp_path: Path) -> None:
    write_trial(tmp_path / "ordinary-000.mcap", demos[0])
    (tmp_path / "calib.mcap").write_bytes(calib.read_bytes())
    assert [t.trial_id for t in read_trials(tmp_path)] == [demos[0].trial_id]
    assert sorted(t.label.kind for t in read_trials(tmp_path, include_calibration=True)) == \
        ["calibration", "ordinary"]


def test_the_simulated_operators_levels_are_its_rest_and_full_activation(calib: Path) -> None:
    cal, trials = calibration_from_recordings(calib)
    assert len(trials) == 1
    # the estimate recovers the armband's steady envelopes at rest and at activation 1 (the
    # short protocol's 2 s of settled rest is a noisy mean of a 3 Hz envelope: 15 %)
    np.testing.assert_allclose(cal.rest, steady_envelope(REST_ACTIVATION), rtol=0.15)
    # the peak window is the strongest second: above the mean of a constant effort by a few per cent
    ratio = cal.mvc / steady_envelope(1.0)
    assert np.all((ratio > 0.97) & (ratio < 1.15)), ratio
    assert np.all(cal.mvc > 10 * cal.rest)


def test_segments_round_trip_and_bad_ones_are_named() -> None:
    segs = [Segment("rest", 0.0, 5.0), Segment("mvc", 5.0, 8.0, 1), Segment("relax", 8.0, 18.0, 1)]
    assert decode_segments(encode_segments(segs)) == segs
    with pytest.raises(ValueError, match="not JSON"):
        decode_segments("[{")
    with pytest.raises(ValueError, match=r"calibration_segments\[0\].*phase must be one of"):
        decode_segments(json.dumps([{"phase": "squeeze", "start_s": 0, "end_s": 1}]))
    with pytest.raises(ValueError, match=r"calibration_segments\[0\].*start_s < end_s"):
        decode_segments(json.dumps([{"phase": "rest", "start_s": 2, "end_s": 1}]))


# ------------------------------------------------------------------ refusals

def with_segments(trial, segments):
    return dataclasses.replace(trial, meta={**trial.meta, SEGMENTS_META_KEY: encode_segments(segments)})


def test_a_calibration_without_rest_or_contractions_is_refused(calib: Path) -> None:
    t = read_trial(calib)
    segs = decode_segments(t.meta[SEGMENTS_META_KEY])
    with pytest.raises(CalibrationError,
                       match="calib: no EMG inside a rest segment: the calibration lacks its rest"):
        calibration_from_trials([with_segments(t, [s for s in segs if s.phase != "rest"])])
    with pytest.raises(CalibrationError, match="lacks its contractions"):
        calibration_from_trials([with_segments(t, [s for s in segs if s.phase != "mvc"])])
    with pytest.raises(CalibrationError, match="no calibration_segments"):
        calibration_from_trials([dataclasses.replace(t, meta={})])
    no_emg = dataclasses.replace(t, emg=np.zeros((0, 8), dtype=np.int8), emg_t_s=np.zeros(0))
    with pytest.raises(CalibrationError, match="calib: no EMG"):
        calibration_from_trials([no_emg])
    with pytest.raises(CalibrationError, match="no calibration recordings"):
        calibration_from_trials([])


def test_a_short_rest_is_refused(calib: Path) -> None:
    t = read_trial(calib)
    segs = [Segment("rest", 0.0, 1.5)] + [s for s in decode_segments(t.meta[SEGMENTS_META_KEY])
                                          if s.phase != "rest"]
    with pytest.raises(CalibrationError, match=r"0.5 s of settled rest .* need at least 1 s"):
        calibration_from_trials([with_segments(t, segs)])


def test_a_flat_channel_is_refused_naming_it(calib: Path) -> None:
    t = read_trial(calib)
    emg = t.emg.copy()
    rng = np.random.default_rng(0)
    emg[:, 3] = np.rint(2.0 * rng.standard_normal(emg.shape[0])).astype(np.int8)  # electrode off: noise only
    with pytest.raises(CalibrationError, match=r"channel 3: flat \(MVC level .* is not above 2 x its rest"):
        calibration_from_trials([dataclasses.replace(t, emg=emg)])


def test_a_saturated_channel_is_refused_naming_it(calib: Path) -> None:
    t = read_trial(calib)
    emg = t.emg.astype(np.int32)
    emg[:, 5] = np.clip(emg[:, 5] * 6, -128, 127)
    with pytest.raises(CalibrationError, match=r"channel 5: saturated \(\d+% of its samples in the "
                                               r"contractions at the int8 limits, more than 25%\)"):
        calibration_from_trials([dataclasses.replace(t, emg=emg.astype(np.int8))])


def test_a_demonstration_is_no_calibration(demos, tmp_path: Path) -> None:
    p = write_trial(tmp_path / "ordinary-000.mcap", demos[0])
    with pytest.raises(CalibrationError,
                       match=r"ordinary-000.mcap: label 'ordinary': a demonstration, not a calibration "
                             r"recording \(record one with: reflexd record --calibrate\)"):
        calibration_from_recordings(p)


# ------------------------------------------------------------------ the learner's choice

def test_the_learner_uses_calibration_trials_among_the_trials(calib: Path, demos) -> None:
    c = read_trial(calib)
    skill = learn_from_trials([*demos, c])
    assert skill.emg["source"] == "trials" and skill.emg["calibration_recordings"] == ["calib"]
    assert skill.emg["calibration"] == calibration_from_trials([c]).to_dict()
    assert "calib" not in skill.provenance["trials"]  # not a demonstration
    assert skill.provenance["trials"] == [t.trial_id for t in demos]


def test_without_calibration_trials_it_pools_the_percentiles_and_warns(demos, caplog) -> None:
    with caplog.at_level(logging.WARNING):
        skill = learn_from_trials(demos)
    assert skill.emg["source"] == "pooled-percentile"
    assert "no calibration recording among the trials" in caplog.text and "percentile" in caplog.text
    # the same numbers as before there were calibration recordings
    assert skill.emg["calibration"] == estimate_calibration([t.emg for t in demos], EMG_RATE_HZ).to_dict()


def test_a_given_calibration_wins(calib: Path, demos) -> None:
    c = read_trial(calib)
    given = estimate_calibration([t.emg for t in demos], EMG_RATE_HZ)
    cal, info = choose_calibration([*demos, c], given)
    assert cal is given and info == {"source": "given"}
    assert learn_from_trials([*demos, c], calibration=given).emg["source"] == "given"


def test_calibration_trials_alone_are_nothing_to_learn_from(calib: Path) -> None:
    with pytest.raises(ValueError,
                       match=r"no trials to learn from \(calibration recordings are no demonstrations\)"):
        learn_from_trials([read_trial(calib)])


# ------------------------------------------------------------------ the commands

def test_record_calibrate_and_learn_with_it(tmp_path: Path, demos, capsys) -> None:
    out = tmp_path / "calibs"
    assert cli(["record", "--calibrate", "-o", str(out), "--rest-s", "3", "--reps", "2", "--hold-s", "2",
                "--pause-s", "2"]) == 0
    text = capsys.readouterr().out
    assert "| channel | rest | MVC | MVC / rest |" in text and "calibration-000.mcap" in text
    assert calibration_path(out) == out / "calibration-001.mcap"  # numbering continues
    rec = tmp_path / "demos"
    rec.mkdir()
    for t in demos:
        write_trial(rec / f"{t.trial_id}.mcap", t)
    skill_path = tmp_path / "skill.json"
    assert cli(["learn", str(rec), "--calibration", str(out / "calibration-000.mcap"), "-o", str(skill_path),
                "--max-groups", "4"]) == 0
    assert "EMG calibration: trials (calibration-000)" in capsys.readouterr().out
    emg = json.loads(skill_path.read_text())["emg"]
    assert emg["source"] == "trials" and emg["calibration_recordings"] == ["calibration-000"]
    # a demonstration given as the calibration is refused, naming it
    assert cli(["learn", str(rec), "--calibration", str(rec / f"{demos[0].trial_id}.mcap"), "-o",
                str(tmp_path / "x.json")]) == 2
    assert "a demonstration, not a calibration recording" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--calibrate", "--label", "ordinary"], "drop --label and --obstacle"),
    (["--calibrate", "--emg", "none"], "use --emg sim"),
    (["--calibrate", "--reps", "0"], "--reps: need 1 to 10 contractions"),
    (["--calibrate", "--hold-s", "1.5"], "--hold-s: must be >= 2"),
    ([], "--label is required (or record an EMG calibration with --calibrate)"),
])
def test_bad_calibration_flags_are_refused(argv, message, tmp_path: Path, capsys) -> None:
    assert cli(["record", "-o", str(tmp_path / "c.mcap"), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "c.mcap").exists()


def test_a_calibration_label_is_no_demonstration_label(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match="record it with --calibrate"):
        RecordSettings(label=TrialLabel(kind="calibration"), out_dir=tmp_path)


def test_the_operator_is_prompted_at_each_phase_and_no_armband_is_refused(tmp_path: Path) -> None:
    from reflexd.daemon.cli.record import build_sim_calibration_plant
    from reflexd.daemon.recording.record import record_calibration

    plant = build_sim_calibration_plant(SHORT, seed=1)
    prompts: list[tuple[str, int, float]] = []
    result = record_calibration(plant.arm, plant.emg, SHORT, tmp_path / "c.mcap", clock_kind="lockstep",
                                on_phase=lambda *p: prompts.append(p))
    assert result.reason == "calibration recorded" and result.path == tmp_path / "c.mcap"
    assert prompts == [("rest", 0, 3.0), ("mvc", 1, 2.0), ("relax", 1, 2.0), ("mvc", 2, 2.0),
                       ("relax", 2, 1.0)]
    with pytest.raises(RecordError, match="a calibration records EMG: give an armband with --emg"):
        record_calibration(plant.arm, None, SHORT, tmp_path / "d.mcap", clock_kind="lockstep")
    assert not (tmp_path / "d.mcap").exists()
