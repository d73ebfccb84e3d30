"""``reflexd replay LOG.mcap [--compare] [--skill SKILL] [--tolerance NM]``: the command
around :func:`~reflexd.daemon.loop.replay.replay_run`, which reruns the controller on a
run log's inputs and compares its commands with the logged ones.

The tolerance of ``--compare`` follows the machine facts unless ``--tolerance``
names one: when the log's facts (CPU, OpenBLAS core, numpy SIMD, library versions)
match this machine's, the commands must be bit-identical; when they differ, or the
log records none, they are compared within
:data:`~reflexd.daemon.loop.replay.CROSS_MACHINE_TOLERANCE_NM` (1e-9 N m), and the
report says why ("recorded on ..., replayed on ...", and which facts differ).

Exit status: 0 when the replay ran (with ``--compare``: and its commands are within
the tolerance of the logged ones for every logged tick); 1 with ``--compare``
otherwise. A file that is not a run log ends in ``reflexd: error: FILE: ...``
(status 2, from the CLI's error handling).

A served log (``reflexd run --serve``) is replayed in serve mode: its tasks and
skill loads at their logged ticks, each task with the skill its ``task started``
event names (:mod:`reflexd.daemon.loop.replay`). ``--skill`` replaces the run's
own skill (the one it started with, and every task that used it); skills loaded
over the socket come from their ``skills/<sha256>.json`` attachments.
"""

from __future__ import annotations

import argparse
import math
import sys

from reflexd.daemon.loop.replay import ReplayResult, replay_run

__all__ = ["cmd_replay", "register"]


def _tolerance(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0 (N m), got {text!r}") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a number >= 0 (N m), got {text!r}")
    return v


def cmd_replay(args: argparse.Namespace) -> int:
    """Handler of ``reflexd replay``: run :func:`replay_run`, print the report; the exit
    status as the module docstring says. Errors propagate to the CLI's handler."""
    r = replay_run(args.log, skill=args.skill)
    print(f"replayed {r.files[0]}: {r.ticks_replayed} of {r.ticks_logged} logged ticks in lockstep"
          f"{', serving its logged tasks,' if r.served else ''} "
          f"with the skill from {r.skill_source} (sha256 {r.skill_sha256[:12]}); "
          f"replay ended: {r.end}")
    for n in r.notes:
        print(f"note: {n}")
    if not r.skill_matches:
        logged = r.logged_skill_sha256
        print(f"reflexd: warning: skill hash mismatch: the log was recorded with sha256 "
              f"{logged if logged else '(none recorded)'}, the replay used {r.skill_sha256}",
              file=sys.stderr)
    if not args.compare:
        return 0
    tolerance = _machine_note(r) if args.tolerance is None else args.tolerance
    print()
    print("| joint | max abs diff tau (N m) | at tick | t (s) |")
    print("|---:|---:|---:|---:|")
    for j in range(3):
        k, t = r.max_diff_tick[j], r.max_diff_t_s[j]
        print(f"| {j + 1} | {float(r.max_abs_diff_nm[j])!r} | {'-' if k is None else k} | "
              f"{'-' if t is None else f'{t:.6f}'} |")
    ok = r.identical(tolerance)
    what = "bit-identical" if tolerance == 0 else f"within {tolerance!r} N m"
    verdict = what if ok else ("DIFFERENT" if r.ticks_match else "DIFFERENT (tick counts differ)")
    if not ok and tolerance == 0 and r.facts_match:
        verdict += " (the machine facts match: bit-identity was due)"
    print(f"max |tau_new - tau_logged| = {r.max_diff_nm!r} N m over {r.commands_compared} of "
          f"{r.commands_logged} logged commands: {verdict}")
    return 0 if ok else 1


def _machine_note(r: ReplayResult) -> float:
    """Print what the machine facts mean for the comparison; returns the tolerance
    they call for, N m."""
    if r.facts_match:
        print(f"note: recorded and replayed on {r.replayed_on}: the machine facts match, "
              "so bit-identity is demanded")
    else:
        print(f"note: recorded on {r.recorded_on}, replayed on {r.replayed_on}; "
              f"differing: {'; '.join(r.fact_differences)}: compared within "
              f"{r.default_tolerance_nm!r} N m")
    return r.default_tolerance_nm


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``replay`` command to the CLI's subparsers; returns its parser (its
    handler, :func:`cmd_replay`, is set as ``func``)."""
    s = subparsers.add_parser(
        "replay", help="rerun the controller on a run log's inputs (lockstep, deterministic)",
        description="Rerun the controller in lockstep on the inputs of a run log "
                    "(reflexd run --log) with its logged config and skill; with --compare, "
                    "report the largest difference from the logged commands and exit 1 "
                    "unless it is within the tolerance: bit-identical when the log was "
                    "recorded on a machine with the same facts (CPU, OpenBLAS core, numpy "
                    "SIMD, library versions), else --tolerance or 1e-9 N m.")
    s.add_argument("log", help="run log (MCAP; the first file of a rotated log)")
    s.add_argument("--compare", action="store_true",
                   help="compare the new commands with the logged ones (exit 1 if they differ)")
    s.add_argument("--skill", help="skill file to use instead of the log's attachment (of a served "
                                   "log: instead of the run's own skill, not the ones loaded later)")
    s.add_argument("--tolerance", type=_tolerance, default=None, metavar="NM",
                   help="largest torque difference accepted by --compare, N m (default: 0, "
                        "bit-identical, when the log's machine facts match this machine's, "
                        "else 1e-9)")
    s.set_defaults(func=cmd_replay)
    return s
