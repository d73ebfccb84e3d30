"""Closed-loop comparison on the simulated Touch: TDE adaptive impedance (with
its bounded estimate, and unbounded) vs a tuned joint PD with gravity
compensation vs computed torque without the TDE term, on the paper's
generalised reference, under model error and disturbance.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/control.py [--quick]

Prints a Markdown table with the columns
``plant | controller | rmse_mm | max_err_mm | tau_peak_nm | tau_rms_nm | saturated_pct | v_decreasing``
and below it the tick costs (the daemon's tick up to the write: arm read,
reference step, law, supervisor; and one PyBullet step). ``v_decreasing`` is the share of ticks, among those
where V = r^T M r is above 10 % of its peak in the run, on which V decreased
(r with the TDE law's k for every controller, so the column compares like
with like).

Plants: ``nominal``; ``mass+30%`` (link masses and inertias x 1.3, the
controller keeps the nominal model); ``friction x2``; ``push 1N`` (1 N on the
tool, across the path, for 0.3 s mid-movement); ``contact`` (a 2 cm cube on the
path near the goal, which the reference does not avoid).

Below the tables, the checks ``check | tde | pd | ct | result``: on every
perturbed plant that is about tracking (``mass+30%``, ``friction x2``,
``push 1N``) the daemon's law has a lower RMSE than the tuned PD and than
computed torque, in both sensor tables; the script exits 1 when one fails.
``contact`` is printed for information and not ranked by RMSE: the reference
runs through a rigid cube, so a lower RMSE there is a harder press into it.
What the law should do in contact (yield in proportion to 1/X) is checked by
``benchmarks/stiffness.py``.

Then the load the model does not know (``--payload-only`` prints only this):
the arm's gripper variant (``touch_gripper.urdf``, its 30 g jaw in every
controller's model) carries the simulated gripper's object of 0, 20 and 50 g
along the same reference, with the ideal-sensor gains tuned above (tuned on the
nominal plant without a gripper). Before each run the arm holds the start with
a stiff PD on the nominal model's gravity while the jaw closes on the object
(400 ticks); the object is then attached to the tip by the fixed constraint, so
its weight and inertia reach the joints through the physics only. Table
``payload | controller | rmse_mm | max_err_mm | tau_peak_nm | saturated_pct``;
the checks require the TDE law's RMSE below PD's and CT's with 20 and 50 g.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402

from reflexd.daemon.cli.progress import progress, write  # noqa: E402
from reflexd.daemon.loop.closed_loop import run_closed_loop  # noqa: E402
from reflexd.daemon.recording.learn import learn_from_trials  # noqa: E402
from reflexd.drivers.touch.inertia import TOUCH_LIMITS  # noqa: E402
from reflexd.drivers.touch.model import TouchModel  # noqa: E402
from reflexd.sim_backend.arm import SimArm  # noqa: E402
from reflexd.sim_backend.arm_config import SimArmConfig  # noqa: E402
from reflexd.sim_backend.demonstrator.trials import synthesize  # noqa: E402
from reflexd.sim_backend.gripper import SimGripper  # noqa: E402
from reflexd.sim_backend.gripper_config import SimGripperConfig  # noqa: E402
from reflexd.skills.generalize import generalize, reference_steppers  # noqa: E402
from reflexd.skills.impedance import ImpedanceGains, JointPD, TdeImpedanceLaw  # noqa: E402
from reflexd.skills.joint_reference import JointReference  # noqa: E402

START = np.array([0.04, 0.06, 0.0])
GOAL = np.array([0.18, 0.04, 0.0])
OBSTACLE = np.array([0.10, 0.05, 0.04])
STRATEGY = 0.9  # left-forward
PERIOD_S = 0.001


def paper_reference():
    """The generalised reference of the paper's scenario (skill learned from
    the simulated demonstrator), lifted 5 mm so the tool does not drag on the board."""
    skill = learn_from_trials(synthesize(trials_per_condition=3, seed=0))
    start, goal = START + [0, 0, 0.005], GOAL + [0, 0, 0.005]
    g = generalize(skill, start, goal, OBSTACLE, STRATEGY)
    return skill, g


def plants(g) -> dict[str, SimArmConfig]:
    q0 = TouchModel().ik(g.x[0])
    base = SimArmConfig(q0_rad=tuple(q0), obstacles_board_m=((*OBSTACLE[:2], OBSTACLE[2]),))
    t_mid = 0.5 * g.t_s[-1]
    # across the path (board y-ish), 1 N for 0.3 s
    push = ((0.0, 1.0, 0.0), t_mid, 0.3)
    # a 2 cm cube on the reference near the goal, where the path runs low
    k = int(0.85 * len(g.x))
    cube = (float(g.x[k, 0]), float(g.x[k, 1]), 0.02)
    return {
        "nominal": base,
        "mass+30%": dataclasses.replace(base, mass_scale=1.3, inertia_scale=1.3),
        "friction x2": dataclasses.replace(base, friction_scale=2.0),
        "push 1N": dataclasses.replace(base, push=push),
        "contact": dataclasses.replace(base, obstacles_board_m=base.obstacles_board_m + (cube,)),
    }


def make_controller(name: str, model: TouchModel, gains):
    """``tde``/``tde unbounded``/``ct``: gains is an ImpedanceGains; ``pd``: (kp, kd)."""
    tmax = TOUCH_LIMITS.tau_max_nm
    if name == "tde":
        return TdeImpedanceLaw(model, gains, tmax, PERIOD_S)
    if name == "tde unbounded":
        return TdeImpedanceLaw(model, dataclasses.replace(gains, tde_bound_nm=None), tmax, PERIOD_S)
    if name == "ct":
        return TdeImpedanceLaw(model, dataclasses.replace(gains, tde=False), tmax, PERIOD_S)
    kp, kd = gains
    return JointPD(model, kp, kd, tmax)


def grasp(arm: SimArm, payload_kg: float) -> SimGripper:
    """The simulated gripper on the open arm, its jaw closed on the object under the tool
    while a stiff PD on the nominal gravity holds the start (400 ticks)."""
    gripper = SimGripper(SimGripperConfig(payload_kg=payload_kg), arm=arm)
    gripper.open()
    gripper.command(gripper.config.closed_rad, 1.0)
    q0 = arm.read().q_rad.copy()
    kp = 64.0 * np.array([1.0, 2.0, 1.0])
    kd = 2.0 * np.sqrt(kp * 1e-3)
    for k in range(400):
        s = arm.read()
        tau = arm.model.gravity(s.q_rad) + kp * (q0 - s.q_rad) - kd * s.qd_rad_s
        arm.write(np.clip(tau, -arm.limits.tau_max_nm, arm.limits.tau_max_nm))
        if k % 10 == 0:
            gripper.state()
    if not gripper.holding:
        raise RuntimeError(f"the simulated gripper did not grasp the {payload_kg * 1e3:g} g object")
    return gripper


def run(skill, g, cfg: SimArmConfig, controller: str, gains, timing: bool = False,
        payload_kg: float | None = None):
    """One closed-loop run; returns the metrics dict (and tick costs if timing). With
    ``payload_kg`` the arm's gripper variant carries an object of that mass (:func:`grasp`)."""
    model = TouchModel(gripper=payload_kg is not None)
    law = make_controller(controller, model, gains)
    pos, stiff = reference_steppers(skill, g)
    if payload_kg is not None:
        cfg = dataclasses.replace(cfg, gripper=True)
    with SimArm(cfg) as arm:
        gripper = None if payload_kg is None else grasp(arm, payload_kg)
        log = run_closed_loop(arm, law, pos, stiff, JointReference(model), g.t_s.shape[0])
        if gripper is not None:
            if not gripper.holding:
                raise RuntimeError(f"{controller}: the {payload_kg * 1e3:g} g object came loose")
            gripper.close()
    err = log.error_m
    # V = r^T M r with the TDE law's k for every controller (like with like)
    k_r = ImpedanceGains().k_per_s
    r = (log.qd_ref_rad_s - log.qd_rad_s) + k_r * (log.q_ref_rad - log.q_rad)
    M = np.zeros((3, 3))
    V = np.empty(r.shape[0])
    for i in range(r.shape[0]):
        model.mass_matrix(log.q_rad[i], out=M)
        V[i] = float(r[i] @ M @ r[i])
    # share of ticks with V decreasing, among those where V is above 10 % of
    # its peak (the transients the Lyapunov argument is about; near zero V
    # only jitters with the residual estimation error)
    active = V[:-1] > 0.1 * V.max()
    dv = np.diff(V)
    out = {
        "rmse_mm": float(np.sqrt(np.mean(err**2)) * 1e3),
        "max_err_mm": float(err.max() * 1e3),
        "tau_peak_nm": float(np.abs(log.tau_nm).max()),
        "tau_rms_nm": float(np.sqrt(np.mean(log.tau_nm**2))),
        "saturated_pct": float(100.0 * log.saturated.mean()),
        "v_decreasing": float(100.0 * np.mean(dv[active] < 0)) if active.any() else float("nan"),
    }
    if timing:
        out["tick_us"] = log.tick_us[10:]
        out["step_us"] = log.write_us[10:]
    return out


def tune(skill, g, cfg, quick: bool):
    """Grid-search both controllers on the nominal plant (lowest RMSE among the
    runs that saturate less than 5 % of ticks), the same effort for each, so
    neither baseline is a strawman. Computed torque uses the TDE law's gains
    without the estimate (and so with the model's M: the inertia gain belongs
    to the estimate). The estimate's bound k_c keeps its default: it sets the
    compliance to external force (``benchmarks/stiffness.py``), which the
    nominal plant does not exercise. Returns (tde_gains, (kp, kd))."""
    def pick(cands, ctrl):
        best = None
        for gains in cands:
            m = run(skill, g, cfg, ctrl, gains)
            score = m["rmse_mm"] + (1e3 if m["saturated_pct"] > 5.0 else 0.0)
            if best is None or score < best[0]:
                best = (score, gains)
        assert best is not None
        return best[1]

    ks_grid = (0.05, 0.1) if quick else (0.05, 0.1, 0.2)
    tde = [ImpedanceGains(k_per_s=k, ks_nm_s_rad=ks, accel_cutoff_hz=fc, inertia_gain=a)
           for k in ((25.0, 50.0) if quick else (25.0, 50.0, 100.0)) for ks in ks_grid
           for fc in ((150.0, 50.0) if quick else (150.0, 100.0, 50.0))
           for a in ((1.0, 0.25) if quick else (1.0, 0.5, 0.25))]
    pd = []
    for kp_scale in ((4.0, 16.0, 64.0) if quick else (2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0)):
        kp = kp_scale * np.array([1.0, 2.0, 1.0])
        for zeta in (0.7, 1.0):
            pd.append((kp, zeta * 2.0 * np.sqrt(kp * 1e-3)))  # joint inertia ~1e-3 kg m^2
    return pick(tde, "tde"), pick(pd, "pd")


#: ``tde``: the daemon's law (the estimate's slow external part bounded by
#: k_c X^sf, so that a persistent external force meets the impedance);
#: ``tde unbounded``: the same gains with the unbounded estimate of eq. (39),
#: which cancels every external force (the best disturbance rejection, rigid
#: in contact); ``pd``; ``ct``.
CONTROLLERS = ("tde", "tde unbounded", "pd", "ct")

SENSING = {
    "ideal sensors": {},
    # the Touch's encoders (about 4.1e-4 rad a count, see SimArmConfig),
    # velocity by differencing them
    "encoder quantisation 4.1e-4 rad": {"encoder_resolution_rad": 4.1e-4},
}


#: perturbed plants on which the law must track better than PD and computed torque
TRACKING_PLANTS = ("mass+30%", "friction x2", "push 1N")


def checks(results: dict[tuple[str, str, str], dict]) -> list[tuple[str, float, float, float, bool]]:
    """(check, tde rmse, pd rmse, ct rmse, passed) for every sensing and tracking plant."""
    out = []
    for sensing in SENSING:
        for plant in TRACKING_PLANTS:
            tde, pd, ct = (results[(sensing, plant, c)]["rmse_mm"] for c in ("tde", "pd", "ct"))
            out.append((f"{sensing}, {plant}: rmse_mm", tde, pd, ct, tde < pd and tde < ct))
    return out


#: the carried object's mass, kg
PAYLOADS_KG = (0.0, 0.02, 0.05)


def payload_table(skill, g, gains, pd_gains) -> list[tuple[str, float, float, float, bool]]:
    """The payload table (module docstring), printed; returns its checks."""
    cols = ["rmse_mm", "max_err_mm", "tau_peak_nm", "saturated_pct"]
    base = plants(g)["nominal"]
    print("### payload carried by the gripper (ideal sensors)")
    print()
    print("| payload | controller | " + " | ".join(cols) + " |")
    print("|---|---|" + "---:|" * len(cols))
    rmse: dict[tuple[float, str], float] = {}
    for payload in PAYLOADS_KG:
        for ctrl in ("tde", "pd", "ct"):
            m = run(skill, g, base, ctrl, pd_gains if ctrl == "pd" else gains, payload_kg=payload)
            rmse[(payload, ctrl)] = m["rmse_mm"]
            print(f"| {payload * 1e3:g} g | {ctrl} | " + " | ".join(f"{m[c]:.3f}" for c in cols) + " |")
    print()
    return [(f"payload {p * 1e3:g} g: rmse_mm", rmse[(p, "tde")], rmse[(p, "pd")], rmse[(p, "ct")],
             rmse[(p, "tde")] < min(rmse[(p, "pd")], rmse[(p, "ct")])) for p in PAYLOADS_KG if p > 0]


def print_checks(rows: list[tuple[str, float, float, float, bool]]) -> int:
    print("| check | tde | pd | ct | result |")
    print("|---|---:|---:|---:|---|")
    for name, tde, pd, ct, ok in rows:
        print(f"| {name} | {tde:.3f} | {pd:.3f} | {ct:.3f} | {'pass' if ok else 'FAIL'} |")
    return 0 if all(r[-1] for r in rows) else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a smaller tuning grid")
    ap.add_argument("--payload-only", action="store_true",
                    help="only the payload table (tuned on the nominal plant, ideal sensors)")
    args = ap.parse_args()
    skill, g = paper_reference()
    if args.payload_only:
        tde_gains, pd_gains = tune(skill, g, plants(g)["nominal"], args.quick)
        return print_checks(payload_table(skill, g, tde_gains, pd_gains))
    cols = ["rmse_mm", "max_err_mm", "tau_peak_nm", "tau_rms_nm", "saturated_pct", "v_decreasing"]
    timing = None
    results: dict[tuple[str, str, str], dict] = {}
    ideal_gains = None
    # a bar over the tunings and the runs (stderr, a terminal only); the table goes
    # through write() so the bar does not break its lines
    bar = progress(total=len(SENSING) * (1 + len(plants(g)) * len(CONTROLLERS)), desc="tuning", unit="run")
    for sensing, extra in SENSING.items():
        configs = {k: dataclasses.replace(v, **extra) for k, v in plants(g).items()}
        bar.set_description(f"{sensing}: tuning")
        tde_gains, pd_gains = tune(skill, g, configs["nominal"], args.quick)
        bar.update(1)
        ideal_gains = ideal_gains or (tde_gains, pd_gains)
        write(f"### {sensing}\n")
        write("| plant | controller | " + " | ".join(cols) + " |")
        write("|---|---|" + "---:|" * len(cols))
        for plant, cfg in configs.items():
            for ctrl in CONTROLLERS:
                bar.set_description(f"{sensing}: {plant} {ctrl}")
                gains = pd_gains if ctrl == "pd" else tde_gains
                want_time = timing is None and plant == "nominal" and ctrl == "tde"
                m = run(skill, g, cfg, ctrl, gains, timing=want_time)
                bar.update(1)
                if "tick_us" in m:
                    timing = (m.pop("tick_us"), m.pop("step_us"))
                results[(sensing, plant, ctrl)] = m
                write(f"| {plant} | {ctrl} | " + " | ".join(f"{m[c]:.3f}" for c in cols) + " |")
        write("")
        print(f"Tuned on the nominal plant: tde/ct k = {tde_gains.k_per_s:g} 1/s, "
              f"k_s = {tde_gains.ks_nm_s_rad} N m s/rad, acceleration filter "
              f"{tde_gains.accel_cutoff_hz:g} Hz, inertia gain {tde_gains.inertia_gain:g} (tde), "
              f"estimate bound k_c = {tde_gains.tde_bound_nm} N m per unit X (tde); "
              f"pd kp = {np.round(pd_gains[0], 3).tolist()} N m/rad, "
              f"kd = {np.round(pd_gains[1], 4).tolist()} N m s/rad.")
        print()
    bar.close()
    print(f"Reference: the paper's generalised scenario, {g.t_s.shape[0]} ticks at 1 kHz.")
    if timing is not None:
        tick, step = timing
        print()
        print("| cost per tick | median_us | p99_us | goal |")
        print("|---|---:|---:|---|")
        print(f"| tick up to the write (read, reference, law, supervisor) | {np.median(tick):.1f} | "
              f"{np.percentile(tick, 99):.1f} | <= 150 median, <= 400 p99 |")
        print(f"| one PyBullet step of the arm (write) | {np.median(step):.1f} | "
              f"{np.percentile(step, 99):.1f} | <= 150 median |")
    print()
    assert ideal_gains is not None
    rows = checks(results) + payload_table(skill, g, *ideal_gains)
    return print_checks(rows)


if __name__ == "__main__":
    sys.exit(main())
