"""Does the stiffness factor X^sf (from EMG, or the skill's profile) change
what the TDE impedance law does? The paper's generalised reference on the
simulated Touch (ideal sensors, the daemon's default gains), the stiffness
held at X = 1 (relaxed) and X = 3 (the top of the learned range), on the
nominal plant, under a 1 N push across the path and against a 2 cm cube on
the path near the goal (the plants of ``benchmarks/control.py``). Each is run
with the default bounded estimate (its slow external part within
(k_c + k_t) X^sf while the arm tracks, k_c X^sf when it is blocked) and with the
unbounded one of eq. (39) (``tde_bound_nm=None``) for comparison.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/stiffness.py

Prints two Markdown tables and exits 1 when a check fails:

``estimate | X | rmse_mm | push_deflection_mm | contact_force_n | contact_torque_nm | contact_saturated_pct``

* ``rmse_mm``: tool tracking error on the nominal plant.
* ``push_deflection_mm``: the largest distance, while the push acts and for
  0.1 s after, between the tool of the pushed run and that of the nominal run
  at the same tick (what the push alone moved the tool).
* ``contact_force_n``: the mean normal force of the tip on the environment
  over the ticks in contact (the simulator's diagnostic, never seen by the law).
* ``contact_torque_nm``: the mean, over the same ticks, of |tau - G(q)|, the
  applied torque beyond gravity: quasi-static in contact, it is the torque the
  controller puts into the obstacle.
* ``contact_saturated_pct``: share of all ticks of the contact run with a
  joint at the actuator clamp.

and the checks ``check | value | limit | result``: the push deflection at
X = 3 at most half that at X = 1; the contact torque at X = 1 at most half
that at X = 3; at most 5 % of ticks saturated in contact at X = 1 (all for
the default, bounded estimate).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
import control  # noqa: E402

from reflexd.daemon.loop.closed_loop import run_closed_loop  # noqa: E402
from reflexd.drivers.touch.model import TouchModel  # noqa: E402
from reflexd.sim_backend.arm import SimArm  # noqa: E402
from reflexd.skills.generalize import reference_steppers  # noqa: E402
from reflexd.skills.impedance import ImpedanceGains  # noqa: E402
from reflexd.skills.joint_reference import JointReference  # noqa: E402

#: contact counts from this normal force on, N (PyBullet reports tiny forces at touch)
CONTACT_N = 0.01


class ConstantStiffness:
    """A stiffness stepper that holds X^sf (the (3, 1) row layout of the skill's)."""

    def __init__(self, x: float) -> None:
        self._row = np.array([[x], [0.0], [0.0]])

    def step(self) -> np.ndarray:
        return self._row


class ProbedArm(SimArm):
    """The simulated arm, recording the tip's contact force after every write
    (a benchmark diagnostic: the controller never sees it)."""

    def __init__(self, config) -> None:
        super().__init__(config)
        self.contact_n: list[float] = []

    def _write(self, tau_nm: np.ndarray) -> None:
        super()._write(tau_nm)
        self.contact_n.append(self.contact_force_n())


def run(skill, g, cfg, gains: ImpedanceGains, x: float):
    """One run at constant X; returns (closed-loop log, contact force per tick (n,) N)."""
    model = TouchModel()
    law = control.make_controller("tde", model, gains)
    pos, _ = reference_steppers(skill, g)
    with ProbedArm(cfg) as arm:
        log = run_closed_loop(arm, law, pos, ConstantStiffness(x), JointReference(model), g.t_s.shape[0])
        return log, np.array(arm.contact_n)


def measure(skill, g, plants, gains: ImpedanceGains, x: float) -> dict[str, float]:
    nominal, _ = run(skill, g, plants["nominal"], gains, x)
    pushed, _ = run(skill, g, plants["push 1N"], gains, x)
    contact, force = run(skill, g, plants["contact"], gains, x)
    push = plants["push 1N"].push
    rate = plants["push 1N"].rate_hz
    lo, hi = push.window_steps(rate)
    hi += int(round(0.1 * rate))  # and the spring-back after it
    moved = np.linalg.norm(pushed.p_m[lo:hi] - nominal.p_m[lo:hi], axis=1)
    touching = force > CONTACT_N
    model = TouchModel()
    G = np.zeros(3)
    beyond = []
    for i in np.flatnonzero(touching):
        model.gravity(contact.q_rad[i], out=G)
        beyond.append(float(np.linalg.norm(contact.tau_nm[i] - G)))
    return {
        "rmse_mm": float(np.sqrt(np.mean(nominal.error_m**2)) * 1e3),
        "push_deflection_mm": float(moved.max() * 1e3),
        "contact_force_n": float(force[touching].mean()) if touching.any() else 0.0,
        "contact_torque_nm": float(np.mean(beyond)) if beyond else 0.0,
        "contact_saturated_pct": float(100.0 * contact.saturated.mean()),
        "contact_ticks": int(touching.sum()),
    }


def main() -> int:
    skill, g = control.paper_reference()
    plants = control.plants(g)
    variants = {"bounded (default)": ImpedanceGains(),
                "unbounded": dataclasses.replace(ImpedanceGains(), tde_bound_nm=None)}
    results = {(name, x): measure(skill, g, plants, gains, x)
               for name, gains in variants.items() for x in (1.0, 3.0)}
    cols = ["rmse_mm", "push_deflection_mm", "contact_force_n", "contact_torque_nm", "contact_saturated_pct"]
    print("| estimate | X | " + " | ".join(cols) + " |")
    print("|---|---:|" + "---:|" * len(cols))
    for (name, x), m in results.items():
        print(f"| {name} | {x:g} | " + " | ".join(f"{m[c]:.3f}" for c in cols) + " |")
    d = ImpedanceGains()
    print()
    print(f"Default gains: k = {d.k_per_s:g} 1/s, k_s = {d.ks_nm_s_rad} N m s/rad, Gamma eps = "
          f"{d.gamma * d.eps_nm:g} N m, phi = {d.phi_rad_s:g} rad/s, inertia gain {d.inertia_gain:g}, "
          f"estimate bound k_c = {d.tde_bound_nm} N m per unit X "
          f"(k_c + k_t = {d.tde_bound_nm + d.tde_track_bound_nm:g} while the joint error is below "
          f"{d.tde_block_error_rad[0]:g} rad, k_c beyond {d.tde_block_error_rad[1]:g} rad); contact ticks "
          + ", ".join(f"{n} X={x:g}: {m['contact_ticks']}" for (n, x), m in results.items()) + ".")
    b1, b3 = results[("bounded (default)", 1.0)], results[("bounded (default)", 3.0)]
    checks = [
        ("push: deflection at X = 3 / at X = 1", b3["push_deflection_mm"] / b1["push_deflection_mm"],
         "<= 0.5", lambda v: v <= 0.5),
        ("contact: torque at X = 1 / at X = 3", b1["contact_torque_nm"] / b3["contact_torque_nm"],
         "<= 0.5", lambda v: v <= 0.5),
        ("contact: force at X = 1 / at X = 3 (for information)",
         b1["contact_force_n"] / b3["contact_force_n"], "", None),
        ("contact: ticks saturated at X = 1, %", b1["contact_saturated_pct"], "<= 5", lambda v: v <= 5.0),
    ]
    print()
    print("| check | value | limit | result |")
    print("|---|---:|---:|---|")
    failed = False
    for what, value, limit, ok in checks:
        verdict = "" if ok is None else ("pass" if ok(value) else "FAIL")
        failed |= verdict == "FAIL"
        print(f"| {what} | {value:.3f} | {limit} | {verdict} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
