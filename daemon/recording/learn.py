"""From recorded trials to a learned skill: cut each trial to its movement,
turn its EMG into a stiffness profile, hand the arrays to :mod:`reflexd.skills`.

* **Movement cut.** A trial is recorded with rest before and after (the stylus
  press that starts and ends it). The movement runs from the first to the last
  sample whose speed (central differences of a 40 ms moving average) exceeds
  ``onset_speed_frac`` (2 %) of the trial's peak speed and 5 mm/s (the
  speed noise of a still hand on a 0.02 mm encoder after the 40 ms average). At 2 % of peak speed a
  minimum-jerk reach has covered under 0.5 % of its length, so the DMP, which
  starts and ends at rest, loses nothing measurable.
* **Stiffness.** The EMG calibration (rest and MVC levels per channel) is the
  one given, else the calibration recordings' among the trials, else (with a
  warning) estimated from all demonstrations' EMG together
  (:func:`~reflexd.daemon.recording.calibration.choose_calibration`). Each trial's
  stiffness factor X^sf is the zero-phase offline pipeline of
  :mod:`reflexd.skills.emg`, interpolated onto the arm's sample times.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from reflexd.daemon.recording.calibration import choose_calibration, is_calibration
from reflexd.drivers.types import EMG_RATE_HZ, Trial
from reflexd.skills.emg import stiffness_offline
from reflexd.skills.emg_calibration import EmgCalibration, StiffnessMap
from reflexd.skills.skill import DEFAULT_STRATEGY_MAP, Demo, LearnConfig, Skill, learn_skill

__all__ = ["movement_span", "trial_to_demo", "learn_from_trials"]

log = logging.getLogger(__name__)


def movement_span(t_s: np.ndarray, p: np.ndarray, onset_speed_frac: float = 0.02,
                  min_speed_m_s: float = 0.005) -> tuple[int, int]:
    """Indices (first, last) of the movement in a trial (module docstring)."""
    dt = float(np.median(np.diff(t_s)))
    w = max(1, int(round(0.040 / dt)))
    kernel = np.ones(w) / w
    ps = np.column_stack([np.convolve(p[:, i], kernel, mode="same") for i in range(p.shape[1])])
    speed = np.linalg.norm(np.gradient(ps, dt, axis=0), axis=1)
    speed[: w] = 0.0  # the moving average's edges are not motion
    speed[-w:] = 0.0
    thr = max(onset_speed_frac * speed.max(), min_speed_m_s)
    idx = np.nonzero(speed > thr)[0]
    if idx.size < 10:
        raise ValueError("no movement found in the trial (speed never rises above 2 % of its peak)")
    return int(idx[0]), int(idx[-1])


def trial_to_demo(trial: Trial, calibration: EmgCalibration, smap: StiffnessMap,
                  strategy_map: dict[str, float] | None = None) -> Demo:
    """A :class:`Demo` from a trial: the movement cut and its stiffness profile."""
    smap_ = strategy_map or DEFAULT_STRATEGY_MAP
    i0, i1 = movement_span(trial.t_s, trial.p_board_tool_m)
    t = trial.t_s[i0:i1 + 1]
    x = trial.p_board_tool_m[i0:i1 + 1]
    if trial.emg.shape[0] >= 16:
        k_emg = stiffness_offline(trial.emg, EMG_RATE_HZ, calibration, smap)
        k = np.interp(t, trial.emg_t_s, k_emg)
    else:
        log.warning("trial %s has no EMG: stiffness held at the map's safe value", trial.trial_id)
        k = np.full(t.shape, smap.safe_x)
    obstacle = None
    strategy = None
    size = 0.02
    if trial.obstacle is not None:
        o = trial.obstacle
        obstacle = np.array([o.p_board_m[0], o.p_board_m[1], o.height_m])
        size = float(o.size_m)
        direction = trial.label.direction.value if trial.label.direction else None
        if direction not in smap_:
            raise ValueError(f"trial {trial.trial_id}: direction {direction!r} has no strategy value "
                             f"(known: {sorted(smap_)})")
        strategy = float(smap_[direction])
    return Demo(t - t[0], x, k, trial.label.key, obstacle, size, strategy, trial.trial_id)


def learn_from_trials(trials: Sequence[Trial], config: LearnConfig | None = None,
                      calibration: EmgCalibration | None = None,
                      smap: StiffnessMap | None = None,
                      strategy_map: dict[str, float] | None = None,
                      sources: Sequence[str] = ()) -> Skill:
    """Learn a skill from trials (ordinary and reactive). Calibration recordings
    among ``trials`` are no demonstrations: they calibrate the EMG unless
    ``calibration`` is given; ``skill.emg["source"]`` records the choice
    (:func:`~reflexd.daemon.recording.calibration.choose_calibration`). Raises
    ValueError when a class of demonstrations is missing or a trial cannot be used."""
    demonstrations = [t for t in trials if not is_calibration(t)]
    if not demonstrations:
        raise ValueError("no trials to learn from" + (" (calibration recordings are no demonstrations)"
                                                      if trials else ""))
    calibration, emg_source = choose_calibration(trials, calibration)
    trials = demonstrations
    config = config or LearnConfig()
    smap = smap or StiffnessMap()
    demos = [trial_to_demo(t, calibration, smap, strategy_map) for t in trials]
    provenance = {
        "recordings": list(sources),
        "trials": [t.trial_id for t in trials],
        "labels": sorted({t.label.key for t in trials}),
        "synthetic": all(t.synthetic for t in trials),
    }
    skill = learn_skill(demos, config, strategy_map, provenance)
    skill.emg = {"calibration": calibration.to_dict(), "map": smap.to_dict(),
                 "fs_hz": EMG_RATE_HZ, **emg_source}
    return skill
