"""Control-loop benchmark of the reflexd daemon: the real :class:`Runner` on the
simulated arm and EMG, timed by its own pacer.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/loop.py [--quick] [--duration-s S]

1. A skill is learned once from the simulated demonstrator (3 trials per
   condition, seed 0) and saved to a temporary folder.
2. ``realtime``: ``--duration-s`` (60 s; 10 s with ``--quick``) at 1 kHz with
   the MCAP log on, the control socket on and a client process asking
   ``status`` ``--socket-rate-hz`` times a second (50), in the daemon's default
   realtime configuration (``--no-fifo``, ``--no-lock-memory``,
   ``--no-idle-poll`` and ``--cpu`` change it), so the loop shares the
   GIL with a busy socket thread (the client is another program, as ``reflexd
   status`` is, so it does not take the daemon's GIL). Reported from
   the pacer: period error (lateness of each tick's wake-up after its absolute
   deadline) p50/p99/p99.9/max and the worst stall, missed deadlines (ticks
   skipped), tick cost (wake-up to the end of the tick's work), log drops,
   the socket's replies, and which realtime steps the OS granted. The
   supervisor's ``max_consecutive_overruns`` is raised to ``--overrun-limit``
   (1000) so that one long stall does not fault the run and end the
   measurement early; the stalls the daemon's default limit would have
   tripped on are counted from the log's ``/loop/timing`` instead.
3. ``lockstep``: ``--lockstep-s`` of simulated time (10 s) as fast as it
   goes, ``--repeats`` times (3) with the log on (the writer is waited for,
   never dropped) and as often without; ticks per second of wall time over
   the loop (set-up excluded), the best and the median of the repeats (the
   machine is shared: the best is the least disturbed).
4. ``stages``: lockstep runs with the log on, instrumented from this script
   (the daemon's code is not changed): the methods the tick calls are
   replaced, for the run only, by a shim that times each call with
   ``perf_counter_ns``. One run times :meth:`Tick.step` and the log
   hand-off alone (the controller tick is the step's time less the arm's
   write, which the tick itself measures; its goal excludes the hand-off,
   shown beside it), the other every stage: arm read, EMG
   poll, the two reference steppers, the joint reference, the law, the
   supervisor, the write (its ``check_torque``, which reads 0 where the
   simulated arm's compiled write makes the acceptance test itself, and
   PyBullet's three calls, the motor command, the step and the joint-state
   read, also on lines of their own), the log hand-off, and the rest of :meth:`Tick.step` (the glue
   and the record). Each stage is summed per tick (two stepper calls a tick), p50 and
   p99 over the ticks; a shim adds about ``shim overhead`` to every stage it
   wraps, which is why the controller tick comes from the run with one shim.
   ``--repeats`` runs of each, figures from the run with the lowest p50.

The task is the paper's scenario: start (4, 6, 0.5) cm, goal (18, 4, 0.5) cm,
obstacle (10, 5, 4) cm, strategy left-forward. Every run asks for a hold of the
goal as long as its duration (``run.hold_s``; ``run.duration_s`` alone only bounds a
run, which would end with the 3.5 s task), so it lasts exactly ``run.duration_s``'s
ticks (about 3.5 s of movement, then the goal held), then ramps to a stop.

5. ``--live`` (instead of the above): realtime runs of ``--duration-s`` with the
   log on, ``--repeats`` times each, alternating: without the live view, with it
   and no client, and with a client in a process of its own that subscribes to
   every channel (``reflexd run --live``; the client counts what it receives).
   Reported per variant: missed deadlines (best and median of the repeats),
   period error p99, log drops, and the messages the client received.

Prints a Markdown table ``metric | value | goal``, the stage table
``stage | p50 | p99 | goal`` and lines on the machine and the realtime steps
(``--lockstep-only``: the lockstep runs and the stage table only). A
benchmark, not a test: it exits 0 whatever the figures (1 only if a run
fails).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import multiprocessing  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from importlib import metadata  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from reflexd.daemon.cli.progress import progress
from reflexd.daemon.config.root import Config
from reflexd.daemon.control.client import request
from reflexd.daemon.control.protocol import ControlSocketError, DaemonNotRunning
from reflexd.daemon.loop import tick as tick_module  # noqa: E402
from reflexd.daemon.loop.runner import Runner, RunResult  # noqa: E402
from reflexd.daemon.recording.learn import learn_from_trials  # noqa: E402
from reflexd.daemon.runlog.logger import Logger  # noqa: E402
from reflexd.daemon.safety.supervisor import Supervisor  # noqa: E402
from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.drivers import arm as arm_module  # noqa: E402
from reflexd.sim_backend import arm as sim_arm_module  # noqa: E402
from reflexd.sim_backend.arm import SimArm  # noqa: E402
from reflexd.sim_backend.demonstrator.trials import synthesize  # noqa: E402
from reflexd.skills.impedance import TdeImpedanceLaw  # noqa: E402
from reflexd.skills.joint_reference import JointReference  # noqa: E402
from reflexd.skills.skillfile import save_skill  # noqa: E402
from reflexd.skills.zoh import DMPStepper  # noqa: E402

RATE_HZ = 1000.0
TASK = {"task.start_cm": (4.0, 6.0, 0.5), "task.goal_cm": (18.0, 4.0, 0.5),
        "task.obstacle_cm": (10.0, 5.0, 4.0), "task.strategy": "left-forward"}
GOAL_P99_US = 200.0
GOAL_MISSED_PCT = 0.1
GOAL_LOCKSTEP_TPS = 10000.0
GOAL_CONTROLLER_P50_US = 40.0
GOAL_CONTROLLER_P99_US = 100.0
GOAL_WRITE_P50_US = 20.0
GOAL_TICK_COST_US = 100.0
DEFAULT_OVERRUN_LIMIT = SupervisorConfig().max_consecutive_overruns


class StatusHammer:
    """Asks the daemon's ``status`` over the control socket at a fixed rate (one
    connection per request, as ``reflexd status`` does) until stopped, from a
    process of its own: a client is another program, so its Python must not take
    the daemon's interpreter lock (a thread here did, and its GIL holds delayed
    the loop). After :meth:`stop`: ``latencies_s``, ``errors`` (by exception
    name), ``not_up`` (requests before the server was up or after it closed)."""

    def __init__(self, path: Path, rate_hz: float) -> None:
        self.path = path
        self.period_s = 1.0 / rate_hz
        ctx = multiprocessing.get_context("fork")  # before the run: no threads to copy yet
        self._stop = ctx.Event()
        self._results, child = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=self._run, args=(child,), name="status-hammer", daemon=True)
        self.latencies_s: list[float] = []
        self.errors: dict[str, int] = {}
        self.not_up = 0

    def start(self) -> None:
        self._proc.start()

    def _run(self, out) -> None:
        latencies: list[float] = []
        errors: dict[str, int] = {}
        not_up = 0
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.period_s
            t = time.monotonic()
            try:
                request(self.path, "status", timeout_s=1.0)
                latencies.append(time.monotonic() - t)
            except DaemonNotRunning:
                not_up += 1  # before the server is up, or after it closed
            except ControlSocketError as exc:
                name = f"{type(exc).__name__} '{str(exc)[:60]}'"
                errors[name] = errors.get(name, 0) + 1
            delay = next_t - time.monotonic()
            if delay < 0:  # fell behind: keep the rate, do not burst
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))
        out.send((latencies, errors, not_up))

    def stop(self) -> None:
        self._stop.set()
        if self._results.poll(10.0):
            self.latencies_s, self.errors, self.not_up = self._results.recv()
        else:
            self.errors["NoReport"] = 1
        self._proc.join(5.0)


def _print_table(header: tuple[str, ...], rule: str, rows) -> None:
    """A markdown table of ``rows`` (tuples of cells), then a blank line."""
    print("| " + " | ".join(header) + " |")
    print(rule)
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print()


def _failures(errors: dict[str, int]) -> str:
    """`` (Name: n, ...)`` of the failed requests by exception, or nothing."""
    return " (" + ", ".join(f"{k}: {v}" for k, v in sorted(errors.items())) + ")" if errors else ""


def learn_skill(folder: Path) -> Path:
    skill = learn_from_trials(synthesize(trials_per_condition=3, seed=0))
    return save_skill(skill, folder / "skill.json")


def config(skill_path: Path, **over: object) -> Config:
    # the benchmark's stops latch next to its skill, never in the user's state directory
    base = {"run.skill": str(skill_path), "run.arm": "sim", "run.emg": "sim",
            "run.rate_hz": RATE_HZ, "run.state_dir": str(skill_path.parent / "state"), **TASK}
    return Config().with_overrides(**(base | over))


def realtime_run(skill_path: Path, folder: Path, args: argparse.Namespace
                 ) -> tuple[RunResult, StatusHammer, float]:
    sock = folder / "reflexd.sock"
    cfg = config(skill_path, **{"run.clock": "realtime", "run.duration_s": args.duration_s,
                                "run.hold_s": args.duration_s,  # the duration bounds the hold
                                "run.pacing": args.pacing, "run.spin_margin_us": args.spin_margin_us,
                                "run.log": str(folder / "realtime.mcap"),
                                "run.socket": str(sock),
                                # the daemon's own default ("auto") unless --cpu names one
                                **({} if args.cpu is None else {"run.realtime_cpu": args.cpu}),
                                "run.lock_memory": not args.no_lock_memory,
                                "run.realtime_fifo_priority": None if args.no_fifo else 80,
                                "run.idle_poll": not args.no_idle_poll,
                                "supervisor.max_consecutive_overruns": args.overrun_limit,
                                # nor does a bad second: the measurement runs its full length
                                "supervisor.max_overrun_fraction": 1.0})
    # started before the run, as a process of its own (the loop's SCHED_FIFO and
    # pinning are set on the loop's thread only)
    hammer = StatusHammer(sock, args.socket_rate_hz)
    hammer.start()
    t = time.monotonic()
    try:
        result = Runner(cfg, serve_socket=True).run()
    finally:
        hammer.stop()
    return result, hammer, time.monotonic() - t


def lockstep_run(skill_path: Path, folder: Path, duration_s: float, log: bool,
                 name: str = "lockstep.mcap") -> RunResult:
    over: dict[str, object] = {"run.clock": "lockstep", "run.duration_s": duration_s,
                               "run.hold_s": duration_s}  # the full duration, the goal held after the task
    if log:
        over["run.log"] = str(folder / name)
        over["run.log_overwrite"] = True
    return Runner(config(skill_path, **over), serve_socket=False).run()


#: (stage name, owner, attribute): what the stage run times; the owner's
#: attribute is replaced by a timing shim for the run. The two reference
#: steppers are both DMPStepper.step (summed per tick).
STAGES = (
    ("arm read", SimArm, "read"),
    ("EMG poll", tick_module.EmgInput, "poll"),
    ("reference steppers (2)", DMPStepper, "step"),
    ("joint reference", JointReference, "step_rows"),
    ("law", TdeImpedanceLaw, "step"),
    ("supervisor check", Supervisor, "check"),
    ("write (check_torque + PyBullet)", SimArm, "write"),
    ("check_torque (in the write)", arm_module, "check_torque"),
    ("log hand-off (Logger.put)", Logger, "put"),
)
#: PyBullet's functions the simulated arm's write calls, timed as one stage (summed
#: per tick): the part of the write that is PyBullet's own
PYBULLET_STAGE = "PyBullet's three calls (motor command, step, state read; in the write)"
PYBULLET_CALLS = ("setJointMotorControlArray", "stepSimulation", "getJointStates")
#: stages called inside Tick.step (the rest of Tick.step is its glue and the record)
IN_STEP = ("arm read", "EMG poll", "reference steppers (2)", "joint reference", "law", "supervisor check",
           "write (check_torque + PyBullet)")


class StageClock:
    """Timing shims for a lockstep run: :meth:`patch` replaces ``owner.name`` by
    a wrapper adding each call's ``perf_counter_ns`` time to its stage, and
    :meth:`Tick.step`'s wrapper closes the tick (every stage's sum goes into its
    list, with the step's own time and the write the tick measured).
    :meth:`restore` puts every original back. Single-threaded (the loop's)."""

    def __init__(self) -> None:
        self.acc: dict[str, int] = {}
        self.ticks: dict[str, list[int]] = {"Tick.step": [], "tick write_ns": []}
        self._saved: list[tuple[object, str, object, bool]] = []

    def patch(self, owner: object, name: str, stage: str) -> None:
        original = getattr(owner, name)
        had = name in vars(owner)
        acc = self.acc
        acc[stage] = 0
        self.ticks[stage] = []
        clock = time.perf_counter_ns

        def shim(*args, **kwargs):
            t0 = clock()
            try:
                return original(*args, **kwargs)
            finally:
                acc[stage] += clock() - t0

        setattr(owner, name, shim)
        self._saved.append((owner, name, vars(owner)[name] if had else None, had))

    def patch_step(self) -> None:
        original = tick_module.Tick.step
        acc, ticks, clock = self.acc, self.ticks, time.perf_counter_ns
        steps, writes = ticks["Tick.step"], ticks["tick write_ns"]

        def step(tick, *args, **kwargs):
            t0 = clock()
            rec = original(tick, *args, **kwargs)
            steps.append(clock() - t0)
            writes.append(rec.write_ns)
            for stage in acc:
                ticks[stage].append(acc[stage])
                acc[stage] = 0
            return rec

        self._saved.append((tick_module.Tick, "step", original, True))
        tick_module.Tick.step = step

    def restore(self) -> None:
        for owner, name, original, had in reversed(self._saved):
            if had:
                setattr(owner, name, original)
            else:
                delattr(owner, name)
        self._saved.clear()

    def arrays(self) -> dict[str, np.ndarray]:
        """Per-tick ns of each stage (the first 100 ticks, the warm-up, dropped)."""
        return {k: np.asarray(v[100:], dtype=np.int64) for k, v in self.ticks.items()}


def shim_overhead_ns() -> float:
    """The median cost a timing shim adds to a call (a shimmed no-op against the bare one), ns."""
    class Probe:
        def f(self) -> None:
            return None

    probe = Probe()
    bare = []
    for _ in range(20000):
        t0 = time.perf_counter_ns()
        probe.f()
        bare.append(time.perf_counter_ns() - t0)
    sc = StageClock()
    sc.patch(Probe, "f", "probe")
    shimmed = []
    try:
        for _ in range(20000):
            t0 = time.perf_counter_ns()
            probe.f()
            shimmed.append(time.perf_counter_ns() - t0)
    finally:
        sc.restore()
    return float(np.median(shimmed) - np.median(bare))


def staged_run(skill_path: Path, folder: Path, duration_s: float, every_stage: bool) -> dict[str, np.ndarray]:
    """A lockstep run with the log on, timed by shims (:class:`StageClock`): every
    stage, or Tick.step and the log hand-off only. Returns the per-tick ns."""
    sc = StageClock()
    if every_stage:
        for stage, owner, name in STAGES:
            sc.patch(owner, name, stage)
        for name in PYBULLET_CALLS:  # on the module: the arm takes them when it opens
            sc.patch(sim_arm_module.p, name, PYBULLET_STAGE)
    else:
        sc.patch(Logger, "put", "log hand-off (Logger.put)")
    sc.patch_step()
    try:
        result = lockstep_run(skill_path, folder, duration_s, log=True, name="staged.mcap")
    finally:
        sc.restore()
    if result.failed:
        raise RuntimeError(f"the staged lockstep run ended {result.state.value}: {result.reason}")
    return sc.arrays()


def stage_rows(per_run: list[dict[str, np.ndarray]], controller_runs: list[dict[str, np.ndarray]],
               shim_ns: float) -> list[tuple[str, str, str, str]]:
    """``stage | p50 | p99 | goal``: the stages from the every-stage run with the lowest
    Tick.step p50, the controller tick from the one-shim run with the lowest p50."""
    def q(a: np.ndarray, p: float) -> float:
        return float(np.percentile(a, p)) / 1e3 if a.size else float("nan")

    ctrl = [run["Tick.step"] - run["tick write_ns"] for run in controller_runs]
    best_c = min(range(len(ctrl)), key=lambda i: q(ctrl[i], 50))
    c, cr = ctrl[best_c], controller_runs[best_c]
    c50, c99 = q(c, 50), q(c, 99)
    w50 = q(cr["tick write_ns"], 50)
    with_put = c + cr["log hand-off (Logger.put)"]
    rows = [("controller tick (Tick.step less the write: read, EMG, steppers, joint reference, law, "
             "supervisor, record; one shim)", f"{c50:.1f} µs", f"{c99:.1f} µs",
             f"p50 {check(c50 <= GOAL_CONTROLLER_P50_US, f'≤ {GOAL_CONTROLLER_P50_US:g} µs')}, "
             f"p99 {check(c99 <= GOAL_CONTROLLER_P99_US, f'≤ {GOAL_CONTROLLER_P99_US:g} µs')}"),
            ("controller tick, each repeat", ", ".join(f"{q(x, 50):.1f}" for x in ctrl) + " µs",
             ", ".join(f"{q(x, 99):.1f}" for x in ctrl) + " µs", "—"),
            ("controller tick plus the log hand-off (Logger.put)", f"{q(with_put, 50):.1f} µs",
             f"{q(with_put, 99):.1f} µs", "—"),
            ("write as the tick measures it (one shim)", f"{w50:.1f} µs",
             f"{q(cr['tick write_ns'], 99):.1f} µs",
             check(w50 <= GOAL_WRITE_P50_US, f"p50 ≤ {GOAL_WRITE_P50_US:g} µs"))]
    best = min(per_run, key=lambda run: q(run["Tick.step"], 50))
    rest = best["Tick.step"] - sum(best[s] for s in IN_STEP)
    for stage in (*(s for s, _, _ in STAGES), PYBULLET_STAGE):
        rows.append((stage, f"{q(best[stage], 50):.1f} µs", f"{q(best[stage], 99):.1f} µs", "—"))
    rows.append(("rest of Tick.step (glue, record)", f"{q(rest, 50):.1f} µs", f"{q(rest, 99):.1f} µs",
                 "—"))
    rows.append(("Tick.step, every stage shimmed", f"{q(best['Tick.step'], 50):.1f} µs",
                 f"{q(best['Tick.step'], 99):.1f} µs", "—"))
    rows.append(("shim overhead per wrapped call (median)", f"{shim_ns / 1e3:.2f} µs", "—", "—"))
    return rows


def stalls_from_log(files: list[Path]) -> np.ndarray:
    """Ticks skipped before each served tick, from the run log's ``/loop/timing``
    (the tick index jumps by skipped + 1)."""
    ks = []
    for path in files:
        with open(path, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=["/loop/timing"]):
                ks.append(json.loads(message.data)["k"])
    return np.diff(np.array(ks, dtype=np.int64)) - 1 if len(ks) > 1 else np.zeros(0, dtype=np.int64)


def machine(load_before: str) -> str:
    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    try:
        pybullet = metadata.version("pybullet")
    except metadata.PackageNotFoundError:
        pybullet = "?"
    user = "root" if hasattr(os, "geteuid") and os.geteuid() == 0 else "non-root"
    return (f"Machine: {model}, {os.cpu_count()} logical CPUs ({usable} usable), "
            f"{platform.system()} {platform.release()} ({platform.version()}), "
            f"Python {platform.python_version()}, numpy {np.__version__}, pybullet {pybullet}, {user}; "
            f"load average before the runs {load_before}")


def us(ns: float) -> str:
    return f"{ns / 1e3:.1f} µs"


def check(ok: bool, goal: str) -> str:
    return f"{goal} ({'met' if ok else 'MISSED'})"


def pct(values_s: list[float], q: float) -> float:
    return float(np.percentile(values_s, q)) if values_s else float("nan")


def realtime_rows(rt: RunResult, rt_wall_s: float, hammer: StatusHammer,
                  args: argparse.Namespace) -> list[tuple[str, str, str]]:
    t = rt.timing
    served = int(t["ticks"])
    missed = int(t["missed_ticks"])
    missed_pct = 100.0 * float(t["missed_fraction"])
    steps = t["realtime"]
    log_bytes = sum(p.stat().st_size for p in rt.log_files if p.exists())
    skipped = stalls_from_log(rt.log_files)
    rows = [
        ("realtime run", f"{args.duration_s:g} s at {RATE_HZ:g} Hz, pacing {args.pacing}"
                         + (f" (margin {args.spin_margin_us:g} µs)" if args.pacing == "spin" else "") + ": "
                         f"{served} ticks in {rt_wall_s:.1f} s, ended {rt.state.value} ({rt.reason})", "—"),
        ("period error p50", us(t["lateness_p50_ns"]), "—"),
        ("period error p99", us(t["lateness_p99_ns"]),
         check(t["lateness_p99_ns"] <= GOAL_P99_US * 1e3, f"≤ {GOAL_P99_US:g} µs")),
        ("period error p99.9", us(t["lateness_p999_ns"]), "—"),
        ("period error max (served ticks)", us(t["lateness_max_ns"]), "—"),
        ("worst stall (skipped periods included)", us(t["stall_max_ns"]), "—"),
        (f"stalls skipping > {DEFAULT_OVERRUN_LIMIT} ticks (trip the default supervisor)",
         f"{int(np.sum(skipped > DEFAULT_OVERRUN_LIMIT))} (skipping 1: {int(np.sum(skipped == 1))}, "
         f"2-{DEFAULT_OVERRUN_LIMIT}: {int(np.sum((skipped >= 2) & (skipped <= DEFAULT_OVERRUN_LIMIT)))}; "
         f"overrun limit here {args.overrun_limit})", "—"),
        ("missed deadlines", f"{missed} ({missed_pct:.3f} %) in {t['overruns']} overrun(s), "
                             f"longest streak {t['max_overrun_streak']}",
         check(missed_pct <= GOAL_MISSED_PCT, f"≤ {GOAL_MISSED_PCT:g} %")),
        ("tick cost p50 / p99", f"{us(t['tick_cost_p50_ns'])} / {us(t['tick_cost_p99_ns'])}",
         check(t["tick_cost_p50_ns"] <= GOAL_TICK_COST_US * 1e3, f"p50 ≤ {GOAL_TICK_COST_US:g} µs")),
        ("tick cost p99.9 / max", f"{us(t['tick_cost_p999_ns'])} / {us(t['tick_cost_max_ns'])}", "—"),
        ("log queue drops", str(rt.log_drops), check(rt.log_drops == 0, "0")),
        ("log written", f"{log_bytes / 1e6:.1f} MB in {len(rt.log_files)} file(s)", "—"),
        ("socket status requests (a client process)",
         f"{len(hammer.latencies_s)} answered at {args.socket_rate_hz:g}/s, "
         f"{sum(hammer.errors.values())} failed{_failures(hammer.errors)}; "
         f"reply p50 {pct(hammer.latencies_s, 50) * 1e3:.2f} ms, "
         f"p99 {pct(hammer.latencies_s, 99) * 1e3:.2f} ms",
         check(not hammer.errors, "no failures")),
        ("SCHED_FIFO / mlockall / idle CPUs polled",
         f"{steps['sched_fifo']['status']} / {steps['lock_memory']['status']} / "
         f"{steps['idle_poll']['status'] if 'idle_poll' in steps else 'not requested'}", "—"),
    ]
    return rows


def ticks_per_s(r: RunResult) -> float:
    return r.timing["ticks"] / (r.timing["loop_wall_ns"] * 1e-9)


def lockstep_rows(ls_log: list[RunResult], ls_nolog: list[RunResult]) -> list[tuple[str, str, str]]:
    """Ticks/s of the lockstep repeats: the best (its tick cost beside it) and the median."""
    rows = []
    for name, runs in (("log on", ls_log), ("no log", ls_nolog)):
        tps = [ticks_per_s(r) for r in runs]
        best = runs[int(np.argmax(tps))]
        lt = best.timing
        goal = "—" if name != "log on" else check(max(tps) >= GOAL_LOCKSTEP_TPS,
                                                   f"≥ {GOAL_LOCKSTEP_TPS:g}")
        rows.append((f"lockstep ticks/s ({name}), best / median of {len(runs)}",
                     f"{max(tps):,.0f} / {float(np.median(tps)):,.0f} (best: {lt['ticks']} ticks in "
                     f"{lt['loop_wall_ns'] * 1e-9:.2f} s; tick cost p50 {us(lt['tick_cost_p50_ns'])}, "
                     f"p99 {us(lt['tick_cost_p99_ns'])})", goal))
    return rows


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def live_client(port: int) -> int:
    """The benchmark's viewer (``--live-client PORT``, a process of its own): connects
    when the run's server is up, subscribes to every channel, reads until the server
    closes, then prints ``{topic: messages}`` as JSON."""
    import struct

    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    deadline = time.monotonic() + 60
    while True:
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"],
                         compression=None, max_size=None, open_timeout=5)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    subs: dict[int, str] = {}
    counts: dict[str, int] = {}
    with ws:
        while True:
            try:
                m = ws.recv()
            except ConnectionClosed:
                break
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    new = []
                    for c in d["channels"]:
                        subs[len(subs) + 1] = c["topic"]
                        new.append({"id": len(subs), "channelId": c["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            topic = subs[struct.unpack_from("<I", m, 1)[0]]
            counts[topic] = counts.get(topic, 0) + 1
    print(json.dumps(counts))
    return 0


def live_runs(skill_path: Path, folder: Path, args: argparse.Namespace) -> list[tuple[str, str, str]]:
    """Realtime runs without the live view, with it, and with a subscribed client (alternating)."""
    import subprocess

    variants = ("no live view", "live view, no client", "live view, a client subscribed to all")
    results: dict[str, list[RunResult]] = {v: [] for v in variants}
    received: list[dict[str, int]] = []
    for _ in range(args.repeats):
        for v in variants:
            port = free_port()
            over = {"run.clock": "realtime", "run.duration_s": args.duration_s, "run.pacing": args.pacing,
                    "run.hold_s": args.duration_s,  # the full duration: the goal held after the task
                    "run.spin_margin_us": args.spin_margin_us, "run.log": str(folder / "live.mcap"),
                    "run.log_overwrite": True,
                    **({} if args.cpu is None else {"run.realtime_cpu": args.cpu}),
                    "run.lock_memory": not args.no_lock_memory,
                    "run.realtime_fifo_priority": None if args.no_fifo else 80,
                    "run.idle_poll": not args.no_idle_poll,
                    "supervisor.max_consecutive_overruns": args.overrun_limit,
                    "supervisor.max_overrun_fraction": 1.0}
            if v != variants[0]:
                over["live.address"] = f"127.0.0.1:{port}"
            client = None
            if v == variants[2]:
                client = subprocess.Popen([sys.executable, __file__, "--live-client", str(port)],
                                          stdout=subprocess.PIPE, text=True)
            print(f"  {v} ...", file=sys.stderr, flush=True)
            results[v].append(Runner(config(skill_path, **over), serve_socket=False).run())
            if client is not None:
                out, _ = client.communicate(timeout=60)
                received.append(json.loads(out.strip().splitlines()[-1]))
    rows = []
    for v in variants:
        runs = results[v]
        missed = [100.0 * float(r.timing["missed_fraction"]) for r in runs]
        p99 = [float(r.timing["lateness_p99_ns"]) for r in runs]
        rows.append((f"{v}: missed deadlines, best / median of {len(runs)}",
                     f"{min(missed):.3f} % / {float(np.median(missed)):.3f} %; period error p99 best "
                     f"{us(min(p99))}, median {us(float(np.median(p99)))}; log drops "
                     f"{max(r.log_drops for r in runs)}", check(min(missed) <= GOAL_MISSED_PCT,
                                                                 f"≤ {GOAL_MISSED_PCT:g} %")))
    if received:
        arm = [c.get("/arm/state", 0) for c in received]
        ticks = [int(r.timing["ticks"]) for r in results[variants[2]]]
        rows.append(("client received (per run)", f"/arm/state {min(arm)}-{max(arm)} of "
                     f"{min(ticks)}-{max(ticks)} ticks; /tf {min(c.get('/tf', 0) for c in received)}; "
                     f"all topics {min(sum(c.values()) for c in received)} messages at least", "—"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a 10 s realtime run (and 5 s lockstep)")
    ap.add_argument("--duration-s", type=float, default=None, help="realtime run length, s (60)")
    ap.add_argument("--lockstep-s", type=float, default=None, help="lockstep simulated time, s (10)")
    ap.add_argument("--socket-rate-hz", type=float, default=50.0, help="status requests per second (50)")
    ap.add_argument("--pacing", choices=("sleep", "spin"), default="sleep", help="realtime pacing (sleep)")
    ap.add_argument("--spin-margin-us", type=float, default=200.0,
                    help="with --pacing spin: busy-wait this long before each deadline, us (200)")
    ap.add_argument("--no-fifo", action="store_true",
                    help="default scheduling instead of SCHED_FIFO (run.realtime_fifo_priority = none)")
    ap.add_argument("--no-idle-poll", action="store_true",
                    help="let idle CPUs sleep (run.idle_poll = false)")
    ap.add_argument("--no-lock-memory", action="store_true",
                    help="do not ask for mlockall (run.lock_memory = false)")
    ap.add_argument("--cpu", default=None, type=lambda v: "none" if v == "none" else int(v),
                    help="pin the loop's thread to this CPU, or 'none' (the daemon's default: "
                         "run.realtime_cpu = \"auto\", the last CPU)")
    ap.add_argument("--overrun-limit", type=int, default=1000,
                    help="supervisor.max_consecutive_overruns of the realtime run (1000, so a stall "
                         f"does not end the measurement; the daemon's default is {DEFAULT_OVERRUN_LIMIT})")
    ap.add_argument("--repeats", type=int, default=3,
                    help="lockstep runs of each kind (best and median reported; 3)")
    ap.add_argument("--lockstep-only", action="store_true",
                    help="skip the realtime run: the lockstep runs and the stage table only")
    ap.add_argument("--live", action="store_true",
                    help="only the live view's runs: missed deadlines without it, with it, with a client")
    ap.add_argument("--live-client", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.live_client is not None:
        return live_client(args.live_client)
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    if args.duration_s is None:
        args.duration_s = 10.0 if args.quick else 60.0
    if args.lockstep_s is None:
        args.lockstep_s = 5.0 if args.quick else 10.0
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    load_before = " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"

    with tempfile.TemporaryDirectory(prefix="reflexd-bench-") as tmp:
        folder = Path(tmp)
        t = time.monotonic()
        print("learning the skill ...", file=sys.stderr, flush=True)
        skill_path = learn_skill(folder)
        print(f"  {time.monotonic() - t:.1f} s", file=sys.stderr, flush=True)
        rows: list[tuple[str, str, str]] = []
        rt = None
        if args.live:
            print(f"live view runs of {args.duration_s:g} s, {args.repeats} of each ...", file=sys.stderr,
                  flush=True)
            _print_table(("metric", "value", "goal"), "|---|---|---|", live_runs(skill_path, folder, args))
            print(machine(load_before))
            return 0
        if not args.lockstep_only:
            print(f"realtime run of {args.duration_s:g} s ...", file=sys.stderr, flush=True)
            rt, hammer, rt_wall_s = realtime_run(skill_path, folder, args)
            rows += realtime_rows(rt, rt_wall_s, hammer, args)
        print(f"lockstep runs of {args.lockstep_s:g} s, {args.repeats} of each ...", file=sys.stderr,
              flush=True)
        ls_log, ls_nolog = [], []
        for _ in progress(range(args.repeats), desc="lockstep runs", unit="pair"):
            ls_log.append(lockstep_run(skill_path, folder, args.lockstep_s, log=True))
            ls_nolog.append(lockstep_run(skill_path, folder, args.lockstep_s, log=False))
        rows += lockstep_rows(ls_log, ls_nolog)
        print("staged lockstep runs ...", file=sys.stderr, flush=True)
        controller_runs = [staged_run(skill_path, folder, args.lockstep_s, every_stage=False)
                           for _ in progress(range(args.repeats), desc="one shim", unit="run")]
        stage_runs = [staged_run(skill_path, folder, args.lockstep_s, every_stage=True)
                      for _ in progress(range(args.repeats), desc="every stage", unit="run")]
        stages = stage_rows(stage_runs, controller_runs, shim_overhead_ns())

    _print_table(("metric", "value", "goal"), "|---|---|---|", rows)
    print(f"Stages of the lockstep tick, log on ({args.lockstep_s:g} s of simulated time, "
          "p50 / p99 per tick, "
          f"{args.repeats} repeats; OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}):")
    print()
    _print_table(("stage", "p50", "p99", "goal"), "|---|---:|---:|---|", stages)
    print(machine(load_before))
    if rt is not None:
        steps = rt.timing["realtime"]
        print("Realtime steps: " + "; ".join(
            f"{name} {s['status']}" + (f" ({s['detail']})" if s["detail"] else "")
            for name, s in steps.items()))
    failed = [r for r in ([rt] if rt is not None else []) + ls_log + ls_nolog if r.failed]
    for r in failed:
        print(f"run ended {r.state.value}: {r.reason}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
