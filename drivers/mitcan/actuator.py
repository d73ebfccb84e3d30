"""MIT-mode CAN actuators through python-can: the ``mitcan`` backend of :class:`JointActuator`.

:class:`MitCanActuator` drives one motor. Without a ``bus`` argument it
creates, opens and closes a private :class:`~.bus.MitCanBus`. Several motors
on one bus share one :class:`~.bus.MitCanBus`: create it, pass it to each
actuator (an actuator opens it if needed and never closes it), close it after
the actuators. The bus belongs to whoever created it::

    with MitCanBus("socketcan", "can0") as bus:
        hip = MitCanActuator(MitCanConfig(ranges="ak80_9", motor_id=1), bus=bus)
        knee = MitCanActuator(MitCanConfig(ranges="ak80_9", motor_id=2), bus=bus)
        with hip, knee:
            ...

Frames (:mod:`.protocol`): every frame gets one reply reflecting the motor's
state *before* the frame. ``enable()`` sends ENTER and waits for its reply
(DeviceTimeout otherwise, after a best-effort EXIT in case only the reply was
lost). ``disable()`` sends the zero command — the last reported position,
v 0, kp 0, kd 0, t 0, i.e. zero torque whatever the position — then EXIT,
and waits for both replies. ``set_zero()`` sends ZERO and waits for the
reply; when enabled it sends the zero command first (the old target no
longer means the same position: command again afterwards). The new zero
shows in ``state()`` from the next reply on. ``command()`` sends one frame
and does not wait. A rejected command sends the zero command (when enabled).

Staleness: motors reply only to frames, so ``is_stale`` is true when no frame
was answered within the age limit (``stale_after_s`` by default) — a silent
motor, a dead bus, or a host that stopped commanding.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

from reflexd.checks import bounded, check_fields, text
from reflexd.drivers.actuator import ActuatorLimits, ActuatorState, JointActuator, JointCommand
from reflexd.drivers.errors import BackendUnavailable, DeviceError, DeviceTimeout
from reflexd.drivers.mitcan.bus import (
    ClockNs,
    MitCanBus,
    MotorCounters,
    MotorSlot,
    socketcan_link_problem,
    socketcan_unavailable,
    up_hint,
)
from reflexd.drivers.mitcan.protocol import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    PRESETS,
    ZERO_POSITION,
    MotorRanges,
    motor_ranges,
    pack_command,
)
from reflexd.drivers.probe import Finding

__all__ = ["MitCanConfig", "MitCanActuator", "probe"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class MitCanConfig:
    """One MIT-mode motor on a CAN bus (keyword-only; validated on construction).

    Attributes:
        ranges: the motor model's encoding ranges: a key of
            :data:`~.protocol.PRESETS` or explicit :class:`~.protocol.MotorRanges` (required:
            wrong ranges scale every value wrongly).
        interface: python-can interface ("socketcan"; "virtual" in tests).
        channel: the interface's channel ("can0").
        bitrate: bit/s (1 Mbit/s on these motors; SocketCAN sets it with ``ip link``).
        motor_id: the motor's CAN id, 0..255 (it comes back in reply byte 0).
        host_id: the arbitration id the motor replies to, 0..0x7FF, not ``motor_id``.
        reply_timeout_s: how long enable/disable/set_zero wait for a reply, s.
        stale_after_s: the default age after which the state counts as stale, s.

    Raises ValueError naming the field.
    """

    ranges: str | MotorRanges
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = bounded(1_000_000, ge=1, le=10_000_000)
    motor_id: int = bounded(1, ge=0, le=0xFF)
    host_id: int = bounded(0, ge=0, le=0x7FF)
    reply_timeout_s: float = bounded(0.1, gt=0)
    stale_after_s: float = bounded(0.1, gt=0)

    def __post_init__(self) -> None:
        text(self.interface, "MitCanConfig.interface")
        text(self.channel, "MitCanConfig.channel")
        check_fields(self)
        if self.host_id == self.motor_id:
            raise ValueError(f"MitCanConfig.host_id must differ from motor_id ({self.motor_id})")
        try:
            motor_ranges(self.ranges)
        except ValueError as e:
            raise ValueError(f"MitCanConfig.ranges: {e}") from None

    @property
    def motor_ranges(self) -> MotorRanges:
        """``ranges`` resolved to :class:`~.protocol.MotorRanges`."""
        return motor_ranges(self.ranges)


def _limits_from(r: MotorRanges) -> ActuatorLimits:
    """Commands the codec encodes without clamping (gains from max(0, lo))."""
    return ActuatorLimits(r.p_min_rad, r.p_max_rad, r.v_min_rad_s, r.v_max_rad_s, r.t_min_nm, r.t_max_nm,
                          kp_max=r.kp_max, kd_max=r.kd_max, kp_min=max(0.0, r.kp_min),
                          kd_min=max(0.0, r.kd_min))


class MitCanActuator(JointActuator):
    """One MIT-mode motor (module docstring); lifecycle of :class:`JointActuator`.

    ``bus``: a shared :class:`MitCanBus` on the config's interface and
    channel (ValueError otherwise); None for a private one. ``clock_ns``
    stamps replies of a private bus (default ``time.monotonic_ns``): pass
    ``now_ns`` from the same clock to :meth:`is_stale`.
    """

    backend = "mitcan"

    def __init__(self, config: MitCanConfig, *, bus: MitCanBus | None = None,
                 clock_ns: ClockNs | None = None) -> None:
        super().__init__()
        if not isinstance(config, MitCanConfig):
            raise ValueError(f"MitCanActuator needs a MitCanConfig, got {type(config).__name__}")
        if bus is not None and (bus.interface, bus.channel) != (config.interface, config.channel):
            raise ValueError(f"bus {bus.name} is not the configured {config.interface}:{config.channel}")
        self._config = config
        self._ranges = config.motor_ranges
        self._limits = _limits_from(self._ranges)
        self._shared_bus = bus
        self._clock_ns = clock_ns
        self._bus: MitCanBus | None = None
        self._slot: MotorSlot | None = None

    @property
    def name(self) -> str:
        return f"{self.kind}/{self.backend}({self._config.channel}#{self._config.motor_id})"

    @property
    def config(self) -> MitCanConfig:
        return self._config

    @property
    def limits(self) -> ActuatorLimits:
        return self._limits

    @property
    def bus(self) -> MitCanBus | None:
        """The bus in use while open (shared or private), else the shared one or None."""
        return self._bus or self._shared_bus

    def counters(self) -> MotorCounters:
        """Replies and decode errors of this motor since open (zeros when closed)."""
        return self._slot.counters() if self._slot is not None else MotorCounters(0, 0)

    # -- lifecycle hooks -------------------------------------------------------
    def _open(self) -> None:
        cfg = self._config
        bus = self._shared_bus or MitCanBus(cfg.interface, cfg.channel, cfg.bitrate, clock_ns=self._clock_ns)
        bus.open()
        try:
            self._slot = bus.register(cfg.motor_id, cfg.host_id, self._ranges)
        except ValueError:
            if self._shared_bus is None:
                bus.close()
            raise
        self._bus = bus

    def _disconnect(self) -> None:
        bus, self._bus, self._slot = self._bus, None, None
        if bus is not None:
            bus.unregister(self._config.motor_id)
            if self._shared_bus is None:
                bus.close()

    def _send(self, data: bytes) -> None:
        assert self._bus is not None
        self._bus.send(self._config.motor_id, data, self._config.reply_timeout_s)

    def _exchange(self, frames: Sequence[bytes], what: str) -> None:
        """Send ``frames`` in order and block until each has been answered (DeviceTimeout)."""
        assert self._slot is not None
        target = self._slot.replies + len(frames)
        for data in frames:
            self._send(data)
        timeout_s = self._config.reply_timeout_s
        if not self._slot.wait_replies(target, timeout_s):
            raise DeviceTimeout(self.name, f"no reply to {what} within {timeout_s} s "
                                           "(motor powered? id, bitrate and termination right?)")

    def _zero_frame(self) -> bytes:
        latest = self._latest()
        p_rad = latest.p_rad if latest is not None else 0.0
        return pack_command(p_rad, 0.0, 0.0, 0.0, 0.0, self._ranges)

    def _enable(self) -> None:
        try:
            self._exchange([ENTER_MOTOR_MODE], "enter motor mode")
        except DeviceTimeout:
            try:  # the motor may have entered the mode and only the reply got lost
                self._send(EXIT_MOTOR_MODE)
            except DeviceError:
                _log.warning("%s: exit after a failed enable could not be sent", self.name, exc_info=True)
            raise

    def _disable(self) -> None:
        self._exchange([self._zero_frame(), EXIT_MOTOR_MODE], "zero command and exit motor mode")

    def _set_zero(self) -> None:
        frames = [self._zero_frame(), ZERO_POSITION] if self._enabled else [ZERO_POSITION]
        self._exchange(frames, "zero position")

    def _command(self, command: JointCommand) -> None:
        self._send(pack_command(*command, self._ranges))

    def _zero_torque(self) -> None:
        if self._enabled:
            self._send(self._zero_frame())

    def _latest(self) -> ActuatorState | None:
        return self._slot.latest if self._slot is not None else None

    def _default_max_age_ns(self) -> int:
        return int(self._config.stale_after_s * 1e9)


def probe(interface: str, channel: str, *, motor_ids: Sequence[int] = (1,), host_id: int = 0,
          bitrate: int = 1_000_000, timeout_s: float = 0.2) -> list[Finding]:
    """What ``reflexd devices`` reports about a CAN bus and its motors; never raises for absence.

    For SocketCAN: does the interface exist and is it up (sysfs), can raw CAN
    sockets be made. Then, for each id in ``motor_ids``, one EXIT_MOTOR_MODE
    frame (answered by a motor, and leaving it without torque) and whether a
    reply comes within ``timeout_s``. Blocks up to ``timeout_s`` per motor.
    Do not probe a bus another process is driving: EXIT stops its motors.
    """
    findings: list[Finding] = []
    if interface == "socketcan":
        problem = socketcan_link_problem(channel, bitrate)
        if problem is not None:
            return [Finding("can", False, *problem)]
        findings.append(Finding("can", True, f"CAN interface {channel} is up"))
        unavailable = socketcan_unavailable()
        if unavailable is not None:
            return findings + [Finding("can", False, unavailable, "load it with: sudo modprobe can_raw")]
    if not motor_ids:
        return findings
    bus = MitCanBus(interface, channel, bitrate)
    try:
        bus.open()
    except (DeviceError, BackendUnavailable) as e:
        return findings + [Finding("can", False, str(e), up_hint(channel, bitrate))]
    try:
        for motor_id in motor_ids:
            # any ranges do to see an answer; only temperature and error code are reported
            slot = bus.register(motor_id, host_id, PRESETS["mini_cheetah"])
            try:
                bus.send(motor_id, EXIT_MOTOR_MODE, timeout_s)
                answered = slot.wait_replies(1, timeout_s)
            except DeviceError as e:
                findings.append(Finding("can", False, f"motor {motor_id}: {e}", up_hint(channel, bitrate)))
                continue
            finally:
                bus.unregister(motor_id)
            if answered:
                st = slot.latest
                extra = "" if st is None or st.error_code is None else \
                    f" (temperature {st.temperature_c:.0f} °C, error code {st.error_code})"
                findings.append(Finding("can", True, f"motor {motor_id} answered on {channel}{extra}"))
            else:
                findings.append(Finding(
                    "can", False, f"no answer from motor {motor_id} on {channel} within {timeout_s} s",
                    "check the motor's power, its CAN id, the bitrate and the 120 ohm termination"))
    finally:
        bus.close()
    return findings

