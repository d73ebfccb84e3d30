"""A simulated MIT-mode motor on a python-can ``virtual`` bus, for the actuator tests.

:class:`SimMitMotor` opens its own ``can.Bus(interface="virtual", channel=...)``
(same channel name = same bus within the process) and plays motor
``motor_id`` in a reader thread started by :meth:`SimMitMotor.start` and
joined by :meth:`SimMitMotor.stop` (not a daemon):

* every frame addressed to ``motor_id`` gets one reply to ``host_id``
  reflecting the state *before* the frame (position relative to the zero,
  velocity, the torque applied during the previous step);
* ``FF..FC`` enters motor mode, ``FF..FD`` exits it, ``FF..FE`` makes the
  current position the zero;
* a command frame in motor mode applies
  ``tau = clamp(kp (p_des - theta) + kd (v_des - omega) + t_ff, ±t_max)`` and
  integrates ``J theta'' = tau - b omega`` over one fixed ``dt_s`` per frame;
  out of motor mode the torque is zero and the frame only integrates damping;
* 8-byte replies with temperature (byte + 40 °C offset) and error code on request;
* injections: :meth:`set_silent` (frames are dropped unanswered, as from an
  unpowered motor), :meth:`send_raw` (a malformed reply, a reply for another
  id, any frame).

The frame codec here is written independently of ``reflexd.drivers.mitcan.protocol``
so a symmetric mistake in the driver's codec does not cancel out.
"""

from __future__ import annotations

import logging
import threading
import time

import can

from reflexd.drivers.mitcan.protocol import MotorRanges

__all__ = ["SimMitMotor", "wait_until"]

_log = logging.getLogger(__name__)


def _to_uint(x: float, lo: float, hi: float, bits: int) -> int:
    x = min(max(x, lo), hi)
    return int((x - lo) / (hi - lo) * ((1 << bits) - 1))


def _to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return lo + (hi - lo) * u / ((1 << bits) - 1)


class SimMitMotor:
    """One simulated motor (module docstring).

    Args:
        channel: the virtual bus channel name.
        motor_id, host_id: the motor's id and the id it replies to.
        ranges: encoding ranges of the model it plays.
        inertia_kg_m2: J. damping_nm_s_rad: b. dt_s: integration step per command frame, s.
        extended_reply: send 8-byte replies with ``temperature_c`` and ``error_code``.
        theta0_rad: initial position (before any zeroing), rad.
    """

    def __init__(self, channel: str, motor_id: int, ranges: MotorRanges, *, host_id: int = 0,
                 inertia_kg_m2: float = 0.005, damping_nm_s_rad: float = 0.01, dt_s: float = 0.002,
                 extended_reply: bool = False, temperature_c: float = 31.0, error_code: int = 0,
                 theta0_rad: float = 0.0) -> None:
        self.channel = channel
        self.motor_id = motor_id
        self.host_id = host_id
        self.ranges = ranges
        self.inertia_kg_m2 = inertia_kg_m2
        self.damping_nm_s_rad = damping_nm_s_rad
        self.dt_s = dt_s
        self.extended_reply = extended_reply
        self.temperature_c = temperature_c
        self.error_code = error_code
        self._theta = theta0_rad
        self._omega = 0.0
        self._tau = 0.0
        self._zero = 0.0
        self._motor_mode = False
        self._silent = False
        self._frames: list[bytes] = []
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------
    def start(self) -> SimMitMotor:
        self._bus = can.Bus(interface="virtual", channel=self.channel)
        self._thread = threading.Thread(target=self._run, name=f"sim-mit-motor-{self.motor_id}")
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop and join the thread, shut the bus; safe twice."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        assert self._bus is not None
        self._bus.shutdown()
        self._bus = None

    def __enter__(self) -> SimMitMotor:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- test controls ---------------------------------------------------------
    def set_silent(self, silent: bool) -> None:
        """Drop frames unanswered (and unprocessed) while ``silent``."""
        with self._cond:
            self._silent = silent

    def send_raw(self, data: bytes, arbitration_id: int | None = None) -> None:
        """Send ``data`` as one frame to ``arbitration_id`` (default the host id)."""
        assert self._bus is not None
        self._bus.send(can.Message(arbitration_id=self.host_id if arbitration_id is None else arbitration_id,
                                   data=data, is_extended_id=False))

    def frames(self) -> list[bytes]:
        """Every frame addressed to this motor so far, in arrival order (silent ones included)."""
        with self._cond:
            return list(self._frames)

    def wait_frames(self, count: int, timeout_s: float = 5.0) -> list[bytes]:
        """Block until ``count`` frames have arrived (AssertionError after ``timeout_s``)."""
        with self._cond:
            ok = self._cond.wait_for(lambda: len(self._frames) >= count, timeout_s)
            frames = list(self._frames)
        assert ok, f"motor {self.motor_id}: {len(frames)} frames after {timeout_s} s, expected {count}"
        return frames

    @property
    def motor_mode(self) -> bool:
        with self._cond:
            return self._motor_mode

    @property
    def position_rad(self) -> float:
        """The simulated position relative to the zero, rad (for assertions only)."""
        with self._cond:
            return self._theta - self._zero

    # -- the motor -------------------------------------------------------------
    def _run(self) -> None:
        assert self._bus is not None
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.02)
            if msg is None or msg.arbitration_id != self.motor_id or msg.is_extended_id:
                continue
            data = bytes(msg.data)
            with self._cond:
                self._frames.append(data)
                silent = self._silent
                reply = None if silent else self._reply_bytes()
                if not silent:
                    self._apply(data)
                self._cond.notify_all()
            if reply is not None:
                self._bus.send(can.Message(arbitration_id=self.host_id, data=reply, is_extended_id=False))

    def _reply_bytes(self) -> bytes:
        r = self.ranges
        p = _to_uint(self._theta - self._zero, r.p_min_rad, r.p_max_rad, 16)
        v = _to_uint(self._omega, r.v_min_rad_s, r.v_max_rad_s, 12)
        t = _to_uint(self._tau, r.t_min_nm, r.t_max_nm, 12)
        out = bytearray(6)
        out[0] = self.motor_id
        out[1:3] = p.to_bytes(2, "big")
        # v (12 bits) and t (12 bits) share the 3 bytes 3..5: v << 12 | t
        out[3:6] = (v << 12 | t).to_bytes(3, "big")
        if self.extended_reply:
            out += bytes((int(round(self.temperature_c)) + 40, self.error_code))
        return bytes(out)

    def _apply(self, data: bytes) -> None:
        if len(data) == 8 and data[:7] == b"\xff" * 7 and data[7] in (0xFC, 0xFD, 0xFE):
            if data[7] == 0xFC:
                self._motor_mode = True
            elif data[7] == 0xFD:
                self._motor_mode = False
                self._tau = 0.0
            else:
                self._zero = self._theta
            return
        if len(data) != 8:
            _log.debug("sim motor %d: ignoring a %d-byte frame", self.motor_id, len(data))
            return
        word = int.from_bytes(data, "big")  # p 16 | v 12 | kp 12 | kd 12 | t 12, MSB first
        r = self.ranges
        p_des = _to_float(word >> 48, r.p_min_rad, r.p_max_rad, 16)
        v_des = _to_float(word >> 36 & 0xFFF, r.v_min_rad_s, r.v_max_rad_s, 12)
        kp = _to_float(word >> 24 & 0xFFF, r.kp_min, r.kp_max, 12)
        kd = _to_float(word >> 12 & 0xFFF, r.kd_min, r.kd_max, 12)
        t_ff = _to_float(word & 0xFFF, r.t_min_nm, r.t_max_nm, 12)
        substeps = 4
        h = self.dt_s / substeps
        for _ in range(substeps):
            if self._motor_mode:
                p = self._theta - self._zero
                tau = kp * (p_des - p) + kd * (v_des - self._omega) + t_ff
                self._tau = min(max(tau, r.t_min_nm), r.t_max_nm)
            else:
                self._tau = 0.0
            # semi-implicit Euler: velocity first, then position with the new velocity
            self._omega += h * (self._tau - self.damping_nm_s_rad * self._omega) / self.inertia_kg_m2
            self._theta += h * self._omega


def wait_until(predicate, timeout_s: float = 5.0, what: str = "condition") -> None:
    """Poll ``predicate`` until true; AssertionError after ``timeout_s`` (a deadline, not a sleep)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.001)
