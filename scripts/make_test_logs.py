"""Record the replay regression logs in ``tests/data/`` from the simulation.

Usage::

    OPENBLAS_NUM_THREADS=1 python scripts/make_test_logs.py [--out tests/data]

Learns a skill from simulated demonstrations (fixed seeds), then runs the
daemon's :class:`~reflexd.daemon.loop.runner.Runner` in ``lockstep`` on the
simulated arm (and armband) for a second or so per log, with the MCAP log on.
Each log carries its config and the skill (attachment ``skill.json``), so
``reflexd replay LOG --compare`` needs nothing else, and the machine facts
that decide its bits (``machine.*`` metadata), so the replay knows whether to
demand bit-identity.

``tests/daemon/test_replay.py`` uses the logs twice. It runs this script into
a temporary folder (``--out``) and expects every fresh log to replay
bit-identically: numpy/OpenBLAS results differ in the last bits from one CPU
to another, so logs compared bit for bit are made on the machine that checks
them. And it replays the logs committed in ``tests/data/`` (made on another
machine) as a compatibility check: they must still load and replay, with the
same tick counts and skill, within a small stated tolerance.

The logs are kept small (each under about 300 KB, the skill attachment is
about 120 KB of that): the two task logs run at 250 Hz (a second of motion
plus the 0.2 s stop ramp), the fault log at the daemon's default 1 kHz.

Re-run it with the default ``--out`` after a change that alters the
controller's output or the log format on purpose (and say so in the commit); a
change that was not meant to alter them must leave the committed logs
replaying within the test's tolerance.

The logger starts its writer process with ``spawn``, which imports this
script again in the child: everything runs under ``if __name__ == "__main__"``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path
from typing import Any

#: name -> (config overrides, one-line description)
LOGS: dict[str, tuple[dict[str, Any], str]] = {
    "reactive_emg.mcap": (
        {"run.rate_hz": 250.0, "run.duration_s": 1.0, "run.emg": "sim",
         # a low robust floor (Gamma eps) so the EMG stiffness shows in the torque
         "controller.eps_nm": 1e-4,
         "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
         "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward"},
        "reactive task (obstacle, left-forward), sim arm + sim EMG stiffness, 250 Hz, "
        "1 s + stop ramp"),
    "ordinary_noemg.mcap": (
        {"run.rate_hz": 250.0, "run.duration_s": 1.0, "run.emg": "none",
         "task.start_cm": (3.0, 4.0, 0.5), "task.goal_cm": (16.0, 8.0, 0.5)},
        "ordinary task (no obstacle), sim arm, no EMG (skill stiffness), 250 Hz, 1 s + stop ramp"),
    "fault_emg_stale.mcap": (
        {"run.rate_hz": 1000.0, "run.duration_s": 1.0, "run.emg": "sim",
         "supervisor.emg_required": True, "supervisor.emg_stale_ms": 4.0,
         "task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5)},
        "EMG required and stale after 4 ms: FAULT, stop ramp, run ends failed; 1 kHz"),
}


def main(argv: list[str] | None = None) -> int:
    from reflexd.daemon.config.root import Config
    from reflexd.daemon.loop.runner import Runner
    from reflexd.daemon.recording.learn import learn_from_trials
    from reflexd.daemon.runlog.writer import log_files
    from reflexd.sim_backend.demonstrator.trials import synthesize
    from reflexd.skills.skillfile import save_skill, skill_hash

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent.parent / "tests" / "data"),
                    help="folder to write the logs to (default: tests/data)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    skill = learn_from_trials(synthesize(trials_per_condition=3, seed=7))
    with tempfile.TemporaryDirectory(prefix="reflexd-testlogs-") as tmp:
        skill_path = save_skill(skill, Path(tmp) / "skill.json")
        print(f"skill sha256 {skill_hash(skill)[:12]} ({skill_path.stat().st_size} bytes)")
        for name, (over, what) in LOGS.items():
            path = out / name
            # each run latches its own stop (the fault log ends in FAULT) in a scratch folder
            cfg = Config().with_overrides(**{"run.skill": str(skill_path), "run.log": str(path),
                                             "run.clock": "lockstep",
                                             "run.state_dir": str(Path(tmp) / name / "state"), **over})
            for old in log_files(path):  # regenerated: the earlier file goes first
                old.unlink()
            result = Runner(cfg, serve_socket=False).run()
            size = path.stat().st_size
            print(f"{name}: {what}\n  {result.ticks} ticks, ended {result.state.value} "
                  f"({result.reason}), {result.log_drops} records dropped, {size / 1e3:.0f} KB")
            if result.log_drops:
                print(f"{name}: records were dropped; the log cannot replay exactly", file=sys.stderr)
                return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
