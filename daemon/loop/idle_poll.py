"""Keep the CPUs the loop runs on out of their idle state while it runs in real time.

Why. Between ticks the loop sleeps, and a CPU with nothing to run goes idle.
Waking from an idle state costs time, and more than the exit latency: on a
virtual machine the kernel's idle loop halts the vCPU (HLT), the host gives the
physical core to other work, and the loop's next wake-up pays the host's
rescheduling and meets cold caches, so every stage of the tick runs slower.
``benchmarks/loop.py`` measured it on a 2-core VM (20 s runs, the loop pinned):
the realtime tick cost 121-145 µs at the median with the idle CPU halting and
77-99 µs with it kept polling, against about 60 µs back to back in lockstep.
Real-time Linux practice is to forbid deep idle states while a control loop
runs (cyclictest holds ``/dev/cpu_dma_latency`` at 0 for that reason;
libfranka's set-up guide turns frequency scaling off for the same one).

How, in two ways, by what the kernel offers:

* a **cpuidle driver** is active (``/sys/devices/system/cpu/cpuidle/current_driver``
  names one; bare metal as a rule): the PM QoS request ``/dev/cpu_dma_latency``
  is opened and held at 0 µs for the run, so the idle loop polls instead of
  entering a C-state. The kernel drops the request when the file is closed,
  which :meth:`Hold.release` does, and so does the process's exit, a crash
  included. Opening it needs root or write access to the device (a udev rule,
  or systemd's ``DeviceAllow=``).
* **no cpuidle driver** (``none``, or no such file: the default HLT idle of
  most VMs, where the request changes nothing): one SCHED_IDLE thread per CPU
  the loop may run on, pinned there, spins on the CPU's pause hint (the C
  extension ``reflexd.daemon.loop._idlepoll``). SCHED_IDLE means it runs only
  when nothing else on that CPU wants to: any thread preempts it at its
  wake-up, so it takes only time that would have been idle. It never takes the
  interpreter lock. The threads stop with :meth:`Hold.release` and die with
  the process. With ``run.realtime_cpu = "auto"`` (the default) the loop is
  pinned to one CPU, so one CPU polls: polling every CPU of the 2-core VM made
  the tick a little cheaper still, but the host then took time back from the
  busy VM (steal time 4-5 jiffies per 20 s run against 1-2) and the loop missed
  1-15 deadlines per 20 s where it missed none with one CPU polled.

The cost is the power of a busy CPU on each CPU polled while the loop runs
(top shows each poller at 100 %). ``run.idle_poll = false`` turns it off: on a
laptop running the simulation for a plot, say.

Imports nothing of the package.
"""

from __future__ import annotations

import importlib
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

__all__ = ["CPUIDLE_DRIVER", "DMA_LATENCY", "POLLER_MODULE", "Hold", "cpuidle_driver", "hold_dma_latency",
           "pollers", "start_pollers"]

#: the name of the active cpuidle driver ("none" without one)
CPUIDLE_DRIVER = Path("/sys/devices/system/cpu/cpuidle/current_driver")
#: the PM QoS CPU latency request, µs, as a native 32-bit integer
DMA_LATENCY = Path("/dev/cpu_dma_latency")
#: the compiled pollers
POLLER_MODULE = "reflexd.daemon.loop._idlepoll"


def cpuidle_driver(path: Path | None = None) -> str | None:
    """The active cpuidle driver's name, or None: no driver (``none``), no such
    file, or a file that cannot be read."""
    try:
        name = (path or CPUIDLE_DRIVER).read_text().strip()
    except OSError:
        return None
    return None if name in ("", "none") else name


def pollers() -> ModuleType | None:
    """The compiled pollers, or None when the extension is not built."""
    try:
        return importlib.import_module(POLLER_MODULE)
    except ImportError:
        return None


@dataclass
class Hold:
    """What keeps the CPUs awake: the open latency request, or the pollers' CPUs."""

    latency_fd: int | None = None
    poller_cpus: tuple[int, ...] = ()

    def release(self) -> None:
        """Let the CPUs idle again; idempotent, never raises."""
        fd, self.latency_fd = self.latency_fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
        if self.poller_cpus:
            self.poller_cpus = ()
            mod = pollers()
            if mod is not None:
                mod.stop()


def hold_dma_latency(path: Path | None = None) -> Hold:
    """Open the latency request and hold it at 0 µs. Raises OSError (the file
    not there, not writable, or a write refused), with nothing left open."""
    fd = os.open(path or DMA_LATENCY, os.O_WRONLY | os.O_CLOEXEC)
    try:
        if os.write(fd, struct.pack("=i", 0)) != 4:
            raise OSError("short write of the latency request")
    except BaseException:
        os.close(fd)
        raise
    return Hold(latency_fd=fd)


def start_pollers(cpus: set[int] | frozenset[int]) -> Hold:
    """One SCHED_IDLE poller on each CPU of ``cpus``.

    Raises:
        ModuleNotFoundError: the extension is not built.
        OSError: a thread could not be started or put under SCHED_IDLE (none is left running).
        RuntimeError: pollers run already (another hold is active).
    """
    mod = pollers()
    if mod is None:
        raise ModuleNotFoundError(f"{POLLER_MODULE} is not built")
    chosen = tuple(sorted(cpus))
    mod.start(chosen)
    return Hold(poller_cpus=chosen)
