"""What the simulated gripper costs the simulated arm, and how long a pick and place takes.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/gripper.py [--repeat N]

Table 1, ``case | write p50_us | write p99_us | gripper read p50_us``: one
:meth:`SimArm.write` (the arm held at the paper's start by gravity compensation
and a PD, a slow sinusoid on its goal), back to back, ``--repeat`` runs of 3000
writes each, for the plain arm (``touch.urdf``), the gripper variant alone, the
variant with the simulated gripper's object standing on the board (one dynamic
body more in the world, its contacts with the board), and with the object held
(the fixed constraint), plus what one ``state()`` of the gripper costs (read
every 10 ticks by the daemon: it advances the jaw to the arm's time and checks
the grasp or the slip).

Table 2, ``payload | result | ticks | sim_s | wall_s | grasp_s | carry_s | release_s |
carry_rmse_mm | carry_max_mm | goal_error_mm``: the daemon's whole pick and place on the
paper's task (``reflexd run --gripper sim --pick-place``, lockstep, no EMG, logged, the
daemon's default gains), with 0, 20 and 50 g: the phases' times from the ``/events``
of its log, the tool's tracking error during the carry (``/arm/state`` against
``/reference``), and how far from the goal the object stands at the end.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from reflexd.daemon.config.root import Config  # noqa: E402
from reflexd.daemon.loop.runner import Runner  # noqa: E402
from reflexd.daemon.recording.learn import learn_from_trials  # noqa: E402
from reflexd.drivers.touch.model import TouchModel  # noqa: E402
from reflexd.sim_backend.arm import SimArm  # noqa: E402
from reflexd.sim_backend.arm_config import SimArmConfig  # noqa: E402
from reflexd.sim_backend.demonstrator.trials import synthesize  # noqa: E402
from reflexd.sim_backend.gripper import SimGripper  # noqa: E402
from reflexd.sim_backend.gripper_config import SimGripperConfig  # noqa: E402
from reflexd.skills.skillfile import save_skill  # noqa: E402

START_M = np.array([0.04, 0.06, 0.005])
TICKS = 3000


def write_costs(case: str) -> tuple[list[int], list[int]]:
    """One run of :data:`TICKS` writes: the write's and the gripper read's costs, ns."""
    gripper_variant = case != "plain arm"
    q0 = TouchModel(gripper=gripper_variant).ik(START_M)
    arm = SimArm(SimArmConfig(gripper=gripper_variant, q0_rad=tuple(q0)))
    arm.open()
    g = None
    if case in ("object on the board", "object held"):
        g = SimGripper(SimGripperConfig(payload_kg=0.05), arm=arm)
        g.open()
    kp, kd = 64.0 * np.array([1.0, 2.0, 1.0]), 0.5 * np.array([1.0, 1.4, 1.0])
    tmax = arm.limits.tau_max_nm
    writes, reads = [], []
    try:
        if case == "object held":
            assert g is not None
            g.command(g.config.closed_rad, 1.0)
        for k in range(TICKS + 400):
            s = arm.read()
            goal = q0 + 0.05 * np.sin(2 * np.pi * 0.5 * k * 1e-3)
            tau = np.clip(arm.model.gravity(s.q_rad) + kp * (goal - s.q_rad) - kd * s.qd_rad_s, -tmax, tmax)
            t0 = time.perf_counter_ns()
            arm.write(tau)
            t1 = time.perf_counter_ns()
            if g is not None and k % 10 == 0:
                g.state()
                if k >= 400:
                    reads.append(time.perf_counter_ns() - t1)
            if k >= 400:  # the grasp is made in the first 400 ticks
                writes.append(t1 - t0)
        if case == "object held":
            assert g is not None and g.holding
    finally:
        if g is not None:
            g.close()
        arm.close()
    return writes, reads


def pick_place(skill_path: Path, payload_kg: float, folder: Path) -> dict:
    log = folder / f"pick-{payload_kg:g}.mcap"
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward", "run.emg": "none",
        "run.log": str(log), "run.state_dir": str(folder / "state"), "gripper.backend": "sim",
        "gripper.payload_kg": payload_kg, "task.pick_place": True})
    t0 = time.perf_counter()
    result = Runner(cfg, serve_socket=False).run()
    wall = time.perf_counter() - t0
    at: dict[str, float] = {}
    last = None
    track: dict[str, list] = {"/arm/state": [], "/reference": []}
    with open(log, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=["/events", "/sim/object", *track]):
            d = json.loads(m.data)
            t = d["stamp"]["sec"] + d["stamp"]["nsec"] * 1e-9
            if ch.topic == "/sim/object":
                last = d["p_board_m"]
            elif ch.topic == "/events":
                at.setdefault(d["reason"], t)
            else:
                track[ch.topic].append((t, d["p_board_tool_m" if ch.topic == "/arm/state" else "p_board_m"]))
    grasp = at.get("pick and place: grasp confirmed", float("nan"))
    release = at.get("pick and place: at the goal, releasing", float("nan"))
    placed = at.get("pick and place: placed", float("nan"))
    err = float(np.linalg.norm(np.array(last[:2]) - [0.18, 0.04]) * 1e3) if last else float("nan")
    t = np.array([a for a, _ in track["/arm/state"]])
    carry = (t > grasp) & (t <= release)
    e = np.linalg.norm(np.array([v for _, v in track["/arm/state"]])[carry]
                       - np.array([v for _, v in track["/reference"]])[carry], axis=1) * 1e3
    return {"result": f"{result.state.value}: {result.reason}", "ticks": result.ticks,
            "sim_s": result.ticks * 1e-3, "wall_s": wall, "grasp_s": grasp, "carry_s": release - grasp,
            "release_s": placed - release, "carry_rmse_mm": float(np.sqrt(np.mean(e**2))),
            "carry_max_mm": float(e.max()), "goal_error_mm": err}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs of each write case (default 5)")
    args = ap.parse_args()
    print("| case | write p50_us | write p99_us | gripper read p50_us |")
    print("|---|---:|---:|---:|")
    for case in ("plain arm", "gripper variant", "object on the board", "object held"):
        writes: list[int] = []
        reads: list[int] = []
        for _ in range(args.repeat):
            w, r = write_costs(case)
            writes += w
            reads += r
        rd = f"{np.median(reads) / 1e3:.1f}" if reads else "-"
        print(f"| {case} | {np.median(writes) / 1e3:.1f} | {np.percentile(writes, 99) / 1e3:.1f} | {rd} |")
    print()
    with tempfile.TemporaryDirectory(prefix="reflexd-gripper-") as tmp:
        folder = Path(tmp)
        skill_path = save_skill(learn_from_trials(synthesize(trials_per_condition=3, seed=0)),
                                folder / "skill.json")
        cols = ["result", "ticks", "sim_s", "wall_s", "grasp_s", "carry_s", "release_s", "carry_rmse_mm",
                "carry_max_mm", "goal_error_mm"]
        print("| payload | " + " | ".join(cols) + " |")
        print("|---|---|" + "---:|" * (len(cols) - 1))
        for payload in (0.0, 0.02, 0.05):
            m = pick_place(skill_path, payload, folder)
            cells = [m["result"], str(m["ticks"])] + [f"{m[c]:.3f}" for c in cols[2:]]
            print(f"| {payload * 1e3:g} g | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
