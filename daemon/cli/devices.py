"""``reflexd devices``: what is attached, and what is missing, in plain words.

Each real backend's ``probe`` looks for its device without taking it over (no
torque, no streaming, no motor command): the Touch's tty and libraries, the
Bluetooth adapter and an advertising MYO, serial adapters and a servo
answering ping, a CAN interface and a motor answering. The findings are
printed as a table, one line per check, with the fix where one is known.

A device is *required* when the configuration or the flags name it
(``run.arm = "touch"``, ``run.emg = "myo"``, ``gripper.backend = "dynamixel"`` or
``--gripper dynamixel``, ``--gripper-port``, ``--can``); a simulated gripper
(``gripper.backend = "sim"``) is part of the simulation and reported present;
the command exits 1 when a required device is unusable, 0 otherwise. The CAN
bus is probed only when ``--can`` names it: a probe sends each motor an
exit-motor-mode frame, which would stop a motor another program is driving.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reflexd.daemon.loop.backends import arm_runs_in_real_time
from reflexd.drivers.probe import Finding

__all__ = ["DeviceCheck", "checks_for", "cmd_devices", "register", "render"]


@dataclass(frozen=True)
class DeviceCheck:
    """One device to probe: its name, whether it is required, and the probe."""

    device: str
    required: bool
    probe: Callable[[], list[Finding]]


def _probe_touch(cfg: Any) -> list[Finding]:
    from reflexd.drivers.touch.config import probe

    return probe(cfg.touch.touch_config())


def _probe_myo(cfg: Any, scan_s: float) -> list[Finding]:
    from reflexd.drivers.myo.emg import probe

    return probe(cfg.myo.address, timeout_s=scan_s)


def _probe_dynamixel(port: str | None) -> list[Finding]:
    from reflexd.drivers.dynamixel.gripper import probe

    return probe(port)


def _probe_can(spec: str) -> list[Finding]:
    from reflexd.drivers.mitcan.actuator import probe

    interface, _, channel = spec.partition(":")
    return probe(interface, channel)


def _can_interfaces(net: Path = Path("/sys/class/net")) -> list[Finding]:
    """CAN network interfaces known to the kernel (type 280), without touching the bus."""
    found = []
    for dev in sorted(net.glob("*")) if net.is_dir() else []:
        try:
            if (dev / "type").read_text().strip() != "280":
                continue
            state = (dev / "operstate").read_text().strip()
        except OSError:
            continue
        up = state in ("up", "unknown")
        found.append(Finding("can", up, f"CAN interface {dev.name} is {state}",
                             "" if up else f"ip link set {dev.name} up type can bitrate 1000000"))
    if not found:
        found.append(Finding("can", False, "no CAN interface (SocketCAN) on this machine",
                             "plug in the CAN adapter, or pass --can INTERFACE:CHANNEL"))
    return found


def checks_for(cfg: Any, args: argparse.Namespace) -> list[DeviceCheck]:
    """The devices to probe for a configuration and the command's flags."""
    scan_s = float(args.scan_s)
    # the arm and EMG backends that drive a device, by backend name, with its probe:
    # the device of a configured backend is required
    backend_probes: dict[str, Callable[[], list[Finding]]] = {
        "touch": lambda: _probe_touch(cfg),
        "myo": lambda: _probe_myo(cfg, scan_s),
    }
    configured = {cfg.run.arm, cfg.run.emg}
    checks = [DeviceCheck(name, name in configured, probe) for name, probe in backend_probes.items()]
    g = cfg.gripper
    if g.backend == "sim":  # part of the simulation: present whenever the simulated arm is
        checks.append(DeviceCheck("gripper", True, lambda: [Finding(
            "gripper", True, f"simulated gripper on the simulated arm (payload {g.payload_kg * 1e3:g} g)")]))
    port = args.gripper_port or (g.port if g.backend == "dynamixel" else None)
    checks.append(DeviceCheck("dynamixel", port is not None or g.backend == "dynamixel",
                              lambda: _probe_dynamixel(port)))
    if args.can:
        checks.append(DeviceCheck("can", True, lambda: _probe_can(args.can)))
    else:
        checks.append(DeviceCheck("can", False, _can_interfaces))
    return checks


def run_checks(checks: list[DeviceCheck]) -> list[tuple[DeviceCheck, list[Finding]]]:
    """Each probe's findings; a probe that raises becomes a failed finding naming the error."""
    out = []
    for check in checks:
        try:
            findings = list(check.probe())
        except Exception as e:  # a probe must never take the whole report down
            findings = [Finding(check.device, False, f"the probe failed: {type(e).__name__}: {e}")]
        out.append((check, findings))
    return out


def render(results: list[tuple[DeviceCheck, list[Finding]]]) -> str:
    """The report as a Markdown table: device | needed | status | finding | fix."""
    lines = ["| device | needed | status | finding | fix |", "|---|---|---|---|---|"]
    for check, findings in results:
        for f in findings:
            status = "ok" if f.ok else ("MISSING" if check.required else "absent")
            lines.append(f"| {f.device} | {'yes' if check.required else 'no'} | {status} | "
                         f"{f.what} | {f.hint} |")
    return "\n".join(lines)


def cmd_devices(args: argparse.Namespace) -> int:
    from reflexd.daemon.config.root import Config, load_config

    cfg = load_config(args.config) if args.config else Config()
    over: dict[str, object] = {}
    if args.arm:
        over["run.arm"] = args.arm
        if cfg.run.clock == "lockstep" and arm_runs_in_real_time(args.arm):
            over["run.clock"] = "realtime"  # lockstep cannot drive it
    if args.emg:
        over["run.emg"] = args.emg
    if args.myo_address:
        over["myo.address"] = args.myo_address
    if args.gripper:
        over["gripper.backend"] = args.gripper
        if args.gripper == "dynamixel" and args.gripper_port and cfg.gripper.port is None:
            over["gripper.port"] = args.gripper_port
    if over:
        cfg = cfg.with_overrides(**over)
    results = run_checks(checks_for(cfg, args))
    print(render(results))
    unusable = sorted({c.device for c, fs in results if c.required and not all(f.ok for f in fs)})
    if unusable:
        print(f"\nunusable: {', '.join(unusable)} (configured, but see the fixes above)")
        return 1
    needed = [c.device for c, _ in results if c.required]
    print("\nall configured devices are usable" + (f": {', '.join(needed)}" if needed else
                                                   " (none configured)"))
    return 0


def register(subparsers: Any) -> argparse.ArgumentParser:
    s = subparsers.add_parser("devices", help="what is attached and what is missing")
    s.add_argument("--config", help="TOML configuration: the devices it names are required")
    from reflexd.daemon.loop.backends import backend_names

    s.add_argument("--arm", help=f"require this arm backend: {backend_names('arm')} (default: those "
                                 "--config names)")
    s.add_argument("--emg", help=f"require this EMG backend: {backend_names('emg')} (default: those "
                                 "--config names)")
    s.add_argument("--myo-address", help="the MYO's MAC address (default: any advertising)")
    s.add_argument("--gripper", choices=("none", "sim", "dynamixel"),
                   help="require this gripper backend (gripper.backend)")
    s.add_argument("--gripper-port", help="serial port of the Dynamixel gripper: ping its servo")
    s.add_argument("--can", metavar="INTERFACE:CHANNEL",
                   help="probe this CAN bus and its motor id 1 (sends exit-motor-mode)")
    s.add_argument("--scan-s", type=float, default=4.0, help="BLE scan time, s")
    s.set_defaults(func=cmd_devices)
    return s
