"""Simulated human demonstrator: seeded, deterministic **synthetic** demonstrations.

The paper ships no human data, so this module stands in for the operator of
its experiment (the paper's Section IV and Table I): it produces recordings of
the 21 cm x 13 cm board task, start (2, 3, 0) cm → goal (20, 9, 0) cm, as
:class:`~reflexd.drivers.types.Trial` objects with ``synthetic=True`` and
``meta["synthetic"] == "true"``. Nothing here is measured human behaviour;
every number is a modelling choice, held in :class:`DemoConfig`.

Geometry (board frame, metres). Obstacles are 2 cm x 2 cm boxes standing on
the board, 0.02 m (low, one cube) or 0.08 m (tall) high. They sit on the
demonstrator's nominal straight path y = 0.03 + (x − 0.02)/3 at the paper's x
coordinates: short distance at (0.08, 0.05), long at (0.13, 0.0667). The
paper's far obstacle (13, 5) cm lies 1.6 cm off its own straight path; ours
sits on the path so that the reaction is about the obstacle, not about a
near miss.

Task frame of a trial: x′ along that trial's (jittered) start → goal, z′ up,
y′ = z′ × x′ (to the left); ``p ∈ [0, L]`` is the along-path coordinate.

Ordinary motion. Minimum-jerk progress p = L (10u³ − 15u⁴ + 6u⁵), u = τ/T,
T = 2 s ± 5 % (uniform) per trial; a lateral bow y′ = b_w sin(πp/L) with
b_w ~ N(0, 2 mm); a lift of the stylus tip z′ = h₀ sin²(πp/L) with
h₀ = 4 mm ± 1 mm (uniform); start and goal jittered by ±1.5 mm (uniform,
independently in board x and y; z stays on the board surface). Tremor is
white noise low-passed with a Gaussian FFT-domain filter (cut-off
``tremor_cutoff_hz``), scaled to ``tremor_rms_m`` and windowed by
sin²(πu) so the tool is exactly still at rest and the path stays C∞ (the
tremor band is kept low, a few Hz, so that a Savitzky–Golay-smoothed record
is C¹ and its accelerations are dominated by the movement, not the tremor).
White sensor noise (0.02 mm) is added to every position sample. The
recording holds 0.25 s of rest before and 0.3 s after the movement, at
1 kHz (``t_s = k * 0.001``). Button 1 (bit 0) is held during the first and
the last 0.05 s (the stylus presses that start and end a trial).

Reactive motion. A plateau bump β(p) ∈ [0, 1] rises with the C² quintic
smoothstep 6v⁵ − 15v⁴ + 10v³ from p_o − d_plat − d_lead to p_o − d_plat, is 1
on [p_o − d_plat, p_o + d_plat] and falls to 0 at p_o + d_plat + d_fall, where
p_o is the obstacle's along-path coordinate. d_lead is longer for the short
distance (the reaction starts when the obstacle comes into reach, earlier when
it is near); all three extents get ±10 % per trial. The reaction *blends*
the ordinary lateral/vertical deviation toward a target offset,
``dev = dev_ord + β (target − dev_ord)``, rather than adding to it: on the
plateau the tool is where the demonstrator aims relative to the obstacle,
whatever its ordinary bow, which is what guarantees the clearance (see
below). Targets in the task frame, with per-trial amplitude jitter ±8 %
(uniform, separately for y′ and z′), y′ measured from the obstacle's centre
line, h the obstacle height:

- left:    y′ = +0.035, z′ = 0.004 + 0.1 h
- forward: y′ = 0,      z′ = h + 0.020 (over the top)
- right:   y′ = −0.035, z′ = 0.004 (low);  y′ = −0.034, z′ = 0.3 h (tall)

(The paper: for a tall obstacle the forward and right bundles overlap. Ours
stay apart, the right-tall pass going low beside the obstacle, because the
stated numbers put them 3 cm apart and a tool cannot pass through the box.)

Timing. Humans slow down while reacting. The simpler model,
``arc_length_timing=False``, runs the minimum-jerk clock τ with
dτ/dt = 1 − 0.15 β(p), i.e. only the along-path rate is scaled; but a 10 cm
climb within 2.5 cm of travel then needs a tool speed of up to 1.2 m/s
(six times the ordinary peak) and accelerations of 20–28 m/s² (depending on
the smoothing used to measure them). The default instead makes the tool's *path speed* follow the
minimum-jerk bell: dτ/dt = (1 − 0.15 β)(1 + r_c κ)^(−1/3) / |dγ/dp|, with
|dγ/dp| the path's stretch over the straight line and a corner factor (κ the
path's curvature smoothed over 5 mm of path, r_c = 0.05 m; a saturating
two-thirds power law) that slows the hand where the path bends. The path
geometry is the same either way. The movement still starts and ends at rest;
measured with the defaults: ordinary movements last about 2.0 s, reactive
ones 2.8–3.1 s, and 3.9–4.3 s over a tall obstacle; the peak path speed stays
at the ordinary ≈ 0.18 m/s and the peak acceleration (0.1 s Savitzky–Golay)
below about 2.6 m/s². The ordinary motion is affected only through the small
curvature of its lift near the ends: it lasts about 3 % longer than T.

Clearance. Every demonstrated reaction clears the obstacle box by at least
15 mm (Euclidean distance from each tool sample to the box). Rounder numbers
do not guarantee that under the jitter: a forward target of (h + 0.015) x 0.92
leaves 7.4 mm over a tall obstacle, a right-tall offset of 0.030 x 0.92 leaves
14.9 mm beside it before any bow, and even with the blending below and the
jitter on the margin only, a 0.020 m plateau gives 14.1 mm over 520 trials
(the tool meets the box's edge while still climbing). So the defaults are:
``plateau_half_m = 0.025``, the forward target is h + 0.020 with the jitter on
the 0.020 only (the operator sees the obstacle; its margin varies), the
right-tall offset is 0.034 m and the reaction blends as above. With every
jitter at its worst the clearance is about 17.7 mm; tests check it on every
generated reactive trial.

EMG (200 Hz, int8 x 8, ``emg_t_s = k * 0.005`` on the arm's time base). An
activation a(t) = 0.06 + 0.10 · speed/peak speed + A_h β_s(p(t)), clipped to
[0, 1], with A_h = 0.25 (low) or 0.75 (tall) ± 10 % and β_s the bump β with
its rise starting 0.01 m earlier for the short distance (operators stiffen
ahead when the obstacle is near; the final level is the same). Neither bump
starts before p = 0: a lead that would reach behind the start is shortened
(with the defaults this trims the EMG lead of some short-distance trials, by
up to about 1 cm, and never the motion's). "speed" is the speed of the
noise-free path. Raw EMG per channel c is
round(offset_c + g_c a(t) n_c(t) + floor) clipped to [−128, 127], with n_c
unit-variance noise band-passed to 20–90 Hz in the FFT domain (independent
per channel), g_c and offset_c fixed per demonstrator (config, not per trial)
and a white noise floor of 1.5 counts.

Arm state. ``q_rad = ik(board_to_device(p))`` (elbow-up closed form,
:mod:`reflexd.drivers.touch.kinematics`); ``qd_rad_s`` is the velocity of the
underlying motion (np.gradient of q computed without the white sensor noise,
as the device's own velocity estimate is filtered); gimbal angles are small,
slow sinusoids with random phases.

Randomness. Each trial draws from its own generator, seeded by
``SeedSequence(seed).spawn(13)[condition].spawn(n)[k]`` (spawn key
``(condition, k)``), so trial k of a condition is the same whatever the number
of trials generated. Only numpy Generators are used.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.types import EMG_CHANNELS, Direction, Obstacle, Trial, TrialLabel
from reflexd.sim_backend.demonstrator.config import DemoConfig, condition_labels, obstacle_for
from reflexd.sim_backend.demonstrator.path import PathClock, PathModel, min_jerk, reaction_bump, task_frame

__all__ = [
    "GENERATOR_NAME", "DemoMotion", "synthesize", "synthesize_condition", "synthesize_motion",
    "synthesize_trial",
]

#: Value of ``Trial.meta["generator"]``.
GENERATOR_NAME = "reflexd.sim_backend.demonstrator"


def _lowpass_noise(rng: np.random.Generator, n: int, dims: int, rate_hz: float,
                   cutoff_hz: float) -> np.ndarray:
    """(n, dims) unit-RMS noise, white noise shaped by a Gaussian low-pass in the FFT domain."""
    white = rng.standard_normal((n, dims))
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    shaped = np.fft.irfft(np.fft.rfft(white, axis=0) * np.exp(-0.5 * (f / cutoff_hz) ** 2)[:, None],
                          n=n, axis=0)
    return shaped / np.sqrt(np.mean(shaped ** 2, axis=0, keepdims=True))


def _bandpass_noise(rng: np.random.Generator, n: int, dims: int, rate_hz: float,
                    band_hz: tuple[float, float], taper_hz: float) -> np.ndarray:
    """(n, dims) unit-variance noise band-passed in the FFT domain (raised-cosine edges)."""
    white = rng.standard_normal((n, dims))
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    lo, hi = band_hz
    up = 0.5 - 0.5 * np.cos(np.pi * np.clip((f - (lo - taper_hz)) / taper_hz, 0.0, 1.0))
    down = 0.5 - 0.5 * np.cos(np.pi * np.clip(((hi + taper_hz) - f) / taper_hz, 0.0, 1.0))
    shaped = np.fft.irfft(np.fft.rfft(white, axis=0) * (up * down)[:, None], n=n, axis=0)
    shaped -= shaped.mean(axis=0, keepdims=True)
    return shaped / np.maximum(shaped.std(axis=0, keepdims=True), 1e-12)


def _jitter(rng: np.random.Generator, frac: float) -> float:
    return 1.0 + float(rng.uniform(-frac, frac))


@dataclass(frozen=True)
class DemoMotion:
    """One synthetic demonstration with what the demonstrator *did*, not only what was measured.

    Attributes:
        trial: the trial, exactly as :func:`synthesize_trial` returns it.
        hand_board_m: (T, 3) the tool path the hand moved, m, board frame, on
            ``trial.t_s``: the noise-free path plus tremor, without the white
            sensor noise of ``trial.p_board_tool_m``.
        activation: (T,) the muscle activation a(t) in [0, 1] on ``trial.t_s``
            behind ``trial.emg`` (see "EMG" in the module docstring).

    The simulated operator's hand (:mod:`reflexd.sim_backend.demonstrator.hand`) plays
    ``hand_board_m`` on the simulated arm and the simulated armband plays
    ``activation``, so both streams come from one simulated person.
    """

    trial: Trial
    hand_board_m: np.ndarray
    activation: np.ndarray


def synthesize_trial(label: TrialLabel, obstacle: Obstacle | None, rng: np.random.Generator,
                     config: DemoConfig = DemoConfig(),  # noqa: B008 - frozen, immutable
                     trial_id: str = "trial", *,
                     meta: dict[str, str] | None = None) -> Trial:
    """Synthesize one demonstration trial (synthetic data).

    The trial of :func:`synthesize_motion` with the same arguments (the same
    draws from ``rng``, so the same trial).

    Args:
        label: the condition; a reactive label selects the reaction's direction,
            its lead (by ``distance``) and its EMG level (by ``height``).
        obstacle: the obstacle of a reactive trial (its metric position and
            height shape the reaction), None for an ordinary one.
        rng: the trial's own generator; every random draw comes from it.
        config: demonstrator parameters.
        trial_id: name of the trial.
        meta: extra metadata merged into ``Trial.meta`` (e.g. the seed).

    Returns:
        A :class:`Trial` with ``synthetic=True``: arm samples at
        ``config.arm_rate_hz`` (positions in m, angles in rad), int8 EMG at
        ``config.emg_rate_hz``, nominal start/goal of the task.

    Raises:
        ValueError: if label and obstacle disagree, or (never with the default
            placement) if a sample is outside the arm's joint limits.
    """
    return synthesize_motion(label, obstacle, rng, config, trial_id, meta=meta).trial


def synthesize_motion(label: TrialLabel, obstacle: Obstacle | None, rng: np.random.Generator,
                      config: DemoConfig = DemoConfig(),  # noqa: B008 - frozen, immutable
                      trial_id: str = "trial", *,
                      meta: dict[str, str] | None = None) -> DemoMotion:
    """One demonstration as :func:`synthesize_trial` makes it, with the hand's
    path and the activation behind it (a :class:`DemoMotion`). Same arguments
    and errors as :func:`synthesize_trial`."""
    if (label.kind == "reactive") != (obstacle is not None):
        raise ValueError("a reactive trial needs an obstacle and an ordinary one has none")
    cfg = config
    dt = 1.0 / cfg.arm_rate_hz
    start_nom = np.array(cfg.start_board_m, dtype=float)
    goal_nom = np.array(cfg.goal_board_m, dtype=float)

    # Per-trial variability, drawn in a fixed order for every kind of trial.
    duration = cfg.duration_s * _jitter(rng, cfg.duration_jitter_frac)
    e = cfg.endpoint_jitter_m
    start = start_nom + np.r_[rng.uniform(-e, e, 2), 0.0]
    goal = goal_nom + np.r_[rng.uniform(-e, e, 2), 0.0]
    bow = float(rng.normal(0.0, cfg.bow_sd_m)) if cfg.bow_sd_m > 0 else 0.0
    lift = cfg.lift_m + float(rng.uniform(-cfg.lift_jitter_m, cfg.lift_jitter_m))
    plateau = cfg.plateau_half_m * _jitter(rng, cfg.extent_jitter_frac)
    lead_nom = cfg.lead_short_m if label.distance == "short" else cfg.lead_long_m
    lead = lead_nom * _jitter(rng, cfg.extent_jitter_frac)
    fall = cfg.fall_m * _jitter(rng, cfg.extent_jitter_frac)
    amp_y = _jitter(rng, cfg.amplitude_jitter_frac)
    amp_z = _jitter(rng, cfg.amplitude_jitter_frac)
    emg_level_jit = _jitter(rng, cfg.emg_level_jitter_frac)
    gimbal_phase = rng.uniform(0.0, 2.0 * np.pi, 3)

    rot, length = task_frame(start, goal)
    emg_level = 0.0
    emg_early = 0.0
    if obstacle is None:
        model = PathModel(length_m=length, bow_m=bow, lift_m=lift,
                          arc_length_timing=cfg.arc_length_timing,
                          corner_radius_m=cfg.corner_radius_m,
                          corner_smoothing_m=cfg.corner_smoothing_m)
    else:
        o_task = (np.r_[obstacle.p_board_m, 0.0] - start) @ rot.T
        p_o, y_o = float(o_task[0]), float(o_task[1])
        h = float(obstacle.height_m)
        if label.direction is Direction.LEFT:
            target_y = y_o + cfg.side_offset_m * amp_y
            target_z = (cfg.side_lift_m + cfg.side_lift_per_height * h) * amp_z
        elif label.direction is Direction.FORWARD:
            target_y = y_o
            target_z = h + cfg.forward_clearance_m * amp_z
        elif label.height == "tall":
            target_y = y_o - cfg.right_tall_offset_m * amp_y
            target_z = cfg.right_tall_lift_per_height * h * amp_z
        else:
            target_y = y_o - cfg.side_offset_m * amp_y
            target_z = cfg.right_low_lift_m * amp_z
        # The reaction must not start before the movement does (nor end after it):
        # shorten the lead/fall if an obstacle sits very near an end.
        lead = min(lead, p_o - plateau)
        fall = min(fall, length - p_o - plateau)
        if lead <= 0 or fall <= 0:
            raise ValueError(f"obstacle at {obstacle.p_board_m.tolist()} m is too close to the "
                             "start or goal for a reaction")
        model = PathModel(length_m=length, bow_m=bow, lift_m=lift, reactive=True,
                          p_obstacle_m=p_o, plateau_half_m=plateau, lead_m=lead, fall_m=fall,
                          target_y_m=target_y, target_z_m=target_z, slowdown=cfg.slowdown,
                          arc_length_timing=cfg.arc_length_timing,
                          corner_radius_m=cfg.corner_radius_m,
                          corner_smoothing_m=cfg.corner_smoothing_m)
        emg_level = (cfg.emg_level_tall if label.height == "tall" else cfg.emg_level_low)
        emg_level *= emg_level_jit
        emg_early = cfg.emg_early_short_m if label.distance == "short" else 0.0

    # Time base: rest, (warped) movement, rest.
    clock = PathClock.build(duration, model)
    total = clock.total_s
    n = round((cfg.rest_before_s + total + cfg.rest_after_s) * cfg.arm_rate_hz) + 1
    t = np.arange(n) * dt
    u = clock.phase(t - cfg.rest_before_s)
    p = length * min_jerk(u)

    # Noise-free path in the task frame, then in the board frame.
    y_dev, z_dev = model.deviation(p)[:2]
    path_board = start + np.stack([p, y_dev, z_dev], axis=1) @ rot

    # Tremor (smooth, only while moving) and white sensor noise.
    window = np.sin(np.pi * u) ** 2
    tremor = cfg.tremor_rms_m * window[:, None] * _lowpass_noise(
        rng, n, 3, cfg.arm_rate_hz, cfg.tremor_cutoff_hz)
    true_board = path_board + tremor
    measured_board = true_board + cfg.sensor_noise_m * rng.standard_normal((n, 3))

    # Joint space: the reading includes the sensor noise; the velocity is that of
    # the underlying motion (the device's own velocity estimate is filtered).
    geom, place = cfg.geometry, cfg.placement
    q = tk.ik(place.board_to_device(measured_board), geom)
    q_true = tk.ik(place.board_to_device(true_board), geom)
    qd = np.gradient(q_true, dt, axis=0)
    gimbal = (np.asarray(cfg.gimbal_centre_rad)[None, :] + cfg.gimbal_amplitude_rad
              * np.sin(2.0 * np.pi * np.asarray(cfg.gimbal_freqs_hz)[None, :] * t[:, None]
                       + gimbal_phase[None, :]))
    buttons = np.zeros(n, dtype=np.int32)
    n_button = round(cfg.button_hold_s * cfg.arm_rate_hz)
    if n_button > 0:
        buttons[:n_button] = 1
        buttons[-n_button:] = 1

    # EMG activation on the arm's time base, then resampled at the EMG times.
    speed = np.linalg.norm(np.gradient(path_board, dt, axis=0), axis=1)
    peak = float(speed.max())
    if model.reactive:
        # Stiffening follows the same bump, its rise starting earlier for a near obstacle.
        emg_lead = min(model.lead_m + emg_early, model.p_obstacle_m - model.plateau_half_m)
        emg_bump = reaction_bump(p, model.p_obstacle_m, model.plateau_half_m, emg_lead,
                                 model.fall_m)
    else:
        emg_bump = np.zeros_like(p)
    activation = (cfg.emg_rest_level + cfg.emg_speed_gain * speed / peak
                  + emg_level * emg_bump)
    activation = np.clip(activation, 0.0, 1.0)
    emg_dt = 1.0 / cfg.emg_rate_hz
    m = int(np.floor(t[-1] / emg_dt + 1e-9)) + 1
    emg_t = np.arange(m) * emg_dt
    a_emg = np.interp(emg_t, t, activation)
    carrier = _bandpass_noise(rng, m, EMG_CHANNELS, cfg.emg_rate_hz, cfg.emg_band_hz,
                              cfg.emg_band_taper_hz)
    gains = np.asarray(cfg.emg_gains_counts, dtype=float)
    offsets = np.asarray(cfg.emg_offsets_counts, dtype=float)
    raw = (offsets[None, :] + gains[None, :] * a_emg[:, None] * carrier
           + cfg.emg_floor_counts * rng.standard_normal((m, EMG_CHANNELS)))
    emg = np.clip(np.rint(raw), -128, 127).astype(np.int8)

    info = {"synthetic": "true", "generator": GENERATOR_NAME, "seed": "unspecified",
            "condition": label.key, "movement_duration_s": f"{total:.6f}"}
    info.update(meta or {})
    trial = Trial(trial_id=trial_id, label=label, t_s=t, p_board_tool_m=measured_board,
                  q_rad=q, qd_rad_s=qd, gimbal_rad=gimbal, buttons=buttons, emg_t_s=emg_t,
                  emg=emg, start_board_m=start_nom, goal_board_m=goal_nom, obstacle=obstacle,
                  synthetic=True, t0_ns=0, meta=info)
    return DemoMotion(trial=trial, hand_board_m=true_board, activation=activation)


def synthesize_condition(label: TrialLabel, trials: int, seed: int = 0,
                         config: DemoConfig = DemoConfig(),  # noqa: B008 - frozen, immutable
                         obstacle: Obstacle | None = None) -> list[DemoMotion]:
    """The first ``trials`` demonstrations of one condition, as :func:`synthesize` draws them.

    Trial k uses the generator of spawn key (condition, k) of ``seed``, the
    condition being ``label``'s index in :func:`condition_labels` (by
    ``label.key``), so ``[m.trial for m in synthesize_condition(label, n, seed)]``
    equals the trials of that condition in ``synthesize(config, n, seed)``.
    ``obstacle`` replaces the condition's standard obstacle (:func:`obstacle_for`)
    for a reactive label.

    Raises:
        ValueError: ``trials`` < 0, or an obstacle for an ordinary label.
    """
    if trials < 0:
        raise ValueError(f"trials must be >= 0, got {trials!r}")
    keys = [lab.key for lab in condition_labels()]
    c = keys.index(label.key)
    if obstacle is None:
        obstacle = obstacle_for(label, config)
    elif label.kind == "ordinary":
        raise ValueError("an ordinary condition has no obstacle")
    cond_seq = np.random.SeedSequence(seed).spawn(len(keys))[c]
    return [synthesize_motion(label, obstacle, np.random.default_rng(trial_seq), config,
                              f"{label.key.replace('/', '-')}-{k:03d}",
                              meta={"seed": str(seed), "condition_index": str(c),
                                    "trial_index": str(k)})
            for k, trial_seq in enumerate(cond_seq.spawn(trials))]


def synthesize(config: DemoConfig = DemoConfig(),  # noqa: B008 - frozen, immutable
               trials_per_condition: int = 5,
               seed: int = 0) -> list[Trial]:
    """Synthesize a full demonstration set (synthetic data).

    Produces ``trials_per_condition`` trials for each of the 13 conditions of
    :func:`condition_labels` (ordinary first, then the 12 reactive ones), in
    that order. Trial k of condition c draws from
    ``SeedSequence(seed).spawn(13)[c].spawn(trials_per_condition)[k]``, i.e.
    spawn key (c, k): it does not depend on ``trials_per_condition``.

    Returns:
        ``13 * trials_per_condition`` trials with ids like ``"ordinary-000"``
        or ``"short-tall-left-004"``.
    """
    if trials_per_condition < 0:
        raise ValueError(f"trials_per_condition must be >= 0, got {trials_per_condition!r}")
    labels = condition_labels()
    per_condition = np.random.SeedSequence(seed).spawn(len(labels))
    trials: list[Trial] = []
    for c, (label, cond_seq) in enumerate(zip(labels, per_condition, strict=True)):
        obstacle = obstacle_for(label, config)
        for k, trial_seq in enumerate(cond_seq.spawn(trials_per_condition)):
            trial_id = f"{label.key.replace('/', '-')}-{k:03d}"
            trials.append(synthesize_trial(
                label, obstacle, np.random.default_rng(trial_seq), config, trial_id,
                meta={"seed": str(seed), "condition_index": str(c), "trial_index": str(k)}))
    return trials
