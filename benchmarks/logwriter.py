"""The run log's two sides per tick: the control side's hand-off and the writer process's work.

Run::

    OPENBLAS_NUM_THREADS=1 python benchmarks/logwriter.py [--ticks N] [--repeats R] [--level L]

1. ``Logger.put`` against the five ``log_*`` calls it replaced (the same bytes,
   ``tests/daemon/test_logger_put.py``), on a logger whose pipe this process
   reads itself (no writer process, so no wake-up of another process: the
   packing and one ``os.write``).
2. The writer's work for the same byte stream, in this process: decoding the
   records and formatting their JSON (:class:`~reflexd.daemon.runlog.decode.Encoder`
   behind the writer's reader, into a sink that keeps nothing), then the whole
   pipeline into an MCAP file (chunking, zstd at ``--level``, default the
   writer's ``ZSTD_LEVEL``) as the writer process runs it, and the file's size
   per tick.

Where the writer's time goes (this 2-core machine, shared: the code before and
after in alternate runs, the best of each): 84 us a tick before (decode + JSON
42 us; mcap's ``Writer.add_message`` about 6 us a message; zstd level 3 about
11 us), about 50 us after (decode + JSON 34 us, of which about 26 us are
CPython's shortest float repr of the tick's 42 floats, the floor of a
faithful spelling in the standard library; messages, chunks, zstd level 1 and
the file about 16 us). The common tick is unpacked and formatted at once
(:meth:`~reflexd.daemon.runlog.decode.Encoder.encode_tick`) and its messages go
into the chunk through :class:`~reflexd.daemon.runlog.mcapfile.ChunkedWriter`
(one ``struct.pack`` each); zstd level 1 takes under half of level 3's time on
these digits and makes files no larger (the last row; ``--level 3`` for the
other).

Ticks are ``--ticks`` (5000) records of random values, no EMG, no events (the
common tick). Each figure is the best of ``--repeats`` (5) passes, in us per
tick (the machine is shared: the best is the least disturbed). In lockstep with
the log on, the loop waits for the writer (``block_when_full``), so the writer's
per-tick time bounds the lockstep rate with the log whatever the tick costs.
A benchmark, not a test: it exits 0 whatever the figures.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import fcntl  # noqa: E402
import platform  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from reflexd.daemon.loop.tick import TickRecord  # noqa: E402
from reflexd.daemon.runlog import writer as writer_module  # noqa: E402
from reflexd.daemon.runlog.decode import Encoder  # noqa: E402
from reflexd.daemon.runlog.logger import Logger  # noqa: E402
from reflexd.daemon.runlog.records import SUPERVISOR_STATE_NAMES, StiffnessSource  # noqa: E402
from reflexd.daemon.safety.types import State  # noqa: E402
from reflexd.drivers.types import ArmState  # noqa: E402

T0_NS = 1_712_345_678_901_234_567


class _NoProc:
    pid = 0
    exitcode = None


def bare_logger() -> tuple[Logger, int]:
    """A Logger on a bare non-blocking pipe, and the pipe's (non-blocking) read end."""
    rfd, wfd = os.pipe()
    fcntl.fcntl(wfd, fcntl.F_SETPIPE_SZ, 1 << 20)
    os.set_blocking(wfd, False)
    os.set_blocking(rfd, False)
    return Logger(_NoProc(), wfd, None, Path("unused.mcap"), 1 << 20, 64 * 1024, False), rfd  # type: ignore[arg-type]


def records(n: int) -> list[TickRecord]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        rec = TickRecord()
        now = T0_NS + k * 1_000_000
        rec.k, rec.stamp_ns, rec.lateness_ns, rec.missed, rec.cost_ns = k, now, 1000, 0, 60_000
        rec.state = ArmState.trusted(now, rng.normal(size=3), rng.normal(size=3), rng.normal(size=3), 0,
                                     rng.normal(size=3) * 0.1)
        rec.reference[:] = rng.normal(size=(3, 3))
        rec.q_ref_rad[:] = rng.normal(size=3)
        for name in ("tau_unclamped_nm", "tau_e_hat_nm", "k_imp_nm_s_rad", "r_rad_s"):
            getattr(rec.terms, name)[:] = rng.normal(size=3)
        rec.tau_nm[:] = rng.normal(size=3)
        rec.stiffness, rec.activation, rec.source = 1.5, 0.25, StiffnessSource.EMG
        rec.supervisor_state = State.RUNNING
        out.append(rec)
    return out


def per_record_put(log: Logger, tick: TickRecord) -> bool:
    """The hand-off as five log_* calls (what Logger.put did before its single pack)."""
    now, s, t, ref = tick.stamp_ns, tick.state, tick.terms, tick.reference
    log.log_arm_state(now, s.q_rad, s.qd_rad_s, s.gimbal_rad, s.buttons, s.p_board_tool_m)
    log.log_command(now, tick.tau_nm, t.tau_unclamped_nm, t.tau_e_hat_nm, t.k_imp_nm_s_rad, t.r_rad_s,
                    t.saturated, 2)
    log.log_reference(now, ref[0], ref[1], ref[2], tick.q_ref_rad, tick.stiffness)
    log.log_stiffness(now, tick.stiffness, tick.activation, tick.source)
    log.log_timing(now, tick.k, tick.lateness_ns, tick.cost_ns, tick.missed)
    return log.flush_tick()


def time_handoff(recs: list[TickRecord], put, repeats: int) -> tuple[float, bytes]:
    """Best us per tick of ``put(log, rec)`` (the pipe read back after each), and one pass's bytes."""
    best, stream = float("inf"), b""
    for _ in range(repeats):
        log, rfd = bare_logger()
        chunks = []
        t0 = time.perf_counter_ns()
        for rec in recs:
            put(log, rec)
            chunks.append(os.read(rfd, 1 << 16))
        best = min(best, (time.perf_counter_ns() - t0) / len(recs) / 1e3)
        stream = b"".join(chunks)
        os.close(rfd)
        os.close(log._fd)
    return best, stream


class _NullSink:
    stopped = None
    invalid = 0
    control_drops = -1

    def add(self, *args, **kwargs) -> None:
        pass

    def add_tick(self, *args, **kwargs) -> None:
        pass


def writer_config(path: Path) -> writer_module.WriterConfig:
    return writer_module.WriterConfig(
        path=str(path), metadata={}, attachments={}, state_names=dict(enumerate(SUPERVISOR_STATE_NAMES)),
        t0_ns=0, rotate_bytes=None, rotate_s=None, chunk_bytes=256 * 1024, flush_interval_s=0.5, cpus=None,
        retain_bytes=None, min_free_bytes=None)


def time_writer(chunks: list[bytes], repeats: int, folder: Path) -> tuple[float, float, int]:
    """Best us per tick of the writer's decode + JSON alone and of its whole pipeline to
    MCAP, and the MCAP file's bytes."""
    encoder = Encoder(dict(enumerate(SUPERVISOR_STATE_NAMES)))
    decode, whole, size = float("inf"), float("inf"), 0
    for i in range(repeats):
        reader = writer_module._Reader(encoder, _NullSink())  # type: ignore[arg-type]
        t0 = time.perf_counter_ns()
        for c in chunks:
            reader.feed(c)
        decode = min(decode, (time.perf_counter_ns() - t0) / len(chunks) / 1e3)
        sink = writer_module._Sink(writer_config(folder / f"w{i}.mcap"))
        reader = writer_module._Reader(encoder, sink)
        t0 = time.perf_counter_ns()
        for c in chunks:
            reader.feed(c)
        sink.close("close")
        whole = min(whole, (time.perf_counter_ns() - t0) / len(chunks) / 1e3)
        size = os.path.getsize(sink.files[0])
    return decode, whole, size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=5000, help="ticks per pass (5000)")
    ap.add_argument("--repeats", type=int, default=5, help="passes; the best is reported (5)")
    ap.add_argument("--level", type=int, default=writer_module.ZSTD_LEVEL,
                    help=f"zstd level of the chunks (the writer's: {writer_module.ZSTD_LEVEL})")
    args = ap.parse_args(argv)
    writer_module.ZSTD_LEVEL = args.level
    if args.ticks < 1 or args.repeats < 1:
        ap.error("--ticks and --repeats must be >= 1")
    recs = records(args.ticks)
    put_us, stream = time_handoff(recs, Logger.put, args.repeats)
    old_us, old_stream = time_handoff(recs, per_record_put, args.repeats)
    if stream != old_stream:
        raise SystemExit("Logger.put and the per-record calls handed off different bytes")
    per_tick = len(stream) // args.ticks
    chunks = [stream[i * per_tick:(i + 1) * per_tick] for i in range(args.ticks)]
    with tempfile.TemporaryDirectory(prefix="reflexd-bench-") as tmp:
        decode_us, whole_us, size = time_writer(chunks, args.repeats, Path(tmp))
    rows = [
        ("control side: Logger.put (one pack_into + os.write)", f"{put_us:.1f}"),
        ("control side: the five log_* calls + flush_tick", f"{old_us:.1f}"),
        ("writer: decode + JSON (5 records)", f"{decode_us:.1f}"),
        ("writer: decode + JSON + MCAP (chunks, zstd, file)", f"{whole_us:.1f}"),
        ("writer-bound lockstep rate with the log, one free core (ticks/s)", f"{1e6 / whole_us:,.0f}"),
        (f"MCAP file, zstd level {args.level} (bytes per tick)", f"{size / args.ticks:.0f}"),
    ]
    print("| per tick | us |")
    print("|---|---:|")
    for name, value in rows:
        print(f"| {name} | {value} |")
    print()
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"{args.ticks} ticks of {per_tick} bytes, best of {args.repeats}; "
          f"Python {platform.python_version()}, {os.cpu_count()} CPUs, load average {load}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
