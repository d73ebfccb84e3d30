"""``reflexd learn --update``: an update equals a batch learn on all the trials
(a new class, new demonstrations of known classes, both at once), the curve
and the provenance continue, and bad inputs are refused with the reason."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from reflexd.daemon.recording.learn import learn_from_trials
from reflexd.daemon.recording.update import update_from_trials
from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap
from reflexd.skills.generalize import generalize
from reflexd.skills.skillfile import dumps_skill, loads_skill

NEW_CLASS = "long/tall/left"
START, GOAL = np.array([0.04, 0.06, 0.0]), np.array([0.18, 0.04, 0.0])


@pytest.fixture(scope="module")
def trials():
    """Four trials per condition; the first three are the session's synthetic_trials."""
    from reflexd.sim_backend.demonstrator.trials import synthesize

    return synthesize(trials_per_condition=4, seed=7)


def _split(trials, *, new_class: bool, new_demos: bool):
    """(first learn, update): trials 0-2 of every condition are learned first,
    except the new class's (``new_class``); the update has those and, with
    ``new_demos``, trial 3 of every reactive condition."""
    first, later = [], []
    for t in trials:
        fourth = t.trial_id.endswith("-003")
        if fourth and (not new_demos or t.label.key == "ordinary"):
            continue
        (later if fourth or (new_class and t.label.key == NEW_CLASS) else first).append(t)
    return first, later


def _max_rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


def _situations(skill):
    """Tasks (start, goal, obstacle, strategy): the paper's scenario, a low
    right one, and one at the new class's demonstrated condition."""
    k = skill.class_names.index(NEW_CLASS)
    dist, height, strategy = skill.rules.centres[k]
    from reflexd.skills.frames import task_frame

    fr = task_frame(START, GOAL)
    p = fr.to_world(np.array([dist * fr.length, 0.0, 0.0]))
    return [(START, GOAL, np.array([0.10, 0.05, 0.04]), 0.9),
            (START, GOAL, np.array([0.11, 0.05, 0.02]), 0.1),
            (START, GOAL, np.array([p[0], p[1], height]), float(strategy))]


@pytest.mark.parametrize("new_class, new_demos", [(True, False), (False, True), (True, True)],
                         ids=["new-class", "new-demos", "both"])
def test_update_equals_batch(trials, new_class, new_demos):
    first, later = _split(trials, new_class=new_class, new_demos=new_demos)
    learned = loads_skill(dumps_skill(learn_from_trials(first)))  # as read from its file
    updated = update_from_trials(learned, later, sources=["rec/x.mcap"])
    cal = EmgCalibration.from_dict(learned.emg["calibration"])
    batch = learn_from_trials(first + later, calibration=cal)

    assert updated.class_names == batch.class_names
    assert len(updated.basis.groups) == len(batch.basis.groups)
    assert updated.ranks == batch.ranks
    assert _max_rel(updated.class_weights, batch.class_weights) < 1e-6
    np.testing.assert_allclose(updated.duration_ratio, batch.duration_ratio, rtol=1e-12)
    np.testing.assert_allclose(updated.rules.centres, batch.rules.centres, rtol=1e-12)
    assert updated.provenance["reaction_reach_m"] == batch.provenance["reaction_reach_m"]
    for task in _situations(batch):
        gu, gb = generalize(updated, *task), generalize(batch, *task)
        assert gu.x.shape == gb.x.shape
        assert float(np.abs(gu.x - gb.x).max()) < 5e-5  # 0.05 mm
        np.testing.assert_allclose(gu.stiffness, gb.stiffness, atol=1e-6)

    # the curve continues: the first learn's points, then this update's (= batch's)
    n0 = len(learned.curve)
    assert updated.curve[:n0] == learned.curve
    assert [p.update for p in updated.curve[n0:]] == [1] * len(batch.curve)
    assert [p.groups for p in updated.curve[n0:]] == [p.groups for p in batch.curve]
    np.testing.assert_allclose([p.path_rmse_m for p in updated.curve[n0:]],
                               [p.path_rmse_m for p in batch.curve], rtol=1e-9)

    entry = updated.provenance["updates"][-1]
    assert entry["recordings"] == ["rec/x.mcap"] and entry["calibration"] == "stored"
    assert entry["trials"] == [t.trial_id for t in later]
    assert entry["classes_added"] == ([NEW_CLASS] if new_class else [])
    assert bool(entry["classes_extended"]) == new_demos
    assert entry["groups_before"] == len(learned.basis.groups)
    assert entry["groups_after"] == len(updated.basis.groups)
    assert entry["time"].endswith("+00:00")
    back = loads_skill(dumps_skill(updated))  # the updated file is a valid skill file
    assert back.provenance["updates"] == updated.provenance["updates"]
    np.testing.assert_array_equal(back.class_weights, updated.class_weights)


def test_two_updates_equal_one_batch(trials):
    first, later = _split(trials, new_class=True, new_demos=True)
    half = len(later) // 2
    learned = learn_from_trials(first)
    twice = update_from_trials(update_from_trials(learned, later[:half]), later[half:])
    batch = learn_from_trials(first + later,
                              calibration=EmgCalibration.from_dict(learned.emg["calibration"]))
    assert _max_rel(twice.class_weights, batch.class_weights) < 1e-6
    assert [u["trials"] for u in twice.provenance["updates"]] == [
        [t.trial_id for t in later[:half]], [t.trial_id for t in later[half:]]]
    assert {p.update for p in twice.curve} == {0, 1, 2}


def test_a_given_calibration_is_used_and_stored(trials, learned_skill):
    new = [t for t in trials if t.trial_id.endswith("-003") and t.label.key != "ordinary"][:2]
    stored = EmgCalibration.from_dict(learned_skill.emg["calibration"])
    other = EmgCalibration(stored.rest, stored.mvc * 1.5)
    a = update_from_trials(learned_skill, new, calibration=other)
    b = update_from_trials(learned_skill, new)
    assert a.emg["calibration"] == other.to_dict()
    assert b.emg["calibration"] == learned_skill.emg["calibration"]
    assert a.provenance["updates"][-1]["calibration"] == "given"
    assert not np.array_equal(a.class_weights[:, :, 3], b.class_weights[:, :, 3])


# -- refusals -------------------------------------------------------------------------


def test_a_skill_without_learning_statistics_is_refused(learned_skill, trials):
    d = json.loads(dumps_skill(learned_skill))
    del d["learning_statistics"]
    old = loads_skill(json.dumps(d))
    with pytest.raises(ValueError, match="no learning statistics.*relearn in batch"):
        update_from_trials(old, trials[-2:])


def test_ordinary_trials_are_refused(learned_skill, trials):
    ordinary = [t for t in trials if t.label.key == "ordinary"][-1:]
    with pytest.raises(ValueError, match=r"ordinary trials cannot be added.*ordinary-003.*relearn in batch"):
        update_from_trials(learned_skill, ordinary + trials[-1:])


def test_a_reaction_outside_the_learned_window_is_refused(learned_skill, trials):
    t = next(t for t in trials if t.label.key == "short/low/left" and t.trial_id.endswith("-003"))
    o = t.obstacle
    # the obstacle recorded 5 cm further along than the reaction happened: the
    # reaction falls early on the obstacle-relative phase
    moved = dataclasses.replace(t, trial_id="shifted-003", obstacle=dataclasses.replace(
        o, p_board_m=np.array([o.p_board_m[0] + 0.05, o.p_board_m[1]])))
    with pytest.raises(ValueError, match=r"reaction window .* would change: shifted-003 would move "
                                         r"its start by -0\.\d+ \(-\d+ ms\).*relearn in batch"):
        update_from_trials(learned_skill, [moved])


def test_a_mismatched_emg_map_is_refused(learned_skill, trials):
    new = trials[-1:]
    with pytest.raises(ValueError, match="stiffness map .* is not the skill's"):
        update_from_trials(learned_skill, new, smap=StiffnessMap(x_max=4.0))
    update_from_trials(learned_skill, new, smap=StiffnessMap())  # the stored one: accepted
    no_map = dataclasses.replace(learned_skill, emg={k: v for k, v in learned_skill.emg.items()
                                                     if k != "map"})
    with pytest.raises(ValueError, match="emg section lacks map"):
        update_from_trials(no_map, new)
    bad_map = dataclasses.replace(learned_skill, emg=learned_skill.emg | {"map": {"x_max": "3"}})
    with pytest.raises(ValueError, match="emg section is malformed"):
        update_from_trials(bad_map, new)


def test_an_empty_update_is_refused(learned_skill):
    with pytest.raises(ValueError, match="nothing to update"):
        update_from_trials(learned_skill, [])


# -- the command line -----------------------------------------------------------------


def test_cli_learn_update(tmp_path, capsys, learned_skill, trials):
    from reflexd.daemon.cli.commands import main
    from reflexd.daemon.recording.trials import write_trial
    from reflexd.skills.skillfile import load_skill, save_skill

    skill = save_skill(learned_skill, tmp_path / "skill.json")
    rec = tmp_path / "rec"
    rec.mkdir()
    new = [t for t in trials if t.trial_id.endswith("-003") and t.label.key != "ordinary"][:2]
    for t in new:
        write_trial(rec / f"{t.trial_id}.mcap", t)
    out = tmp_path / "skill2.json"
    base = ["learn", str(rec), "--update", str(skill), "-o", str(out)]
    assert main(base + ["--max-groups", "5"]) == 2
    err = capsys.readouterr().err
    assert "--max-groups 5: the skill was learned with max_groups = 20" in err and not out.exists()
    assert main(base + ["--seed", "0"]) == 0  # the stored value: no conflict
    text = capsys.readouterr().out
    keys = ", ".join(sorted(t.label.key for t in new))
    assert f"classes extended: {keys}" in text and "update 1" in text
    updated = load_skill(out)
    assert updated.provenance["updates"][0]["recordings"] == [str(rec / f"{t.trial_id}.mcap")
                                                              for t in sorted(new, key=lambda t: t.trial_id)]
    ordinary = next(t for t in trials if t.label.key == "ordinary")
    write_trial(rec / "ordinary.mcap", ordinary)
    assert main(base) == 2
    assert "ordinary trials cannot be added" in capsys.readouterr().err


def test_cli_learn_update_keeps_or_recalibrates(tmp_path, capsys, learned_skill, trials):
    """An update keeps the skill's calibration; --recalibrate takes a new one
    (given, or among the recordings) and stores it; --calibration alone, and
    --recalibrate with no calibration anywhere, are refused."""
    from reflexd.daemon.cli.commands import main
    from reflexd.daemon.cli.record import record_sim_calibration
    from reflexd.daemon.recording.record import CalibrationProtocol
    from reflexd.daemon.recording.trials import write_trial
    from reflexd.skills.skillfile import load_skill, save_skill

    skill = save_skill(learned_skill, tmp_path / "skill.json")
    rec = tmp_path / "rec"
    rec.mkdir()
    for t in [t for t in trials if t.trial_id.endswith("-003") and t.label.key != "ordinary"][:2]:
        write_trial(rec / f"{t.trial_id}.mcap", t)
    out = tmp_path / "skill2.json"
    base = ["learn", str(rec), "--update", str(skill), "-o", str(out)]

    assert main(base + ["--recalibrate"]) == 2
    assert "--recalibrate: no calibration recording among the recordings" in capsys.readouterr().err
    calib = record_sim_calibration(tmp_path / "calib.mcap", seed=9, protocol=CalibrationProtocol(
        rest_s=3.0, reps=2, hold_s=2.0, pause_s=2.0, tail_s=1.0))
    assert main(base + ["--calibration", str(calib)]) == 2
    assert "add --recalibrate" in capsys.readouterr().err and not out.exists()

    assert main(base) == 0  # the stored calibration
    kept = load_skill(out)
    assert kept.emg["calibration"] == learned_skill.emg["calibration"]
    assert kept.provenance["updates"][-1]["calibration"] == "stored"

    assert main(base + ["--calibration", str(calib), "--recalibrate"]) == 0
    given = load_skill(out)
    assert given.emg["calibration"] != learned_skill.emg["calibration"]
    assert given.emg["source"] == "trials" and given.emg["calibration_recordings"] == ["calib"]
    assert given.provenance["updates"][-1]["calibration"] == "given"
    # the new calibration scales the new trials' stiffness: the stiffness weights differ
    assert not np.array_equal(given.class_weights[:, :, 3], kept.class_weights[:, :, 3])

    (rec / "calib.mcap").write_bytes(calib.read_bytes())  # now among the recordings
    capsys.readouterr()
    assert main(base) == 0
    assert "calibration recording(s) among the recordings are not used" in capsys.readouterr().out
    assert load_skill(out).emg["calibration"] == learned_skill.emg["calibration"]
    assert main(base + ["--recalibrate"]) == 0
    assert load_skill(out).emg["calibration"] == given.emg["calibration"]
