"""What one write of the simulated Touch costs, stage by stage, and (against an
older commit) whether the simulation still moves exactly as it did.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/simstep.py [--against REV] [--rounds N] [--repeat N]

The workload is ``benchmarks/control.py``'s: the paper's generalised reference,
the daemon's TDE law with its default gains (no tuning), run in lockstep by
:func:`~reflexd.daemon.loop.closed_loop.run_closed_loop` on the plants
``nominal``, ``push 1N`` and ``contact``, with ideal sensors and with encoder
quantisation (4.1e-4 rad), plus ``nominal`` with sensor noise (1e-4 rad) and a
100 Hz velocity filter.

Timing (ideal sensors): the torques the nominal and push runs wrote are
replayed open loop into a fresh arm (the same states again: the simulation
is deterministic), ``--repeat`` times each:

* ``write`` rows: :meth:`SimArm.write` as a whole, uninstrumented (boundary
  check, saturation, friction, the force if one acts, the motor command, the
  step and the sample), on every tick, and on the ticks inside the push window;
  ``write in the closed loop`` is the write as ``control.py`` times it;
* the stage rows come from a second, instrumented replay: ``stepSimulation``
  and the joint-state read (``getJointStates``) timed around the PyBullet
  calls, the sensor model as ``SimArm._take_sample``'s time where the arm has
  it (``-`` where the compiled write makes the sample itself, as it does for
  the ideal sensor), else as the sample's time minus its state read (so it
  includes the timing wrapper's own cost, well under a microsecond), and the
  force application (the push's PyBullet call with the tip kinematics) where
  the arm has it as a method of its own (``-`` otherwise).

With ``--against REV`` both measurements also run on the package as it is at
``REV`` (``git archive`` into a temporary folder, imported in a subprocess
instead of the working tree; the workload, this script and ``control.py``,
stays the working tree's, so REV must offer the same API), alternately with the working tree's, ``--rounds``
times, the samples of each side pooled; the table then has the columns of both
and below it the trajectory check: for every run, whether the tool positions
(and joint states and torques) are equal bit for bit, and the largest tool
position difference, m. The script exits 1 when a tool position differs by
more than :data:`MAX_TOOL_DIFFERENCE_M` (a change that is not a physics
setting must leave every run bit-identical; one that is must stay below it).

Prints a Markdown table ``stage | p50_us | p99_us`` (and ``p50_us at REV |
p99_us at REV``).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: The repository's package folders, as pyproject.toml maps them to reflexd.*.
SUBPACKAGES = ("daemon", "drivers", "skills", "sim_backend")

#: The largest tool position difference from REV a physics setting may cause, m.
MAX_TOOL_DIFFERENCE_M = 1e-6

ROWS = (
    ("write", "whole write (SimArm.write), nominal"),
    ("write_push", "whole write, ticks in the push window"),
    ("write_loop", "write in the closed loop (as control.py)"),
    ("step", "stepSimulation alone"),
    ("read", "state read (getJointStates)"),
    ("sensor", "sensor model (the measurement and the sample)"),
    ("force", "force application (push, in its window)"),
)


# -- the measurement (runs against whichever reflexd package is imported) ---------

def runs():
    """{name: SimArmConfig} of the runs, and the reference's (skill, g)."""
    import control  # benchmarks/control.py, next to this file

    from reflexd.sim_backend.arm_config import SimArmConfig  # noqa: F401 (the type of the values)

    skill, g = control.paper_reference()
    plants = control.plants(g)
    out = {}
    for sensing, extra in control.SENSING.items():
        for plant in ("nominal", "push 1N", "contact"):
            out[f"{plant}, {sensing}"] = dataclasses.replace(plants[plant], **extra)
    out["nominal, noise 1e-4 rad + 100 Hz filter"] = dataclasses.replace(
        plants["nominal"], sensor_noise_rad=1e-4, velocity_filter_hz=100.0)
    return skill, g, out


def closed_loop(skill, g, cfg):
    import control

    from reflexd.daemon.loop.closed_loop import run_closed_loop
    from reflexd.drivers.touch.model import TouchModel
    from reflexd.sim_backend.arm import SimArm
    from reflexd.skills.generalize import reference_steppers
    from reflexd.skills.impedance import ImpedanceGains
    from reflexd.skills.joint_reference import JointReference

    model = TouchModel()
    law = control.make_controller("tde", model, ImpedanceGains())
    pos, stiff = reference_steppers(skill, g)
    with SimArm(cfg) as arm:
        return run_closed_loop(arm, law, pos, stiff, JointReference(model), g.t_s.shape[0])


def replay_write_ns(cfg, torques: np.ndarray, expected_p: np.ndarray) -> np.ndarray:
    """(n,) ns of each uninstrumented write replaying ``torques``; checks the replay
    reproduces the closed loop's tool positions (else the timings are of another run)."""
    from reflexd.sim_backend.arm import SimArm

    n = torques.shape[0]
    out = np.empty(n, dtype=np.int64)
    p = np.empty((n, 3))
    clock = time.perf_counter_ns
    with SimArm(cfg) as arm:
        for i in range(n):
            # the closed loop reads the sample the previous write produced, then writes
            p[i] = arm.read().p_board_tool_m
            tau = torques[i]
            t0 = clock()
            arm.write(tau)
            out[i] = clock() - t0
    if not np.array_equal(p, expected_p):
        raise RuntimeError("the open-loop replay does not reproduce the closed loop's tool positions")
    return out


class _Timed:
    """Forwards every attribute to ``pybullet``; the named calls are timed into lists."""

    def __init__(self, pb, names):
        self._pb = pb
        self.ns = {name: [] for name in names}
        clock = time.perf_counter_ns
        for name in names:
            fn, sink = getattr(pb, name), self.ns[name]

            def timed(*a, _fn=fn, _sink=sink, **kw):
                t0 = clock()
                r = _fn(*a, **kw)
                _sink.append(clock() - t0)
                return r
            setattr(self, name, timed)

    def __getattr__(self, name):
        return getattr(self._pb, name)


def replay_stages_ns(cfg, torques: np.ndarray) -> dict[str, np.ndarray]:
    """Per-call ns of the stages (module docstring), from an instrumented replay."""
    import pybullet

    import reflexd.sim_backend.arm as sim_arm

    timed = _Timed(pybullet, ("stepSimulation", "getJointStates"))
    sample_ns: list[int] = []
    force_ns: list[int] = []
    clock = time.perf_counter_ns
    saved = sim_arm.p
    sim_arm.p = timed
    try:
        arm = sim_arm.SimArm(cfg)
        with arm:
            # the measurement and the sample: _take_sample where the arm has it (its
            # state read is apart), else the whole _sample minus its state read
            separate = hasattr(arm, "_take_sample")
            sample_name = "_take_sample" if separate else "_sample"
            sample = getattr(arm, sample_name)

            def timed_sample(*a, **kw):
                t0 = clock()
                sample(*a, **kw)
                sample_ns.append(clock() - t0)
            setattr(arm, sample_name, timed_sample)
            force = getattr(arm, "_apply_tip_force", None)
            if force is not None:
                def timed_force(*a, **kw):
                    t0 = clock()
                    force(*a, **kw)
                    force_ns.append(clock() - t0)
                arm._apply_tip_force = timed_force
            # the samples and reads taken at open are not part of a write
            del timed.ns["getJointStates"][:]
            for i in range(torques.shape[0]):
                arm.write(torques[i])
    finally:
        sim_arm.p = saved
    read = np.array(timed.ns["getJointStates"])
    sensor = np.array(sample_ns) - (0 if separate else read)
    return {"step": np.array(timed.ns["stepSimulation"]), "read": read, "sensor": sensor,
            "force": np.array(force_ns)}


def measure(repeat: int, trajectories: Path | None) -> dict[str, list[int]]:
    """The timings (ns lists, by row key) of the imported package; the runs' logs
    saved to ``trajectories`` (npz) when given."""
    skill, g, cfgs = runs()
    logs = {name: closed_loop(skill, g, cfg) for name, cfg in cfgs.items()}
    if trajectories is not None:
        arrays = {}
        for name, log in logs.items():
            for field in ("p_m", "q_rad", "qd_rad_s", "tau_nm"):
                arrays[f"{name}|{field}"] = getattr(log, field)
        np.savez(trajectories, **arrays)
    nominal, push = cfgs["nominal, ideal sensors"], cfgs["push 1N, ideal sensors"]
    lo, hi = push.push.window_steps(push.rate_hz)
    out: dict[str, list[int]] = {k: [] for k, _ in ROWS}
    out["write_loop"] = (logs["nominal, ideal sensors"].write_us[10:] * 1e3).astype(np.int64).tolist()
    for _ in range(repeat):
        for name, cfg in (("nominal, ideal sensors", nominal), ("push 1N, ideal sensors", push)):
            log = logs[name]
            w = replay_write_ns(cfg, log.tau_nm, log.p_m)
            if cfg is nominal:
                out["write"] += w[10:].tolist()
            else:
                # write i runs step i: the ticks whose step starts inside the window
                out["write_push"] += w[lo:hi].tolist()
        st = replay_stages_ns(nominal, logs["nominal, ideal sensors"].tau_nm)
        for k in ("step", "read", "sensor"):
            out[k] += st[k][10:].tolist()
        out["force"] += replay_stages_ns(push, logs["push 1N, ideal sensors"].tau_nm)["force"].tolist()
    return out


# -- the driver: this tree, and optionally REV, each in a subprocess ---------------

def export_tree(rev: str, dest: Path) -> Path:
    """The package as it is at ``rev``, importable as ``reflexd`` from the returned folder."""
    src = dest / "src"
    src.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "reflexd", *SUBPACKAGES],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(src)], input=archive, check=True)
    root = dest / "path"
    pkg = root / "reflexd"
    shutil.copytree(src / "reflexd", pkg)
    for sub in SUBPACKAGES:
        (pkg / sub).symlink_to(src / sub, target_is_directory=True)
    return root


def child(path: Path | None, repeat: int, out_json: Path, traj: Path) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if path is not None:
        env["PYTHONPATH"] = str(path) + os.pathsep + env.get("PYTHONPATH", "")
    cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", str(out_json),
           "--trajectories", str(traj), "--repeat", str(repeat)]
    subprocess.run(cmd, env=env, check=True, cwd=str(out_json.parent))
    return json.loads(out_json.read_text())


def pct(ns: list[int], q: float) -> str:
    return "-" if not ns else f"{np.percentile(np.array(ns) / 1e3, q):.1f}"


def compare(before: Path, after: Path) -> list[tuple[str, bool, float]]:
    """(run, all arrays bit-identical, largest tool position difference m) per run."""
    a, b = np.load(before), np.load(after)
    out = []
    for name in sorted({k.split("|")[0] for k in a.files}):
        same = all(a[f"{name}|{f}"].tobytes() == b[f"{name}|{f}"].tobytes()
                   for f in ("p_m", "q_rad", "qd_rad_s", "tau_nm"))
        dp = float(np.abs(a[f"{name}|p_m"] - b[f"{name}|p_m"]).max())
        out.append((name, same, dp))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", metavar="REV", help="also measure the package at this git revision "
                    "and check the trajectories are unchanged")
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the two trees (with --against)")
    ap.add_argument("--repeat", type=int, default=2, help="replays of each run per measurement")
    ap.add_argument("--measure", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--trajectories", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure is not None:
        import reflexd
        import reflexd.sim_backend.arm

        root = Path(reflexd.__file__).parent
        # the subpackages must come from the same tree as the top package
        if not Path(reflexd.sim_backend.arm.__file__).is_relative_to(root.parent):
            raise RuntimeError(f"reflexd from {root}, but its sim_backend from "
                               f"{reflexd.sim_backend.arm.__file__}")
        print(f"measuring the package at {root}", file=sys.stderr)
        args.measure.write_text(json.dumps(measure(args.repeat, args.trajectories)))
        return 0
    with tempfile.TemporaryDirectory(prefix="simstep-") as tmp_s:
        tmp = Path(tmp_s)
        # the package each side imports: REV's exported tree, or (None) the working tree's
        sides: dict[str, Path | None] = {"after": None}
        if args.against:
            sides = {"before": export_tree(args.against, tmp / "old"), "after": None}
        pooled: dict[str, dict[str, list[int]]] = {s: {k: [] for k, _ in ROWS} for s in sides}
        for r in range(args.rounds if args.against else 1):
            for side, path in sides.items():
                res = child(path, args.repeat, tmp / f"{side}{r}.json", tmp / f"{side}.npz")
                for k in pooled[side]:
                    pooled[side][k] += res[k]
        head = "| stage | p50_us | p99_us |"
        rule = "|---|---:|---:|"
        if args.against:
            head += f" p50_us at {args.against} | p99_us at {args.against} |"
            rule += "---:|---:|"
        print(head)
        print(rule)
        for key, label in ROWS:
            row = f"| {label} | {pct(pooled['after'][key], 50)} | {pct(pooled['after'][key], 99)} |"
            if args.against:
                row += f" {pct(pooled['before'][key], 50)} | {pct(pooled['before'][key], 99)} |"
            print(row)
        if not args.against:
            return 0
        print()
        print(f"| run | identical to {args.against} | max tool position difference, m |")
        print("|---|---|---:|")
        rows = compare(tmp / "before.npz", tmp / "after.npz")
        for name, same, dp in rows:
            print(f"| {name} | {'yes' if same else 'NO'} | {dp:.3g} |")
        return 0 if all(dp < MAX_TOOL_DIFFERENCE_M for _, _, dp in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
