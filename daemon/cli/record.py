"""The ``reflexd record`` command: its arguments, the label and obstacle
parsers, and the simulated plant that ``--arm sim`` records from.

The recorder itself is :func:`reflexd.daemon.recording.record.record`; this module
builds what it is given (the arm and the armband, from the daemon's backend
tables or the simulated operator) from the command line.
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.daemon.cli.progress import progress, write
from reflexd.daemon.recording.record import (
    CalibrationProtocol,
    RecordError,
    RecordSettings,
    calibration_path,
    record,
    record_calibration,
)
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.drivers.types import Obstacle, TrialLabel

__all__ = ["SimPlant", "build_sim_calibration_plant", "build_sim_plant", "cmd_record", "parse_label",
           "parse_obstacle", "record_sim_calibration", "register"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- the simulated plant

@dataclass
class SimPlant:
    """The simulated arm (with its hand) and armband of a simulated session.

    Attributes:
        arm: the :class:`~reflexd.sim_backend.arm.SimArm` (its config holds the hand).
        emg: the :class:`~reflexd.sim_backend.emg.SimEmg`, or None.
        duration_s: length of the hand's script, s (a bound for the session's timeout).
        start_board_m, goal_board_m: the demonstrator's nominal task, m.
        meta: metadata describing the simulated operator.
    """

    arm: Arm
    emg: Emg | None
    duration_s: float
    start_board_m: tuple[float, float, float]
    goal_board_m: tuple[float, float, float]
    meta: dict[str, str]


def build_sim_plant(label: TrialLabel, trials: int, seed: int = 0, *,
                    obstacle: Obstacle | None = None, emg: bool = True,
                    rate_hz: float = 1000.0, hand_options: dict[str, Any] | None = None,
                    gripper: bool = False) -> SimPlant:
    """The simulated operator at the simulated arm: ``trials`` demonstrations of ``label``.

    The demonstrations are the simulated demonstrator's
    (:func:`~reflexd.sim_backend.demonstrator.trials.synthesize_condition` with
    ``seed``: demonstration k is trial k of that condition in
    ``synthesize(seed=seed)``), played by a
    :class:`~reflexd.sim_backend.demonstrator.hand.SimHand` (``hand_options`` are its
    keyword arguments) given to the arm's configuration; the board carries the
    obstacle. With ``emg``, a simulated armband whose activation is the
    demonstrator's over the hand's script (seeded with ``seed``). ``gripper``: the
    arm's gripper variant (for a simulated gripper on its tip).

    Raises:
        RecordError: the demonstrator cannot produce the condition (e.g. an
            obstacle too close to the start or goal, or out of reach).
    """
    from reflexd.sim_backend.arm import SimArm
    from reflexd.sim_backend.arm_config import SimArmConfig
    from reflexd.sim_backend.demonstrator import hand as sim_hand
    from reflexd.sim_backend.demonstrator.config import DemoConfig
    from reflexd.sim_backend.demonstrator.trials import synthesize_condition

    demo_cfg = DemoConfig(arm_rate_hz=rate_hz)
    try:
        motions = synthesize_condition(label, trials, seed, demo_cfg, obstacle)
    except ValueError as e:
        raise RecordError(f"the simulated demonstrator cannot perform {label.key!r}: {e}") from None
    hand = sim_hand.SimHand(motions, **(hand_options or {}))
    ob = motions[0].trial.obstacle
    obstacles = () if ob is None else ((float(ob.p_board_m[0]), float(ob.p_board_m[1]),
                                        float(ob.height_m)),)
    try:
        arm_cfg = SimArmConfig(rate_hz=rate_hz, obstacles_board_m=obstacles, hand=hand, seed=seed,
                               gripper=gripper)
    except ValueError as e:
        raise RecordError(f"cannot place the simulated arm: {e}") from None
    armband = None
    if emg:
        from reflexd.sim_backend.emg import SimEmg
        from reflexd.sim_backend.emg_config import SimEmgConfig

        times, values = hand.activation_profile()
        armband = SimEmg(SimEmgConfig(activation_times_s=tuple(times.tolist()),
                                      activation_values=tuple(values.tolist()), seed=seed))
    meta = {"simulated_hand": "true", "synthetic": "true", "seed": str(seed),
            "generator": "reflexd.sim_backend.demonstrator via reflexd.sim_backend.demonstrator.hand",
            "demonstrations": ",".join(m.trial.trial_id for m in motions), **hand.describe()}
    return SimPlant(SimArm(arm_cfg), armband, hand.duration_s, tuple(demo_cfg.start_board_m),
                    tuple(demo_cfg.goal_board_m), meta)


def build_sim_calibration_plant(protocol: CalibrationProtocol, seed: int = 0, *,
                                rate_hz: float = 1000.0) -> SimPlant:
    """The simulated operator calibrating: the simulated arm held still (no hand: the
    stylus rests where the arm starts) and a simulated armband whose activation is the
    operator's at rest, rising to full activation (1.0, the scale's MVC) after a
    reaction time in each prompted contraction
    (:func:`~reflexd.sim_backend.emg_config.calibration_activation`), seeded with ``seed``."""
    from reflexd.sim_backend.arm import SimArm
    from reflexd.sim_backend.arm_config import DEFAULT_START_BOARD_M, SimArmConfig
    from reflexd.sim_backend.emg import SimEmg
    from reflexd.sim_backend.emg_config import SimEmgConfig, calibration_activation

    holds = [(a, b) for phase, _, a, b in protocol.phases() if phase == "mvc"]
    times, values = calibration_activation(holds, protocol.duration_s + 1.0)
    armband = SimEmg(SimEmgConfig(activation_times_s=times, activation_values=values, seed=seed))
    arm_cfg = SimArmConfig(rate_hz=rate_hz, seed=seed)
    meta = {"simulated_operator": "true", "synthetic": "true", "seed": str(seed),
            "generator": "reflexd.sim_backend.emg_config.calibration_activation"}
    start = tuple(float(v) for v in DEFAULT_START_BOARD_M)
    return SimPlant(SimArm(arm_cfg), armband, protocol.duration_s, start, start, meta)


# ---------------------------------------------------------------- the command

def parse_label(text: str) -> TrialLabel:
    """``--label`` text to a :class:`TrialLabel`; RecordError naming the label if invalid."""
    try:
        return TrialLabel.parse(text)
    except ValueError as e:
        raise RecordError(f"--label {text!r}: {e} (e.g. 'ordinary' or "
                          "'distance=long,height=tall,direction=left')") from None


def parse_obstacle(text: str | None, unit: str, label: TrialLabel) -> Obstacle | None:
    """The session's obstacle: ``--obstacle X,Y,HEIGHT`` in ``unit``, else the standard one
    of a reactive label (the simulated demonstrator's positions, Table I), else None."""
    from reflexd.sim_backend.demonstrator.config import DemoConfig, obstacle_for

    if text is None:
        return obstacle_for(label)
    if label.kind == "ordinary":
        raise RecordError(f"--obstacle: the label {label.key!r} is ordinary (no obstacle); "
                          "give a reactive --label or drop --obstacle")
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        v = np.array([float(p) for p in parts])
    except ValueError:
        v = np.zeros(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise RecordError(f"--obstacle: expected X,Y,HEIGHT (3 finite numbers), got {text!r}")
    scale = {"cm": 0.01, "m": 1.0}.get(unit)
    if scale is None:
        raise RecordError(f"--unit must be cm or m, got {unit!r}")
    v = v * scale
    try:
        return Obstacle(v[:2], float(v[2]), DemoConfig().obstacle_size_m)
    except ValueError as e:
        raise RecordError(f"--obstacle {text!r}: {e}") from None


def cmd_record(args: argparse.Namespace) -> int:
    """``reflexd record`` (see :func:`register`)."""
    from reflexd.daemon.loop.backends import arm_runs_in_real_time, emg_backend

    if args.calibrate:
        return _cmd_calibrate(args)
    if args.label is None:
        raise RecordError("--label is required (or record an EMG calibration with --calibrate)")
    label = parse_label(args.label)
    obstacle = parse_obstacle(args.obstacle, args.unit, label)
    if args.trials < 1:
        raise RecordError(f"--trials: need at least 1 trial, got {args.trials}")
    if args.seed < 0:
        raise RecordError(f"--seed must be >= 0, got {args.seed}")
    clock = args.clock or ("realtime" if arm_runs_in_real_time(args.arm) else "lockstep")
    meta: dict[str, str] = {}
    start = goal = None
    timeout = args.timeout_s
    if args.arm == "sim":
        if args.emg not in ("sim", "none"):
            emg_backend(args.emg)  # an unknown name fails here with the valid ones
            raise RecordError(f"--emg {args.emg}: with --arm sim the EMG comes from the simulated "
                              "operator: use --emg sim or --emg none")
        plant = build_sim_plant(label, args.trials, args.seed, obstacle=obstacle,
                                emg=args.emg == "sim", gripper=args.gripper == "sim")
        arm, emg = plant.arm, plant.emg
        meta.update(plant.meta)
        start, goal = plant.start_board_m, plant.goal_board_m
        if timeout is None:
            timeout = plant.duration_s + 2.0
    else:
        arm, emg = _device_backends(args)
    settings = RecordSettings(label=label, out_dir=Path(args.out), trials=args.trials,
                              obstacle=obstacle, start_board_m=start, goal_board_m=goal,
                              synthetic=args.arm == "sim", meta=meta, clock=clock,
                              gravity_compensation=not args.zero_torque, timeout_s=timeout)
    if clock == "realtime":
        print(f"recording {args.trials} trial(s) of {label.key}: press button 1 to start "
              "a trial and again to end it (Ctrl-C to stop)")
    t0 = time.perf_counter()
    bar = progress(total=args.trials, desc=label.key, unit="trial")

    def on_trial(p: Path, t: Any) -> None:
        write(f"  {p} ({t.t_s[-1]:.2f} s, {t.emg_t_s.shape[0]} EMG samples)")
        bar.update(1)

    try:
        result = record(arm, emg, settings, gripper=_gripper(args, arm), on_trial=on_trial)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    extra = f", {result.ignored_presses} short press(es) ignored" if result.ignored_presses else ""
    print(f"{len(result.paths)} recording(s) of {label.key} in {settings.out_dir}/ "
          f"({result.reason}; {result.ticks} ticks in {wall:.1f} s{extra})")
    if result.reason == "timeout" and len(result.paths) < args.trials:
        raise RecordError(f"timed out after {settings.timeout_s:.1f} s with "
                          f"{len(result.paths)} of {args.trials} trial(s) recorded")
    return 0


def _prompt(phase: str, rep: int, duration_s: float) -> None:
    """The operator's prompt at the start of a calibration phase."""
    text = {"rest": f"RELAX your forearm completely, hold the stylus loosely ({duration_s:g} s)",
            "mvc": f"SQUEEZE AS HARD AS YOU CAN, now! (contraction {rep}, {duration_s:g} s)",
            "relax": f"relax ({duration_s:g} s)"}[phase]
    print(f"  >>> {text}", flush=True)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    """``reflexd record --calibrate``: record rest and maximal contractions, check them."""
    from reflexd.daemon.loop.backends import arm_runs_in_real_time, emg_backend
    from reflexd.daemon.recording.calibration import CalibrationError, calibration_from_trials

    if args.label is not None or args.obstacle is not None:
        raise RecordError("--calibrate records rest and maximal contractions: drop --label and --obstacle")
    if args.seed < 0:
        raise RecordError(f"--seed must be >= 0, got {args.seed}")
    protocol = CalibrationProtocol(rest_s=args.rest_s, reps=args.reps, hold_s=args.hold_s,
                                   pause_s=args.pause_s)
    clock = args.clock or ("realtime" if arm_runs_in_real_time(args.arm) else "lockstep")
    path = calibration_path(Path(args.out))
    if path.exists() and not args.overwrite:  # refused before the operator's 36 s, not after
        raise RecordError(f"{path}: a recording exists there; nothing was recorded: pass --overwrite "
                          "to replace it, or give another -o")
    meta: dict[str, str] = {}
    if args.arm == "sim":
        if args.emg != "sim":
            if args.emg != "none":
                emg_backend(args.emg)  # an unknown name fails here with the valid ones
            raise RecordError(f"--emg {args.emg}: with --arm sim the calibration's EMG comes from the "
                              "simulated operator: use --emg sim")
        plant = build_sim_calibration_plant(protocol, args.seed)
        arm, emg = plant.arm, plant.emg
        meta.update(plant.meta)
    else:
        arm, emg = _device_backends(args)
    realtime = clock == "realtime"
    print(f"EMG calibration: {protocol.describe()} ({protocol.duration_s:g} s)"
          + (": follow the prompts (Ctrl-C to stop)" if realtime else " by the simulated operator"))
    result = record_calibration(arm, emg, protocol, path, clock_kind=clock, meta=meta,
                                synthetic=args.arm == "sim", gravity_compensation=not args.zero_torque,
                                on_phase=_prompt if realtime else None)
    if result.path is None or result.trial is None:
        raise RecordError(f"calibration not recorded ({result.reason}): run it again")
    try:
        cal = calibration_from_trials([result.trial], [str(result.path)])
    except CalibrationError as e:
        raise RecordError(f"{e} (the recording is kept; record the calibration again)") from None
    print(f"{result.path} ({result.trial.t_s[-1]:.1f} s, {result.trial.emg_t_s.shape[0]} EMG samples)")
    print("| channel | rest | MVC | MVC / rest |")
    print("|---|---|---|---|")
    for c in range(cal.rest.shape[0]):
        print(f"| {c} | {cal.rest[c]:.2f} | {cal.mvc[c]:.2f} | {cal.mvc[c] / cal.rest[c]:.1f} |")
    print(f"use it: reflexd learn DEMOS... --calibration {result.path} -o skill.json")
    return 0


def record_sim_calibration(path: Path, seed: int = 0,
                           protocol: CalibrationProtocol | None = None) -> Path:
    """Record the simulated operator's calibration (default protocol, lockstep) at ``path``.

    Raises:
        RecordError: the session did not complete.
        OSError: the recording cannot be written.
    """
    protocol = protocol or CalibrationProtocol()
    plant = build_sim_calibration_plant(protocol, seed)
    result = record_calibration(plant.arm, plant.emg, protocol, path, clock_kind="lockstep",
                                meta=plant.meta, synthetic=True)
    if result.path is None:
        raise RecordError(f"the simulated calibration did not complete ({result.reason})")
    return result.path


def _gripper(args: argparse.Namespace, arm: Arm) -> Any:
    """The gripper ``--gripper`` names (its readings go with the trials), built from the
    ``[gripper]`` section of ``--config`` with ``--gripper-port``; None for ``none``."""
    if args.gripper in (None, "none"):
        return None
    from reflexd.daemon.config.root import Config, load_config
    from reflexd.daemon.loop.gripper_setup import build_gripper

    cfg = load_config(args.config) if args.config else Config()
    over: dict[str, Any] = {"gripper.backend": args.gripper, "run.arm": args.arm}
    if args.gripper_port:
        over["gripper.port"] = args.gripper_port
    return build_gripper(cfg.with_overrides(**over), arm)


def _device_backends(args: argparse.Namespace) -> tuple[Arm, Emg | None]:
    """The arm and armband ``--arm`` / ``--emg`` name, built from the ``[touch]``
    and ``[myo]`` sections of ``--config`` (or their defaults); not opened."""
    from reflexd.daemon.config.root import Config, load_config
    from reflexd.daemon.loop.backends import arm_backend, emg_backend

    cfg = load_config(args.config) if args.config else Config()
    # the section each device backend is configured from, by backend name
    # (a backend not listed takes no configuration)
    arm_configs = {"touch": lambda: cfg.touch.touch_config()}
    emg_configs = {"myo": lambda: cfg.myo.myo_config()}
    arm_cls = arm_backend(args.arm)
    arm = arm_cls(arm_configs[args.arm]()) if args.arm in arm_configs else arm_cls()
    emg = None
    if args.emg != "none":
        emg_cls = emg_backend(args.emg)
        emg = emg_cls(emg_configs[args.emg]()) if args.emg in emg_configs else emg_cls()
    return arm, emg


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``record`` subcommand to ``subparsers`` (of :func:`argparse.ArgumentParser.add_subparsers`).

    Errors in the arguments are raised as :class:`RecordError` (a ValueError)
    with a plain message, for the CLI to print.
    """
    s = subparsers.add_parser(
        "record", help="record demonstrations from a passive arm (button 1 starts and ends a trial)",
        description="Record demonstrations, one recording per trial. The arm is held passive "
                    "(gravity compensation); stylus button 1 starts a trial and ends it. "
                    "With --arm sim the simulated operator demonstrates on the simulated arm.")
    from reflexd.daemon.loop.backends import backend_names

    s.add_argument("--arm", default="sim", help=f"arm backend: {backend_names('arm')} (default sim)")
    s.add_argument("--config", help="TOML configuration: the device sections [touch] and [myo]")
    s.add_argument("--emg", default="sim",
                   help=f"EMG backend: {backend_names('emg')}, or none (default sim)")
    s.add_argument("--label",
                   help="condition: 'ordinary' or e.g. 'distance=long,height=tall,direction=left' "
                        "(required unless --calibrate)")
    s.add_argument("--trials", type=int, default=5,
                   help="trials to record (with --arm sim: demonstrations to play; default 5)")
    s.add_argument("--seed", type=int, default=0, help="seed of the simulated operator (default 0)")
    s.add_argument("--obstacle", help="X,Y,HEIGHT of the obstacle (default: the condition's standard one)")
    s.add_argument("--unit", choices=("m", "cm"), default="m", help="unit of --obstacle (default m)")
    s.add_argument("-o", "--out", required=True,
                   help="output folder; with --calibrate a file (*.mcap) or a folder "
                        "(calibration-NNN.mcap in it)")
    s.add_argument("--clock", choices=("lockstep", "realtime"),
                   help="loop clock (default lockstep with --arm sim, realtime otherwise)")
    s.add_argument("--zero-torque", action="store_true",
                   help="command zero torque instead of gravity compensation")
    s.add_argument("--gripper", choices=("none", "sim", "dynamixel"), default=None,
                   help="record the gripper's state with the trials (sim: a simulated gripper on the "
                        "simulated arm; dynamixel: [gripper] of --config, or --gripper-port)")
    s.add_argument("--gripper-port", help="the Dynamixel gripper's serial port")
    s.add_argument("--overwrite", action="store_true",
                   help="with --calibrate -o FILE.mcap: replace FILE (default: refuse before recording); "
                        "trials in a folder never replace a file: their numbers continue after the "
                        "condition's recordings there")
    s.add_argument("--timeout-s", type=float, default=None,
                   help="end the session after this long, s (default: none; with --arm sim the "
                        "simulated operator's script length)")
    c = s.add_argument_group("EMG calibration (--calibrate)")
    c.add_argument("--calibrate", action="store_true",
                   help="record an EMG calibration instead of demonstrations: rest, then maximal "
                        "contractions, prompted on the terminal (--arm sim: the simulated operator)")
    d = CalibrationProtocol()
    c.add_argument("--rest-s", type=float, default=d.rest_s,
                   help=f"relaxed baseline, s (default {d.rest_s:g})")
    c.add_argument("--reps", type=int, default=d.reps, help=f"maximal contractions (default {d.reps})")
    c.add_argument("--hold-s", type=float, default=d.hold_s,
                   help=f"length of each contraction, s (default {d.hold_s:g})")
    c.add_argument("--pause-s", type=float, default=d.pause_s,
                   help=f"relaxation between contractions, s (default {d.pause_s:g})")
    s.set_defaults(func=cmd_record)
    return s
