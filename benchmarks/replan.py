"""Obstacles announced during a task: what the re-plan costs, on the worker and on the loop.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/replan.py [--repeats N]

1. A skill is learned once from the simulated demonstrator (3 trials per
   condition, seed 0).
2. ``worker alone``: :func:`reflexd.skills.replan.replan` called directly
   (no loop running) for the two scenarios of the tests: the paper's task with
   an obstacle at 65 % of the path announced at 30 %, and a longer task (2, 3)
   -> (19, 10) cm with one at 85 % announced at 60 %; the daemon's checks of
   the prediction (workspace, joint speeds) are not in this figure.
3. ``swap``: :meth:`DMPStepper.replace_forcing` on both steppers, what the
   loop does at k_s (median of many calls on fresh splices).
4. ``realtime``: the daemon (``reflexd run``, 1 kHz, ``realtime`` clock, sleep
   pacing, no FIFO, the log and the socket on) runs each scenario ``--repeats``
   times; an ``obstacle`` request is sent when ``status`` reports the tick
   where the path passes 30 % (60 %). From each log: the worker's latency with
   the loop running beside it (the ``obstacle reaction`` event), the swap's
   cost measured inside the loop, the loop's lateness and tick cost in the
   window from the request to k_s against the rest of the run, missed
   deadlines in the window, and the clearance of the reference and of the
   simulated arm's tip from the obstacle's box (its cube stands on the
   simulated board from the start).

Prints Markdown tables. A benchmark, not a test: exits 0 whatever the figures
(1 if a run fails).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from reflexd.daemon.config.root import Config  # noqa: E402
from reflexd.daemon.control.client import request  # noqa: E402
from reflexd.daemon.control.protocol import ControlSocketError  # noqa: E402
from reflexd.daemon.loop.runner import Runner  # noqa: E402
from reflexd.daemon.recording.learn import learn_from_trials  # noqa: E402
from reflexd.sim_backend.demonstrator.trials import synthesize  # noqa: E402
from reflexd.skills.generalize import (  # noqa: E402
    box_clearance,
    generalize,
    obstacle_box,
    reference_steppers,
    strategy_value,
)
from reflexd.skills.replan import PlannedTask, replan  # noqa: E402
from reflexd.skills.skillfile import save_skill  # noqa: E402

#: (name, start cm, goal cm, announced at, obstacle at (fractions of the path), height m, strategy)
SCENARIOS = (("paper, at 30 %", (4.0, 6.0, 0.5), (18.0, 4.0, 0.5), 0.3, 0.65, 0.04, "left-forward"),
             ("long, at 60 %", (2.0, 3.0, 0.5), (19.0, 10.0, 0.5), 0.6, 0.85, 0.04, "right"))
MARGIN_TICKS = 100


def metres(cm) -> np.ndarray:
    return np.array(cm, dtype=float) / 100


def obstacle_of(sc) -> tuple[float, float, float]:
    s, g = metres(sc[1]), metres(sc[2])
    p = s + sc[4] * (g - s)
    return float(p[0]), float(p[1]), sc[5]


def tick_at(skill, sc) -> int:
    s, g = metres(sc[1]), metres(sc[2])
    x = generalize(skill, s, g).x
    return int(np.argmax((x - s) @ (g - s) / float(np.sum((g - s) ** 2)) >= sc[3]))


def pct(a, q) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def worker_alone(skill, repeats: int) -> list[tuple[str, float, float]]:
    rows = []
    for sc in SCENARIOS:
        s, g = metres(sc[1]), metres(sc[2])
        gen = generalize(skill, s, g)
        n = tick_at(skill, sc)
        times = []
        for _ in range(repeats):
            pos, k = reference_steppers(skill, gen)
            for _ in range(n):
                pos.step()
                k.step()
            t0 = time.perf_counter_ns()
            plan = PlannedTask.from_generalized(gen, None, None)
            rp = replan(skill, plan, pos, k, (pos.state(), k.state()), n + MARGIN_TICKS, obstacle_of(sc),
                        strategy_value(sc[6], skill.strategy_map))
            times.append((time.perf_counter_ns() - t0) / 1e6)
            assert rp.outcome == "react", rp.outcome
        rows.append((sc[0], pct(times, 50), pct(times, 90)))
    return rows


def swap_cost(skill) -> tuple[float, float]:
    sc = SCENARIOS[0]
    s, g = metres(sc[1]), metres(sc[2])
    gen = generalize(skill, s, g)
    n = tick_at(skill, sc)
    pos, k = reference_steppers(skill, gen)
    for _ in range(n):
        pos.step()
        k.step()
    rp = replan(skill, PlannedTask.from_generalized(gen, None, None), pos, k, (pos.state(), k.state()), n,
                obstacle_of(sc), strategy_value(sc[6], skill.strategy_map))
    times = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        pos.replace_forcing(rp.position)
        k.replace_forcing(rp.stiffness)
        times.append(time.perf_counter_ns() - t0)
    return pct(times, 50) / 1e3, pct(times, 99) / 1e3


def read_log(path: Path) -> dict:
    ev, tool, ref, late, cost, over = [], [], [], [], [], []
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=True):
            d = json.loads(m.data)
            if ch.topic == "/events":
                ev.append(d)
            elif ch.topic == "/arm/state":
                tool.append(d["p_board_tool_m"])
            elif ch.topic == "/reference":
                ref.append(d["p_board_m"])
            elif ch.topic == "/loop/timing":
                late.append(d["lateness_ns"])
                cost.append(d["tick_cost_ns"])
                over.append(d["overruns"])
    return {"events": ev, "tool": np.array(tool), "ref": np.array(ref), "late": np.array(late),
            "cost": np.array(cost), "over": np.array(over)}


def realtime_once(skill, skill_path: Path, folder: Path, sc, i: int) -> dict:
    sock, log = folder / f"rt{i}.sock", folder / f"rt{i}.mcap"
    obstacle = obstacle_of(sc)
    cfg = Config().with_overrides(**{
        "run.skill": str(skill_path), "run.emg": "none", "run.clock": "realtime", "run.rate_hz": 1000.0,
        "run.log": str(log), "run.socket": str(sock), "run.state_dir": str(folder / "state"),
        "run.realtime_fifo_priority": None, "run.lock_memory": False,
        "supervisor.max_consecutive_overruns": 1000, "supervisor.max_overrun_fraction": 1.0,
        "task.start_cm": sc[1], "task.goal_cm": sc[2], "sim.obstacles_m": [list(obstacle)]})
    n = tick_at(skill, sc)
    out: dict = {}
    th = threading.Thread(target=lambda: out.setdefault("r", Runner(cfg).run()))
    th.start()
    reply = None
    try:
        while th.is_alive():
            try:
                if request(sock, "status").get("tick", 0) >= n:
                    reply = request(sock, "obstacle", {"obstacle": list(obstacle), "strategy": sc[6]})
                    break
            except ControlSocketError:
                pass
            time.sleep(0.001)
    finally:
        th.join(60)
    lg = read_log(log)
    ann = next(e["detail"] for e in lg["events"] if e["reason"] == "obstacle announced")
    react = [e["detail"] for e in lg["events"] if e["reason"] == "obstacle reaction"]
    k_r, k_s = int(ann["k_request"]), int(ann["k_swap"])
    lo, hi = obstacle_box(skill, obstacle)
    win = slice(k_r, k_s + 1)
    rest = np.ones(lg["late"].shape[0], dtype=bool)
    rest[win] = False
    return {"outcome": reply.get("outcome") if reply else "no reply",
            "latency_ms": float(react[0]["latency_ms"]) if react else float("nan"),
            "swap_us": float(react[0]["swap_us"]) if react else float("nan"),
            "late_win_p99_us": pct(lg["late"][win], 99) / 1e3,
            "late_rest_p99_us": pct(lg["late"][rest], 99) / 1e3,
            "late_win_max_us": float(lg["late"][win].max()) / 1e3,
            "cost_win_p50_us": pct(lg["cost"][win], 50) / 1e3,
            "cost_rest_p50_us": pct(lg["cost"][rest], 50) / 1e3,
            "missed_win": int(lg["over"][k_s] - lg["over"][k_r]), "k_request": k_r,
            "missed_win_pct": 100.0 * (lg["over"][k_s] - lg["over"][k_r])
            / (k_s - k_r + lg["over"][k_s] - lg["over"][k_r]),
            "missed_rest_pct": 100.0 * (lg["over"][-1] - (lg["over"][k_s] - lg["over"][k_r]))
            / (lg["over"].shape[0] - (k_s - k_r) + lg["over"][-1] - (lg["over"][k_s] - lg["over"][k_r])),
            "clear_ref_mm": float(box_clearance(lg["ref"], lo, hi).min()) * 1e3,
            "clear_tip_mm": float(box_clearance(lg["tool"], lo, hi).min()) * 1e3,
            "state": out["r"].state.value, "reason": out["r"].reason}


def _switch() -> float:
    from reflexd.daemon.loop.react import WORKER_SWITCH_INTERVAL_S

    return WORKER_SWITCH_INTERVAL_S


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="realtime runs per scenario (5)")
    ap.add_argument("--switch-interval-s", type=float, default=None,
                    help="the worker's switch interval (default the daemon's WORKER_SWITCH_INTERVAL_S)")
    args = ap.parse_args()
    if args.switch_interval_s is not None:
        from reflexd.daemon.loop import react

        react.WORKER_SWITCH_INTERVAL_S = args.switch_interval_s
    with tempfile.TemporaryDirectory(prefix="reflexd-replan-") as tmp:
        folder = Path(tmp)
        skill = learn_from_trials(synthesize(trials_per_condition=3, seed=0))
        skill_path = save_skill(skill, folder / "skill.json")
        print("| worker alone (replan) | median ms | p90 ms |\n|---|---:|---:|")
        for name, p50, p90 in worker_alone(skill, 20):
            print(f"| {name} | {p50:.1f} | {p90:.1f} |")
        s50, s99 = swap_cost(skill)
        print(f"\nswap at k_s (replace_forcing on both steppers): median {s50:.2f} us, p99 {s99:.2f} us\n")
        keys = ("outcome", "latency_ms", "swap_us", "missed_win_pct", "missed_rest_pct", "late_win_p99_us",
                "late_rest_p99_us", "cost_win_p50_us", "cost_rest_p50_us", "clear_ref_mm", "clear_tip_mm")
        runs = []
        print("| realtime run | " + " | ".join(keys) + " |\n|---|" + "---:|" * len(keys))
        failed = False
        for sc in SCENARIOS:
            for i in range(args.repeats):
                r = realtime_once(skill, skill_path, folder, sc, i)
                runs.append(r)
                failed |= r["state"] != "IDLE"
                cells = [f"{r[k]:.1f}" if isinstance(r[k], float) else str(r[k]) for k in keys]
                print(f"| {sc[0]} #{i + 1} | " + " | ".join(cells) + " |")
                (folder / f"rt{i}.mcap").unlink()
        lat = [r["latency_ms"] for r in runs if r["outcome"] == "react"]
        print(f"\n{sum(r['outcome'] == 'react' for r in runs)} of {len(runs)} reacted; worker latency "
              f"median {pct(lat, 50):.1f} ms, max {max(lat, default=float('nan')):.1f} ms; swap in the loop "
              f"median {pct([r['swap_us'] for r in runs if r['outcome'] == 'react'], 50):.1f} us; missed "
              f"deadlines {np.mean([r['missed_win_pct'] for r in runs]):.1f} % in the windows, "
              f"{np.mean([r['missed_rest_pct'] for r in runs]):.1f} % elsewhere; least clearance "
              f"{min(r['clear_ref_mm'] for r in runs if r['outcome'] == 'react'):.1f} mm (reference), "
              f"{min(r['clear_tip_mm'] for r in runs if r['outcome'] == 'react'):.1f} mm (tip); "
              "switch interval "
              f"{(args.switch_interval_s if args.switch_interval_s is not None else _switch()) * 1e3:g} ms")
        print(f"\nmargin {MARGIN_TICKS} ticks (100 ms); window = request to k_s; the rest = every other tick "
              "of the same run. Machine: " + " ".join(os.uname()[2:3]) + f", {os.cpu_count()} CPUs, "
              f"load {os.getloadavg()[0]:.1f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
