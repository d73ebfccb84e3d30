"""``reflexd record``: trials cut at the stylus button, the simulated operator on the
simulated arm through the Arm/Emg interfaces, recordings that learning accepts."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pytest

from reflexd.daemon.cli.record import build_sim_plant, parse_label, register
from reflexd.daemon.recording.record import RecordError, RecordSettings, TrialSegmenter, record
from reflexd.daemon.recording.trials import read_trial, read_trials
from reflexd.drivers.arm import Arm
from reflexd.drivers.touch.model import TouchModel
from reflexd.drivers.types import ArmState, TimeBase, TrialLabel
from reflexd.sim_backend.demonstrator.config import DemoConfig, obstacle_for
from reflexd.sim_backend.demonstrator.trials import synthesize, synthesize_condition

LABEL = "distance=short,height=tall,direction=left"
SEED = 4
LIFT_M = 0.004  # the hand's default lift (sim_hand.HAND_LIFT_M)


def cli(argv: list[str]) -> int:
    """Run ``reflexd record ...`` through :func:`register` on a fresh parser."""
    p = argparse.ArgumentParser(prog="reflexd")
    register(p.add_subparsers(dest="command", required=True))
    args = p.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    assert cli(["record", "--arm", "sim", "--emg", "sim", "--label", LABEL, "--trials", "2",
                "--seed", str(SEED), "--out", str(out)]) == 0
    return out


# -- the simulated session ----------------------------------------------------------

def test_two_trials_are_written_with_label_obstacle_and_rates(session: Path) -> None:
    files = sorted(session.glob("*.mcap"))
    assert [f.name for f in files] == ["short-tall-left-000.mcap", "short-tall-left-001.mcap"]
    label = TrialLabel.parse(LABEL)
    ob = obstacle_for(label)
    for f in files:
        t = read_trial(f)
        assert t.label == label
        assert t.obstacle is not None
        np.testing.assert_allclose(t.obstacle.p_board_m, ob.p_board_m)
        assert t.obstacle.height_m == pytest.approx(ob.height_m)
        assert t.synthetic and t.meta["simulated_hand"] == "true" and t.meta["arm"] == "arm/sim"
        np.testing.assert_allclose(t.start_board_m, DemoConfig().start_board_m)
        np.testing.assert_allclose(t.goal_board_m, DemoConfig().goal_board_m)
        assert np.median(np.diff(t.t_s)) == pytest.approx(1e-3, rel=1e-6)
        assert t.t_s[-1] > 2.0  # a whole demonstration, not a fragment
        emg_rate = (t.emg_t_s.shape[0] - 1) / (t.emg_t_s[-1] - t.emg_t_s[0])
        assert emg_rate == pytest.approx(200.0, rel=0.01)
        assert t.emg_t_s[0] >= 0 and t.emg_t_s[-1] <= t.t_s[-1] + 1e-9
        assert t.emg_t_s[-1] > t.t_s[-1] - 0.02  # the EMG covers the trial to its end
        # the trial starts and ends with the presses of button 1
        assert t.buttons[0] & 1 and t.buttons[-1] & 1 and not np.all(t.buttons & 1)


def test_recorded_path_follows_the_demonstrator(session: Path) -> None:
    """The tool follows the demonstrator's path (plus the hand's lift) within 1 mm,
    sample for sample: the trials are the same demonstrations as synthesize()'s."""
    label = TrialLabel.parse(LABEL)
    ref = [t for t in synthesize(trials_per_condition=2, seed=SEED) if t.label.key == label.key]
    rec = read_trials(session)
    assert len(rec) == len(ref) == 2
    worst = 0.0
    for r, d in zip(rec, ref, strict=True):
        assert r.t_s.shape == d.t_s.shape
        np.testing.assert_array_equal(r.buttons, d.buttons)
        err = np.linalg.norm(r.p_board_tool_m - d.p_board_tool_m - [0.0, 0.0, LIFT_M], axis=1)
        worst = max(worst, float(err.max()))
        raw = np.linalg.norm(r.p_board_tool_m - d.p_board_tool_m, axis=1)
        assert raw.max() < LIFT_M + 1e-3
        # the reaction really happened on the arm: 3.5 cm to the left of the straight line
        assert np.ptp(r.p_board_tool_m[:, 1]) > 0.03
    assert worst < 1e-3, f"following error {worst * 1e3:.3f} mm"
    print(f"largest following error: {worst * 1e3:.3f} mm")


def test_emg_comes_from_the_same_simulated_person(session: Path) -> None:
    """The recorded EMG envelope follows the demonstrator's activation of the same trials."""
    label = TrialLabel.parse(LABEL)
    motions = synthesize_condition(label, 2, SEED)
    offsets = np.array(DemoConfig().emg_offsets_counts, dtype=float)
    for r, m in zip(read_trials(session), motions, strict=True):
        env = np.abs(r.emg.astype(float) - offsets).mean(axis=1)
        env = np.convolve(env, np.ones(20) / 20, mode="same")  # 0.1 s
        act = np.interp(r.emg_t_s, m.trial.t_s, m.activation)
        core = slice(20, -20)
        assert np.corrcoef(env[core], act[core])[0, 1] > 0.8


def test_learning_accepts_the_recordings(tmp_path: Path, session: Path) -> None:
    from reflexd.daemon.recording.learn import learn_from_trials, trial_to_demo
    from reflexd.skills.emg import estimate_calibration
    from reflexd.skills.emg_calibration import StiffnessMap
    from reflexd.skills.skill import LearnConfig

    for label in ("ordinary", "distance=long,height=low,direction=right"):
        assert cli(["record", "--label", label, "--trials", "2" if label == "ordinary" else "1",
                    "--seed", "1", "--out", str(tmp_path)]) == 0
    trials = read_trials(tmp_path) + read_trials(session)
    assert sorted({t.label.key for t in trials}) == ["long/low/right", "ordinary", "short/tall/left"]
    cal = estimate_calibration([t.emg for t in trials], 200.0)
    for t in trials:
        d = trial_to_demo(t, cal, StiffnessMap())
        assert d.t_s[-1] > 1.5 and np.all(np.isfinite(d.stiffness))
    skill = learn_from_trials(trials, LearnConfig(max_groups=3))
    assert skill.class_names and skill.provenance["synthetic"] is True
    rep = skill.ordinary.rollout()
    assert np.linalg.norm(rep.x[-1] - skill.ordinary.goal) < 2e-3


# -- the recorder sees only the interfaces -----------------------------------------

def test_the_recorder_never_touches_the_hand(tmp_path: Path, monkeypatch) -> None:
    """Every access to the hand during record() comes from the simulated arm (or the
    hand itself): the recorder learns of it only through arm.read()."""
    from reflexd.sim_backend.demonstrator import hand as sim_hand

    accesses: list[str] = []

    class SpyHand(sim_hand.SimHand):
        def __getattribute__(self, name: str):
            accesses.append(f"{sys._getframe(1).f_code.co_filename}:{name}")
            return object.__getattribute__(self, name)

    monkeypatch.setattr(sim_hand, "SimHand", SpyHand)
    plant = build_sim_plant(TrialLabel(), 1, seed=2, emg=True,
                            hand_options=dict(lead_in_s=0.1, tail_s=0.3))
    hand = plant.arm.config.hand
    assert isinstance(hand, SpyHand)
    accesses.clear()
    settings = RecordSettings(label=TrialLabel(), out_dir=tmp_path, trials=1, clock="lockstep",
                              synthetic=True, timeout_s=plant.duration_s + 1)
    result = record(plant.arm, plant.emg, settings)
    assert len(result.paths) == 1
    callers = {a.rsplit(":", 1)[0] for a in accesses}
    assert callers, "the arm never consulted the hand (the spy would prove nothing)"
    allowed = {sim_hand.__file__, sys.modules["reflexd.sim_backend.arm"].__file__}
    assert callers <= allowed, sorted(callers - allowed)
    assert any(a.endswith(":force_board_n") for a in accesses)
    assert any(a.endswith(":buttons") for a in accesses)


def test_the_sim_arm_reports_the_hands_buttons_and_refuses_a_non_hand() -> None:
    from reflexd.sim_backend.arm import SimArm
    from reflexd.sim_backend.arm_config import SimArmConfig
    from reflexd.sim_backend.demonstrator.hand import SimHand

    motions = synthesize_condition(TrialLabel(), 1, 0)
    hand = SimHand(motions, lead_in_s=0.01)
    with SimArm(SimArmConfig(hand=hand)) as arm:
        np.testing.assert_allclose(arm.read().p_board_tool_m, hand.start_board_m, atol=1e-9)
        seen = []
        for _ in range(120):
            s = arm.read()
            seen.append(s.buttons)
            arm.write(np.clip(arm.model.gravity(s.q_rad), -arm.limits.tau_max_nm,
                              arm.limits.tau_max_nm))
    seen = np.array(seen)
    assert not seen[:10].any() and seen[10:60].all() and not seen[60:].any()
    with pytest.raises(ValueError, match="SimArmConfig.hand"):
        SimArmConfig(hand="a hand")  # type: ignore[arg-type]


# -- trial cutting, with a scripted arm ------------------------------------------------

class ScriptedArm(Arm):
    """An arm whose buttons follow a script and whose tool drifts along x (no physics)."""

    backend = "scripted"
    time_base = TimeBase.SIMULATED

    def __init__(self, buttons: np.ndarray) -> None:
        super().__init__()
        self._buttons = np.asarray(buttons)
        self._model = TouchModel()
        self._q0 = self._model.ik(np.array([0.05, 0.05, 0.01]))
        self.commands: list[np.ndarray] = []
        self.k = 0

    @property
    def limits(self):
        return self._model.limits

    @property
    def model(self):
        return self._model

    @property
    def period_s(self) -> float:
        return 1e-3

    def _open(self) -> None:
        self.k = 0

    def _close(self) -> None:
        pass

    def _read(self) -> ArmState:
        k = min(self.k, len(self._buttons) - 1)
        q = self._q0 + np.array([1e-4 * k, 0.0, 0.0])
        return ArmState(stamp_ns=self.k * 1_000_000, q_rad=q, qd_rad_s=np.zeros(3),
                        gimbal_rad=np.zeros(3), buttons=int(self._buttons[k]),
                        p_board_tool_m=self._model.fk(q))

    def _write(self, tau_nm: np.ndarray) -> None:
        self.commands.append(np.array(tau_nm))
        self.k += 1


def press(b: np.ndarray, at: int, n: int) -> None:
    b[at:at + n] = 1


def test_short_presses_are_ignored_and_trials_span_the_presses(tmp_path: Path) -> None:
    b = np.zeros(1500, dtype=int)
    press(b, 50, 10)     # a 10 ms brush: ignored, starts nothing
    press(b, 100, 50)    # start
    press(b, 400, 15)    # 15 ms inside the trial: ignored, does not end it
    press(b, 700, 30)    # end: the trial is samples 100 .. 729
    press(b, 1000, 20)   # exactly 20 ms: counts (start of a second, unfinished trial)
    arm = ScriptedArm(b)
    settings = RecordSettings(label=TrialLabel(), out_dir=tmp_path, trials=None, clock="lockstep",
                              timeout_s=1.4, emg_grace_s=0.0)
    result = record(arm, None, settings)
    assert result.reason == "timeout" and result.ignored_presses == 2 and result.incomplete
    assert [p.name for p in result.paths] == ["ordinary-000.mcap"]
    t = read_trial(result.paths[0])
    assert t.t_s.shape == (630,) and t.t_s[-1] == pytest.approx(0.629)
    assert t.t0_ns == 100 * 1_000_000
    np.testing.assert_array_equal(t.buttons, b[100:730])
    assert t.emg.shape == (0, 8) and not t.synthetic
    np.testing.assert_allclose(t.start_board_m, t.p_board_tool_m[0])  # from the samples
    np.testing.assert_allclose(t.goal_board_m, t.p_board_tool_m[-1])
    # passive: gravity compensation, from the arm's model, every tick
    q = arm._q0
    np.testing.assert_allclose(arm.commands[0], TouchModel().gravity(q), rtol=1e-12)
    # numbering continues after the files already there
    arm2 = ScriptedArm(b)
    result2 = record(arm2, None, RecordSettings(label=TrialLabel(), out_dir=tmp_path, trials=1,
                                                clock="lockstep", gravity_compensation=False))
    assert [p.name for p in result2.paths] == ["ordinary-001.mcap"]
    assert not np.any(np.array(arm2.commands))


def test_segmenter_events() -> None:
    seg = TrialSegmenter(min_press_ns=20)
    events = [seg.update(t, b) for t, b in enumerate([0, 1, 1, 0] + [1] * 25 + [0] * 5
                                                      + [1] * 20 + [0, 0])]
    got = [(i, e) for i, e in enumerate(events) if e]
    assert got == [(1, "arm"), (3, "cancel"), (4, "arm"), (24, "start"), (54, "end")]
    assert seg.ignored_presses == 1 and seg.state == "idle"


# -- errors ------------------------------------------------------------------------------

def test_a_bad_label_is_refused_naming_it(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match=r"--label 'distance=far,height=tall,direction=left'.*'far'"):
        cli(["record", "--label", "distance=far,height=tall,direction=left", "--out", str(tmp_path)])
    with pytest.raises(RecordError, match="heigth"):
        parse_label("distance=long,heigth=tall,direction=left")
    with pytest.raises(RecordError, match="--obstacle"):
        cli(["record", "--label", "ordinary", "--obstacle", "10,5,4", "--unit", "cm",
             "--out", str(tmp_path)])
    with pytest.raises(RecordError, match="--obstacle: expected X,Y,HEIGHT"):
        cli(["record", "--label", LABEL, "--obstacle", "10,5", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown arm backend 'touhc'; valid: sim"):
        cli(["record", "--arm", "touhc", "--emg", "none", "--label", LABEL, "--out", str(tmp_path)])
    assert not list(tmp_path.glob("*.mcap"))


def test_a_custom_obstacle_in_cm_reaches_the_recording(tmp_path: Path) -> None:
    assert cli(["record", "--label", "distance=long,height=low,direction=forward", "--obstacle",
                "12,6.5,3", "--unit", "cm", "--trials", "1", "--emg", "none",
                "--out", str(tmp_path)]) == 0
    t = read_trial(tmp_path / "long-low-forward-000.mcap")
    np.testing.assert_allclose(t.obstacle.p_board_m, [0.12, 0.065])
    assert t.obstacle.height_m == pytest.approx(0.03)
    assert t.emg.shape[0] == 0 and t.meta["emg"] == "none"
    # the hand went over the 3 cm box (forward), above it by the demonstrator's margin
    near = np.linalg.norm(t.p_board_tool_m[:, :2] - [0.12, 0.065], axis=1) < 0.005
    assert near.any() and t.p_board_tool_m[near, 2].min() > 0.03 + 0.01
