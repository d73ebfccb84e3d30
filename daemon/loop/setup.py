"""What a run is built from, read off the configuration: the arm and EMG
backends, the EMG stiffness filter of a skill, the supervisor's settings and
the clock.

Each function builds one part with no I/O, so a test can check that a
configuration key reaches the part it configures; the
:class:`~reflexd.daemon.loop.runner.Runner` composes them.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from reflexd.daemon.config.root import Config
from reflexd.daemon.config.sections import RunConfig, SupervisorSection
from reflexd.daemon.config.values import AUTO_CPU, NO_EMG, ClockKind
from reflexd.daemon.loop.backends import arm_backend, emg_backend
from reflexd.daemon.loop.clock import Clock, LockstepClock, RealtimeClock
from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.drivers.arm import Arm
from reflexd.drivers.emg import Emg
from reflexd.skills.emg import EmgStiffnessFilter
from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap
from reflexd.skills.skill import Skill

__all__ = ["build_arm", "build_emg", "emg_filter_for", "hold_gravity", "make_clock", "other_cpus",
           "supervisor_settings", "wait_fresh"]


def _sim_arm_config(cfg: Config, first_point_m: np.ndarray, obstacle_m: np.ndarray | None) -> Any:
    """The simulated arm's configuration: it starts at the task's first reference
    point (its joint angles by inverse kinematics) and its board carries the
    task's obstacle unless ``[sim] obstacles_m`` places others."""
    from reflexd.drivers.touch.model import TouchModel

    obstacles = cfg.sim.obstacles_m or (() if obstacle_m is None else (tuple(obstacle_m),))
    q0 = tuple(TouchModel().ik(np.asarray(first_point_m, dtype=float)))
    # a gripper on the tip: the arm's gripper variant, whose jaw mass the model knows
    return dataclasses.replace(cfg.sim.arm_config(cfg.run.rate_hz, q0_rad=q0, gripper=cfg.gripper.enabled),
                               obstacles_board_m=obstacles)


def _touch_arm_config(cfg: Config, first_point_m: np.ndarray, obstacle_m: np.ndarray | None) -> Any:
    """The Touch's configuration: ``[touch]`` at the run's rate (with a gripper, the
    model includes its mass)."""
    return cfg.touch.build(rate_hz=cfg.run.rate_hz, gripper=cfg.gripper.enabled)


#: the configuration each arm backend is constructed with, by backend name, from
#: (config, first reference point, obstacle); a backend not listed takes none
_ARM_CONFIGS: dict[str, Callable[[Config, np.ndarray, np.ndarray | None], Any]] = {
    "sim": _sim_arm_config,
    "touch": _touch_arm_config,
}


def build_arm(cfg: Config, first_point_m: np.ndarray, obstacle_m: np.ndarray | None) -> Arm:
    """The arm that ``run.arm`` names, constructed (not opened).

    The simulated arm starts at the task's first reference point (its joint
    angles by inverse kinematics) and its board carries the task's obstacle
    unless ``[sim] obstacles_m`` places others; with a gripper (``gripper.backend``
    not ``"none"``) it simulates its gripper variant (``touch_gripper.urdf``, in the
    model too). The Touch is built from ``[touch]`` (its model with the gripper's
    mass when a gripper is configured).

    Raises:
        ValueError: an unknown backend name; BackendUnavailable: its library is missing.
    """
    cls = arm_backend(cfg.run.arm)
    make_config = _ARM_CONFIGS.get(cfg.run.arm)
    return cls() if make_config is None else cls(make_config(cfg, first_point_m, obstacle_m))


def emg_filter_for(skill: Skill, skill_path: Path) -> tuple[EmgStiffnessFilter, StiffnessMap]:
    """The online EMG → stiffness filter of a skill (its calibration and map).

    Raises:
        ValueError: the skill has no EMG calibration (learned without EMG).
    """
    smap = StiffnessMap.from_dict(skill.emg["map"]) if skill.emg.get("map") else StiffnessMap()
    if not skill.emg.get("calibration"):
        raise ValueError(f"{skill_path}: emg.calibration: missing; learn the skill "
                         "from recordings with EMG or run with --emg none")
    return EmgStiffnessFilter(EmgCalibration.from_dict(skill.emg["calibration"]), smap), smap


def _sim_emg_config(cfg: Config, activation: float | tuple[np.ndarray, np.ndarray] | None) -> Any:
    """The simulated armband's configuration: a constant activation (0.06 when
    None) or a profile ``(times_s, values)``."""
    from reflexd.sim_backend.emg_config import SimEmgConfig

    if isinstance(activation, tuple):
        return SimEmgConfig(activation_times_s=tuple(map(float, activation[0])),
                            activation_values=tuple(map(float, activation[1])))
    return SimEmgConfig(activation_level=0.06 if activation is None else activation)


def _myo_emg_config(cfg: Config, activation: float | tuple[np.ndarray, np.ndarray] | None) -> Any:
    """The MYO's configuration: ``[myo]`` (a real armband's activity is the wearer's)."""
    return cfg.myo.myo_config()


#: the configuration each EMG backend is constructed with, by backend name, from
#: (config, simulated activation); a backend not listed takes none
_EMG_CONFIGS: dict[str, Callable[[Config, float | tuple[np.ndarray, np.ndarray] | None], Any]] = {
    "sim": _sim_emg_config,
    "myo": _myo_emg_config,
}


def build_emg(cfg: Config, activation: float | tuple[np.ndarray, np.ndarray] | None) -> Emg | None:
    """The EMG backend ``run.emg`` names, constructed (not opened), or None for ``"none"``.

    ``activation`` sets the simulated armband's muscle activity: a constant or
    a profile ``(times_s, values)`` over the run (sim backend only). The
    ``myo`` backend is built from ``[myo]``.

    Raises:
        ValueError: an unknown backend name; BackendUnavailable: its library is missing.
    """
    name = cfg.run.emg
    if name == NO_EMG:
        return None
    cls = emg_backend(name)
    make_config = _EMG_CONFIGS.get(name)
    return cls() if make_config is None else cls(make_config(cfg, activation))


def supervisor_settings(sc: SupervisorSection) -> SupervisorConfig:
    """The supervisor's settings from the ``[supervisor]`` section (the supervisor's
    own defaults for what the section has no key for).

    Raises:
        ValueError: a value the supervisor refuses (``stop_ramp_s = 0``), naming the field.
    """
    return SupervisorConfig(**sc.values())


def make_clock(run: RunConfig, arm: Arm | None = None) -> Clock:
    """The loop's clock: the wall clock paced as ``run.pacing`` says, the arm's
    servo loop (``run.clock = "device"``), or lockstep from 0.

    Raises:
        ValueError: ``device`` with an arm that has no servo clock.
    """
    if run.clock == ClockKind.REALTIME:
        return RealtimeClock(run.pacing.value, int(round(run.spin_margin_us * 1e3)))
    if run.clock == ClockKind.DEVICE:
        servo_clock = None if arm is None else arm.servo_clock()
        if servo_clock is None:
            raise ValueError(f'run.clock: "device" needs an arm with a servo loop of its own '
                             f'(touch), got run.arm = "{run.arm}"')
        return servo_clock
    return LockstepClock(0)


def loop_cpu(setting: int | str | None) -> int | None:
    """The CPU ``run.realtime_cpu`` pins the loop to: the number as it is, for
    ``"auto"`` the highest-numbered CPU this process may use when it may use two
    or more (None with one: there is nothing to keep apart), None for None."""
    if setting != AUTO_CPU:
        return None if setting is None else int(setting)
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = os.sched_getaffinity(0)
    return max(cpus) if len(cpus) > 1 else None


def other_cpus(cpu: int | None) -> set[int] | None:
    """The CPUs this process may use except ``cpu``, for the log writer of a
    loop pinned to ``cpu`` (None: no pinning, or nothing left)."""
    if cpu is None or not hasattr(os, "sched_getaffinity"):
        return None
    others = os.sched_getaffinity(0) - {cpu}
    return others or None


def hold_gravity(arm: Arm, tau_max_nm: np.ndarray) -> None:
    """Command the gravity torque of the arm's current pose, clipped to ``±tau_max_nm``.

    A device arm applies it until the next command, or until its command
    expires (the Touch's servo tick applies zero torque to a command older than
    ``touch.command_timeout_ms``): a caller that holds the arm across a longer
    set-up repeats the call (:func:`wait_fresh` does)."""
    s = arm.read()
    arm.write(np.clip(arm.model.gravity(s.q_rad), -tau_max_nm, tau_max_nm))


def wait_fresh(arm: Arm, clock: Clock, max_age_ns: int, timeout_s: float = 1.0,
               hold_nm: np.ndarray | None = None) -> None:
    """Wait (polling, up to ``timeout_s``) until the arm's latest state is younger
    than half of ``max_age_ns`` on ``clock``: a device arm whose servo thread was
    held off by the setup starts the loop on a fresh sample. With ``hold_nm``
    (the torque bound) the arm is held against gravity (:func:`hold_gravity`)
    on every poll, and once more at the end, so no command expires while the
    loop is not yet running. Blocks the caller."""
    deadline = time.monotonic() + timeout_s
    while True:
        if hold_nm is not None:
            hold_gravity(arm, hold_nm)
        if arm.read().stamp_ns >= clock.now_ns() - max_age_ns // 2 or time.monotonic() >= deadline:
            return
        time.sleep(0.0005)
