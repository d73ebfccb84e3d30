"""``reflexd replay LOG.mcap [--compare] [--skill SKILL] [--tolerance NM]``: the command
around :func:`~reflexd.daemon.loop.replay.replay_run`, which reruns the controller on a
run log's inputs and compares its commands with the logged ones.

Exit status: 0 when the replay ran (with ``--compare``: and its commands are within
``--tolerance`` of the logged ones, default 0, i.e. bit-identical, for every logged
tick); 1 with ``--compare`` otherwise. A file that is not a run log ends in
``reflexd: error: FILE: ...`` (status 2, from the CLI's error handling).
"""

from __future__ import annotations

import argparse
import math
import sys

from reflexd.daemon.loop.replay import replay_run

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
    print(f"replayed {r.files[0]}: {r.ticks_replayed} of {r.ticks_logged} logged ticks in lockstep "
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
    print()
    print("| joint | max abs diff tau (N m) | at tick | t (s) |")
    print("|---:|---:|---:|---:|")
    for j in range(3):
        k, t = r.max_diff_tick[j], r.max_diff_t_s[j]
        print(f"| {j + 1} | {float(r.max_abs_diff_nm[j])!r} | {'-' if k is None else k} | "
              f"{'-' if t is None else f'{t:.6f}'} |")
    ok = r.identical(args.tolerance)
    what = "bit-identical" if args.tolerance == 0 else f"within {args.tolerance!r} N m"
    verdict = what if ok else ("DIFFERENT" if r.ticks_match else "DIFFERENT (tick counts differ)")
    print(f"max |tau_new - tau_logged| = {r.max_diff_nm!r} N m over {r.commands_compared} of "
          f"{r.commands_logged} logged commands: {verdict}")
    return 0 if ok else 1


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``replay`` command to the CLI's subparsers; returns its parser (its
    handler, :func:`cmd_replay`, is set as ``func``)."""
    s = subparsers.add_parser(
        "replay", help="rerun the controller on a run log's inputs (lockstep, deterministic)",
        description="Rerun the controller in lockstep on the inputs of a run log "
                    "(reflexd run --log) with its logged config and skill; with --compare, "
                    "report the largest difference from the logged commands and exit 1 "
                    "unless it is within --tolerance.")
    s.add_argument("log", help="run log (MCAP; the first file of a rotated log)")
    s.add_argument("--compare", action="store_true",
                   help="compare the new commands with the logged ones (exit 1 if they differ)")
    s.add_argument("--skill", help="skill file to use instead of the log's attachment")
    s.add_argument("--tolerance", type=_tolerance, default=0.0, metavar="NM",
                   help="largest torque difference accepted by --compare, N m (default 0: "
                        "bit-identical)")
    s.set_defaults(func=cmd_replay)
    return s
