"""The safety supervisor: every trip ends in the safe state with the right event,
the stop ramp is bounded, FAULT/ESTOP need a reset, illegal requests change
nothing, and the healthy tick allocates nothing."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from reflexd.daemon.safety.supervisor import Supervisor
from reflexd.daemon.safety.types import Check, Event, EventKind, State, SupervisorConfig
from reflexd.drivers.arm import ArmLimits
from reflexd.drivers.types import ArmState

MS = 1_000_000
LIMITS = ArmLimits(tau_max_nm=np.array([0.2, 0.35, 0.2]), qd_max_rad_s=np.full(3, 10.0),
                   q_min_rad=np.full(3, -3.0), q_max_rad=np.full(3, 3.0))
TAU = np.array([0.01, -0.02, 0.03])
P_OK = (0.10, 0.05, 0.02)
ZERO = np.zeros(3)


def arm_state(t_ns: int, qd=(0.0, 0.0, 0.0), p=P_OK, q=(0.1, 0.2, 0.3),
              gimbal=(0.0, 0.0, 0.0)) -> ArmState:
    return ArmState(int(t_ns), np.array(q, dtype=float), np.array(qd, dtype=float),
                    np.array(gimbal, dtype=float), 0, np.array(p, dtype=float))


class Run:
    """A supervisor with a 1 kHz fake clock."""

    def __init__(self, config: SupervisorConfig | None = None) -> None:
        self.cfg = config or SupervisorConfig()
        self.sup = Supervisor(self.cfg, LIMITS)
        self.t = 1_000 * MS
        self.overruns = 0
        self.emg_last: int | None = None

    def tick(self, state: ArmState | None = None, tau: np.ndarray = TAU, dt_ns: int = MS,
             qd=(0.0, 0.0, 0.0)) -> np.ndarray:
        self.t += dt_ns
        if state is None:
            state = arm_state(self.t, qd=qd)
        out = self.sup.check(self.t, state, tau, self.emg_last, self.overruns)
        return out.copy()

    def late_ticks(self, n: int) -> None:
        """``n`` ticks, each of which missed one more deadline."""
        for _ in range(n):
            self.overruns += 1
            self.tick()

    def running(self) -> Run:
        assert self.sup.arm(self.t)
        self.tick()
        assert self.sup.start(self.t)
        np.testing.assert_array_equal(self.tick(), TAU)
        self.sup.drain_events()
        return self

    def to(self, target: State) -> Run:
        """Drive the supervisor into ``target`` through legal requests and trips."""
        if target is State.ARMED:
            self.sup.arm(self.t)
        elif target is State.RUNNING:
            self.running()
        elif target is State.STOPPING:
            self.running()
            self.sup.stop(self.t)
        elif target is State.FAULT:
            self.running()
            self.tick(tau=np.array([np.nan, 0.0, 0.0]))
        elif target is State.ESTOP:
            self.sup.estop(self.t)
        assert self.sup.state is target
        self.sup.drain_events()
        return self


def only_transition(events: list[Event]) -> Event:
    trans = [e for e in events if e.kind is EventKind.TRANSITION]
    assert len(trans) == 1, trans
    return trans[0]


def assert_trip(run: Run, check: Check, reason: str, from_state: State = State.RUNNING) -> Event:
    """The supervisor is in FAULT with one transition event naming the check."""
    assert run.sup.state is State.FAULT
    ev = only_transition(run.sup.drain_events())
    assert (ev.from_state, ev.to_state) == (from_state, State.FAULT)
    assert ev.detail["check"] == check.value
    assert reason in ev.reason, ev.reason
    assert run.sup.fault_reason == ev.reason
    assert ev.stamp_ns == run.t
    return ev


def assert_ends_safe(run: Run) -> None:
    """Healthy ticks after a trip: the law's command never gets through, every
    output is finite and within the limits, and the ramp ends in exact zero."""
    ramp_ns = run.cfg.stop_ramp_ns
    for _ in range(ramp_ns // MS + 2):
        out = run.tick(qd=(0.5, -0.5, 0.5))
        assert np.all(np.isfinite(out))
        assert np.all(np.abs(out) <= LIMITS.tau_max_nm)
        assert not np.array_equal(out, TAU)
    np.testing.assert_array_equal(out, ZERO)
    assert run.sup.state is State.FAULT


# -- configuration ------------------------------------------------------------
@pytest.mark.parametrize("field, value", [
    ("arm_stale_ms", 0), ("arm_stale_ms", float("nan")), ("arm_stale_ms", True), ("emg_stale_ms", -1),
    ("stop_ramp_s", 0.0), ("stop_ramp_s", float("nan")), ("damping_nm_s_rad", -1.0),
    ("max_overrun_fraction", 1.5), ("max_consecutive_overruns", -1), ("overrun_window_ticks", 0),
    ("workspace_min_board_m", (0.0, 0.0)), ("workspace_max_board_m", (0.0, 0.0, 0.0)),
    ("workspace_margin_m", -0.01), ("qd_max_rad_s", (1.0, 0.0, 1.0)), ("emg_required", "yes"),
    ("estop_damping", 1), ("history_len", 0), ("max_events", 0), ("reset_qd_max_rad_s", "x"),
])
def test_config_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"SupervisorConfig.{field}"):
        SupervisorConfig(**{field: value})


def test_config_defaults_and_types():
    cfg = SupervisorConfig()
    assert cfg.stop_ramp_ns == 200 * MS
    assert cfg.workspace_min_board_m == (0.0, 0.0, -0.005)
    assert cfg.workspace_max_board_m == (0.21, 0.13, 0.15)
    with pytest.raises(TypeError):
        Supervisor(cfg, None)  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        Supervisor(None, LIMITS)  # type: ignore[arg-type]


# -- healthy operation --------------------------------------------------------
def test_command_passes_only_when_running():
    run = Run()
    np.testing.assert_array_equal(run.tick(), ZERO)  # IDLE
    run.sup.arm(run.t)
    np.testing.assert_array_equal(run.tick(), ZERO)  # ARMED
    run.sup.start(run.t)
    np.testing.assert_array_equal(run.tick(), TAU)  # RUNNING
    assert run.sup.state is State.RUNNING


def test_no_checks_in_idle():
    run = Run()
    out = run.tick(state=arm_state(run.t + MS, qd=(np.nan, 0, 0)), tau=np.array([np.nan, 9.0, 0]))
    np.testing.assert_array_equal(out, ZERO)
    assert run.sup.state is State.IDLE
    assert run.sup.drain_events() == []


def test_healthy_tick_allocates_nothing_and_reuses_the_output():
    run = Run().running()
    run.emg_last = run.t
    n = 3000
    states = [arm_state(run.t + (k + 1) * MS, qd=(0.1, -0.2, 0.3)) for k in range(n)]
    sup, t0 = run.sup, run.t
    first = sup.check(t0, states[0], TAU, t0, 0)
    for k in range(1, 300):  # fill the post-mortem ring before measuring
        sup.check(t0 + k * MS, states[k], TAU, t0 + k * MS, 0)
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for k in range(300, n):
            now = t0 + k * MS
            out = sup.check(now, states[k], TAU, now, 0)
            assert out is first
        after, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert sup.state is State.RUNNING
    assert after - before < 512, after - before
    assert peak - before < 2048, peak - before
    np.testing.assert_array_equal(first, TAU)


# -- trips --------------------------------------------------------------------
def test_stale_arm_trips_and_commands_zero_at_once():
    run = Run().running()
    out = run.tick(state=arm_state(run.t + MS - 7_200_000, qd=(1.0, 1.0, 1.0)))
    assert_trip(run, Check.ARM_STALE, "arm state stale for 7.2 ms (limit 5 ms)")
    np.testing.assert_array_equal(out, ZERO)  # no damping on an old velocity
    assert_ends_safe(run)


def test_arm_state_at_the_staleness_limit_passes():
    run = Run().running()
    run.tick(state=arm_state(run.t + MS - 5 * MS))
    assert run.sup.state is State.RUNNING


def test_stale_emg_is_a_warning_with_safe_stiffness_when_not_required():
    run = Run().running()
    run.emg_last = run.t
    emg_t = run.t
    for _ in range(100):
        np.testing.assert_array_equal(run.tick(), TAU)
    assert run.sup.stiffness_ok(run.t, emg_t)
    assert run.sup.drain_events() == []
    for _ in range(20):
        np.testing.assert_array_equal(run.tick(), TAU)
    assert run.sup.state is State.RUNNING
    assert not run.sup.stiffness_ok(run.t, emg_t)
    assert run.sup.emg_stale
    events = run.sup.drain_events()
    assert len(events) == 1  # once, on the change
    ev = events[0]
    assert ev.kind is EventKind.WARNING
    assert (ev.from_state, ev.to_state) == (State.RUNNING, State.RUNNING)
    assert ev.reason == "EMG stale for 101 ms (limit 100 ms): safe stiffness"
    assert ev.stamp_ns == emg_t + 101 * MS
    run.emg_last = run.t + MS
    run.tick()
    assert run.sup.stiffness_ok(run.t, run.emg_last)
    [back] = run.sup.drain_events()
    assert back.kind is EventKind.WARNING and "fresh again" in back.reason
    assert run.sup.state is State.RUNNING


def test_stale_emg_is_a_fault_when_required():
    run = Run(SupervisorConfig(emg_required=True)).running()
    run.emg_last = run.t
    for _ in range(100):
        run.tick()
    assert run.sup.state is State.RUNNING
    run.tick(dt_ns=50 * MS)
    assert_trip(run, Check.EMG_STALE, "EMG stale for 150 ms (limit 100 ms)")
    assert_ends_safe(run)


def test_no_emg_never_warns():
    run = Run().running()
    for _ in range(300):
        run.tick()
    assert run.sup.drain_events() == []
    assert run.sup.stiffness_ok(run.t, None)


@pytest.mark.parametrize("joint", [0, 1, 2])
def test_nan_torque_trips(joint):
    run = Run().running()
    tau = TAU.copy()
    tau[joint] = np.nan
    out = run.tick(tau=tau, qd=(1.0, 1.0, 1.0))
    assert_trip(run, Check.NAN_COMMAND, f"NaN in command joint {joint + 1}")
    assert np.all(np.isfinite(out))
    assert_ends_safe(run)


def test_infinite_torque_trips():
    run = Run().running()
    run.tick(tau=np.array([0.0, -np.inf, 0.0]))
    assert_trip(run, Check.NAN_COMMAND, "infinity in command joint 2")


def test_wrong_command_shape_trips():
    run = Run().running()
    run.tick(tau=np.zeros(4))
    assert_trip(run, Check.COMMAND_SHAPE, "shape (4,)")


@pytest.mark.parametrize("field, where", [
    ("q_rad", "joint 2"), ("qd_rad_s", "joint 2"), ("gimbal_rad", "joint 2"), ("p_board_tool_m", "axis y"),
])
def test_nan_state_trips(field, where):
    run = Run().running()
    values = {"q": [0.1, 0.2, 0.3], "qd": [1.0, 1.0, 1.0], "gimbal": [0.0, 0.0, 0.0], "p": list(P_OK)}
    key = {"q_rad": "q", "qd_rad_s": "qd", "gimbal_rad": "gimbal", "p_board_tool_m": "p"}[field]
    values[key][1] = np.nan
    out = run.tick(state=arm_state(run.t + MS, **values))
    assert_trip(run, Check.NAN_STATE, f"NaN in arm state {field} {where}")
    assert np.all(np.isfinite(out))
    if field == "qd_rad_s":
        np.testing.assert_array_equal(out, ZERO)  # no damping on an unknown velocity
    assert_ends_safe(run)


def test_torque_at_the_limit_passes_and_above_trips():
    run = Run().running()
    np.testing.assert_array_equal(run.tick(tau=LIMITS.tau_max_nm.copy()), LIMITS.tau_max_nm)
    np.testing.assert_array_equal(run.tick(tau=-LIMITS.tau_max_nm), -LIMITS.tau_max_nm)
    assert run.sup.state is State.RUNNING
    out = run.tick(tau=np.array([0.0, 0.5, 0.0]))
    ev = assert_trip(run, Check.TORQUE, "joint 2 torque 0.5 N m above 0.35 N m")
    assert ev.detail["joint"] == 2 and ev.detail["value"] == 0.5
    assert not np.array_equal(out, np.array([0.0, 0.5, 0.0]))
    assert_ends_safe(run)


def test_negative_torque_over_limit_trips():
    run = Run().running()
    run.tick(tau=np.array([-0.25, 0.0, 0.0]))
    assert_trip(run, Check.TORQUE, "joint 1 torque 0.25 N m above 0.2 N m")


def test_speed_over_limit_trips_and_damps():
    run = Run().running()
    assert run.tick(qd=(0.0, 10.0, 0.0)) is not None
    assert run.sup.state is State.RUNNING
    out = run.tick(qd=(0.0, 12.3, 0.0))
    ev = assert_trip(run, Check.SPEED, "joint 2 speed 12.3 rad/s above 10 rad/s")
    assert ev.detail == {"check": "speed", "joint": 2, "value": 12.3, "limit": 10.0}
    # the ramp's first command: -D qd, opposing the motion
    np.testing.assert_allclose(out, [0.0, -run.cfg.damping_nm_s_rad * 12.3, 0.0])
    assert_ends_safe(run)


def test_config_speed_limit_only_tightens():
    run = Run(SupervisorConfig(qd_max_rad_s=(5.0, 5.0, 5.0))).running()
    run.tick(qd=(0.0, 0.0, -6.0))
    assert_trip(run, Check.SPEED, "joint 3 speed 6 rad/s above 5 rad/s")
    run = Run(SupervisorConfig(qd_max_rad_s=(20.0, 20.0, 20.0))).running()
    run.tick(qd=(12.0, 0.0, 0.0))
    assert_trip(run, Check.SPEED, "joint 1 speed 12 rad/s above 10 rad/s")


def test_damping_command_stays_within_the_torque_limits():
    run = Run(SupervisorConfig(damping_nm_s_rad=1.0)).running()
    run.tick(qd=(11.0, -9.0, 0.1))
    assert run.sup.state is State.FAULT
    out = run.tick(qd=(9.0, -9.0, 0.1))
    np.testing.assert_allclose(out, [-0.2, 0.35, -0.1 * (1 - 1 / 200)])


@pytest.mark.parametrize("p, reason", [
    ((0.235, 0.05, 0.02), "tool x = 0.235 m outside the workspace [-0.02, 0.23] m"),
    ((0.10, -0.03, 0.02), "tool y = -0.03 m outside the workspace [-0.02, 0.15] m"),
    ((0.10, 0.05, -0.03), "tool z = -0.03 m outside the workspace [-0.025, 0.17] m"),
    ((0.10, 0.05, 0.18), "tool z = 0.18 m outside the workspace [-0.025, 0.17] m"),
])
def test_workspace_exit_trips(p, reason):
    run = Run().running()
    run.tick(state=arm_state(run.t + MS, p=p))
    assert_trip(run, Check.WORKSPACE, reason)
    assert_ends_safe(run)


def test_a_stop_ramp_may_leave_the_workspace():
    # a passive arm sinking under gravity as the ramp ends is no fault
    run = Run().running()
    assert run.sup.stop(run.t, "duration reached")
    run.tick(state=arm_state(run.t + MS, p=(0.10, 0.05, -0.04)))
    assert run.sup.state is State.STOPPING
    # but a check other than the workspace still trips during the ramp
    run.tick(qd=(0.0, 12.0, 0.0))
    assert run.sup.state is State.FAULT


def test_workspace_margin_is_allowed():
    run = Run().running()
    run.tick(state=arm_state(run.t + MS, p=(0.225, -0.015, 0.165)))
    assert run.sup.state is State.RUNNING


def test_checks_trip_in_armed_too():
    run = Run().to(State.ARMED)
    run.tick(qd=(0.0, 0.0, 11.0))
    assert_trip(run, Check.SPEED, "joint 3 speed 11 rad/s", from_state=State.ARMED)


def test_consecutive_overruns_trip():
    run = Run().running()
    run.late_ticks(10)
    assert run.sup.state is State.RUNNING
    run.late_ticks(1)
    assert_trip(run, Check.OVERRUNS, "11 deadlines missed in a row (limit 10)")
    assert_ends_safe(run)


def test_a_single_long_stall_counts_as_a_run():
    run = Run().running()
    run.overruns += 11
    run.tick(dt_ns=MS)
    assert_trip(run, Check.OVERRUNS, "11 deadlines missed in a row")


def test_an_on_time_tick_breaks_the_run():
    run = Run().running()
    for _ in range(3):
        run.late_ticks(10)
        run.tick()
    assert run.sup.state is State.RUNNING


def test_overrun_fraction_over_the_window_trips():
    run = Run(SupervisorConfig(overrun_window_ticks=100, max_overrun_fraction=0.05)).running()
    for i in range(50):
        if i % 10 == 0:
            run.overruns += 1
        run.tick()
    assert run.sup.state is State.RUNNING  # 5 in the window: at the limit
    run.overruns += 1
    run.tick()
    assert_trip(run, Check.OVERRUNS, "6 deadlines missed over the last 100 ticks (6 %, limit 5 %)")


def test_overrun_window_slides():
    run = Run(SupervisorConfig(overrun_window_ticks=100, max_overrun_fraction=0.05)).running()
    for i in range(2000):  # one in 25: at most 4 in any window, 80 in all
        if i % 25 == 0:
            run.overruns += 1
        run.tick()
    assert run.sup.state is State.RUNNING


def test_overruns_while_idle_do_not_trip_the_next_run():
    run = Run()
    run.late_ticks(50)
    run.running()
    for _ in range(10):
        run.tick()
    assert run.sup.state is State.RUNNING


def test_arming_starts_a_fresh_overrun_run():
    run = Run()
    run.late_ticks(50)
    run.sup.arm(run.t)
    run.late_ticks(1)  # the first armed tick is late too: a run of 1, not 51
    assert run.sup.state is State.ARMED


# -- estop and exceptions -----------------------------------------------------
@pytest.mark.parametrize("start", list(State))
def test_estop_from_every_state(start):
    run = Run().to(start)
    verdict = run.sup.estop(run.t, "operator pressed estop")
    assert verdict.accepted and verdict.state is State.ESTOP
    assert run.sup.state is State.ESTOP
    events = run.sup.drain_events()
    if start is State.ESTOP:
        assert events == []
    else:
        ev = only_transition(events)
        assert (ev.from_state, ev.to_state, ev.reason) == (start, State.ESTOP, "operator pressed estop")
    out = run.tick(qd=(1.0, 1.0, 1.0))
    np.testing.assert_array_equal(out, ZERO)
    for _ in range(300):
        np.testing.assert_array_equal(run.tick(qd=(1.0, 1.0, 1.0)), ZERO)
    assert run.sup.state is State.ESTOP


def test_estop_damping_when_configured():
    run = Run(SupervisorConfig(estop_damping=True, damping_nm_s_rad=0.05)).running()
    run.sup.estop(run.t)
    for _ in range(500):  # held, not ramped
        out = run.tick(qd=(1.0, -2.0, 0.0))
        np.testing.assert_allclose(out, [-0.05, 0.1, 0.0])


def test_exception_drives_fault_with_its_text():
    run = Run().running()
    run.tick(qd=(2.0, 0.0, 0.0))
    out = run.sup.on_exception(run.t, RuntimeError("PyBullet lost the connection"))
    ev = assert_trip(run, Check.EXCEPTION,
                     "exception in the tick: RuntimeError: PyBullet lost the connection")
    assert ev.detail["type"] == "RuntimeError"
    np.testing.assert_allclose(out, [-run.cfg.damping_nm_s_rad * 2.0, 0.0, 0.0])
    assert_ends_safe(run)


def test_exception_before_any_state_commands_zero():
    run = Run()
    out = run.sup.on_exception(run.t, OSError("no device"))
    np.testing.assert_array_equal(out, ZERO)
    assert_trip(run, Check.EXCEPTION, "OSError: no device", from_state=State.IDLE)


def test_exception_in_estop_keeps_estop_and_warns():
    run = Run().to(State.ESTOP)
    run.tick()
    run.sup.on_exception(run.t, ValueError("bad"))
    assert run.sup.state is State.ESTOP
    [ev] = run.sup.drain_events()
    assert ev.kind is EventKind.WARNING and "ValueError: bad" in ev.reason


# -- the stop ramp ------------------------------------------------------------
def test_stop_ramp_is_damping_then_exactly_zero_within_the_bound():
    cfg = SupervisorConfig(stop_ramp_s=0.2, damping_nm_s_rad=0.02)
    run = Run(cfg).running()
    qd = (1.0, -2.0, 0.5)
    t_stop = run.t
    assert run.sup.stop(t_stop, "task finished")
    outs, times = [], []
    for _ in range(400):
        outs.append(run.tick(qd=qd, tau=np.array([0.1, 0.1, 0.1])))  # the law's command is ignored
        times.append(run.t)
    outs_a, times_a = np.array(outs), np.array(times)
    ramp = times_a - t_stop < cfg.stop_ramp_ns
    assert ramp.sum() == 199  # ticks 1..199 ms
    expected = -0.02 * np.array(qd) * (1 - (times_a[ramp] - t_stop) / cfg.stop_ramp_ns)[:, None]
    np.testing.assert_allclose(outs_a[ramp], expected, rtol=1e-12)
    assert np.all(np.sign(outs_a[ramp]) == -np.sign(qd))
    assert np.all(outs_a[~ramp] == 0.0)
    assert run.sup.state is State.IDLE
    events = run.sup.drain_events()
    assert [(e.from_state, e.to_state) for e in events] == [(State.RUNNING, State.STOPPING),
                                                            (State.STOPPING, State.IDLE)]
    assert events[1].stamp_ns == t_stop + cfg.stop_ramp_ns
    assert events[1].reason == "stop ramp done after 200 ms"


def test_stop_ramp_bound_holds_with_irregular_time():
    cfg = SupervisorConfig(stop_ramp_s=0.2)
    rng = np.random.default_rng(3)
    run = Run(cfg).running()
    t_stop = run.t
    run.sup.stop(t_stop)
    prev = np.inf
    for _ in range(600):
        dt = int(rng.integers(200_000, 4_000_000))
        out = run.tick(dt_ns=dt, qd=(3.0, 3.0, 3.0))
        mag = float(np.abs(out).max())
        assert mag <= prev  # the ramp never grows
        prev = mag
        if run.t - t_stop >= cfg.stop_ramp_ns:
            np.testing.assert_array_equal(out, ZERO)
            assert run.sup.state is State.IDLE
        else:
            assert mag > 0
    assert run.sup.state is State.IDLE


def test_a_fault_during_a_stop_keeps_the_stop_bound():
    run = Run().running()
    t_stop = run.t
    run.sup.stop(t_stop)
    run.sup.drain_events()
    for _ in range(150):
        run.tick(qd=(1.0, 0.0, 0.0))
    run.tick(qd=(11.0, 0.0, 0.0))
    assert_trip(run, Check.SPEED, "joint 1 speed 11 rad/s", from_state=State.STOPPING)
    while run.t - t_stop < run.cfg.stop_ramp_ns - MS:
        run.tick(qd=(1.0, 0.0, 0.0))
    assert np.abs(run.tick(qd=(1.0, 0.0, 0.0))).max() == 0.0
    assert run.t - t_stop == run.cfg.stop_ramp_ns
    assert run.sup.state is State.FAULT


def test_stop_while_armed_disarms():
    run = Run().to(State.ARMED)
    v = run.sup.stop(run.t)
    assert v.accepted and run.sup.state is State.IDLE
    ev = only_transition(run.sup.drain_events())
    assert (ev.from_state, ev.to_state) == (State.ARMED, State.IDLE)


# -- reset and refusals -------------------------------------------------------
@pytest.mark.parametrize("held", [State.FAULT, State.ESTOP])
def test_fault_and_estop_refuse_arm_and_start_until_reset(held):
    run = Run().to(held)
    for request in (run.sup.arm, run.sup.start):
        v = request(run.t)
        assert not v.accepted
        assert v.state is held and run.sup.state is held
        assert "reset" in v.reason
    assert run.sup.drain_events() == []
    run.tick()
    assert run.sup.reset(run.t).accepted
    assert run.sup.state is State.IDLE
    assert run.sup.fault_reason is None
    ev = only_transition(run.sup.drain_events())
    assert (ev.from_state, ev.to_state) == (held, State.IDLE)
    assert run.sup.arm(run.t).accepted and run.sup.start(run.t).accepted


@pytest.mark.parametrize("held", [State.FAULT, State.ESTOP])
def test_reset_refused_while_moving_fast(held):
    run = Run().to(held)
    run.tick(qd=(0.0, -0.5, 0.0))
    v = run.sup.reset(run.t)
    assert not v.accepted
    assert v.reason == "cannot reset: joint 2 still moving at 0.5 rad/s (reset needs at most 0.2 rad/s)"
    assert run.sup.state is held
    assert run.sup.drain_events() == []
    run.tick(qd=(0.0, 0.1, 0.0))
    assert run.sup.reset(run.t).accepted


def test_reset_refused_when_the_speed_is_unknown():
    run = Run()
    run.sup.on_exception(run.t, RuntimeError("x"))
    run.sup.drain_events()
    v = run.sup.reset(run.t)
    assert not v.accepted and "no arm state" in v.reason
    run.tick()
    v = run.sup.reset(run.t + 50 * MS)
    assert not v.accepted and "50 ms old" in v.reason
    run.tick(qd=(np.nan, 0.0, 0.0))
    assert not run.sup.reset(run.t).accepted
    assert run.sup.state is State.FAULT
    assert run.sup.drain_events() == []


_LEGAL = {(State.IDLE, "arm"), (State.ARMED, "start"), (State.ARMED, "stop"), (State.RUNNING, "stop"),
          (State.FAULT, "reset"), (State.ESTOP, "reset")}


_ILLEGAL = [(s, r) for s in State for r in ("arm", "start", "stop", "reset") if (s, r) not in _LEGAL]


@pytest.mark.parametrize("start, request_name", _ILLEGAL)
def test_illegal_requests_are_refused_and_change_nothing(start, request_name):
    run = Run().to(start)
    reason_before = run.sup.fault_reason
    v = getattr(run.sup, request_name)(run.t)
    assert not v.accepted
    assert v.state is start and run.sup.state is start
    assert f"cannot {request_name} in {start.value}" in v.reason
    assert run.sup.drain_events() == []
    assert run.sup.fault_reason == reason_before


def test_legal_requests_table_matches():
    for start, name in _LEGAL:
        run = Run().to(start)
        if name == "reset":
            run.tick()
        assert getattr(run.sup, name)(run.t).accepted, (start, name)


# -- events and post-mortem ---------------------------------------------------
def test_events_carry_from_to_reason_in_order():
    run = Run()
    t = []
    run.sup.arm(run.t)
    t.append(run.t)
    run.tick()
    run.sup.start(run.t)
    t.append(run.t)
    run.tick()
    run.sup.stop(run.t, "task finished")
    t.append(run.t)
    for _ in range(200):
        run.tick()
    t.append(run.t)
    run.sup.arm(run.t)
    t.append(run.t)
    run.tick(tau=np.array([0.0, 0.0, np.nan]))
    t.append(run.t)
    run.sup.estop(run.t, "operator")
    t.append(run.t)
    events = run.sup.drain_events()
    got = [(e.kind, e.from_state, e.to_state, e.reason) for e in events]
    T = EventKind.TRANSITION
    assert got == [
        (T, State.IDLE, State.ARMED, "armed"),
        (T, State.ARMED, State.RUNNING, "started"),
        (T, State.RUNNING, State.STOPPING, "task finished"),
        (T, State.STOPPING, State.IDLE, "stop ramp done after 200 ms"),
        (T, State.IDLE, State.ARMED, "armed"),
        (T, State.ARMED, State.FAULT, "NaN in command joint 3"),
        (T, State.FAULT, State.ESTOP, "operator"),
    ]
    assert [e.stamp_ns for e in events] == t
    assert run.sup.drain_events() == []
    d = events[5].to_dict()
    assert d["from_state"] == "ARMED" and d["to_state"] == "FAULT" and d["kind"] == "transition"
    assert d["detail"]["check"] == "nan_command" and d["stamp_ns"] == t[5]


def test_event_queue_is_bounded_and_counts_drops():
    run = Run(SupervisorConfig(max_events=3))
    for _ in range(3):
        run.sup.arm(run.t)
        run.sup.stop(run.t)
    assert run.sup.events_dropped == 3
    events = run.sup.drain_events()
    assert [(e.from_state, e.to_state) for e in events] == [
        (State.ARMED, State.IDLE), (State.IDLE, State.ARMED), (State.ARMED, State.IDLE)]


def test_recent_states_keeps_the_last_n_for_post_mortem():
    run = Run(SupervisorConfig(history_len=5)).running()
    sent = [arm_state(run.t + (k + 1) * MS, qd=(0.01 * k, 0.0, 0.0)) for k in range(7)]
    for s in sent[:-1]:
        run.tick(state=s)
    bad = arm_state(run.t + MS, qd=(20.0, 0.0, 0.0))
    run.tick(state=bad)
    assert run.sup.state is State.FAULT
    recent = run.sup.recent_states()
    assert len(recent) == 5
    assert recent[-1] is bad
    assert all(a is b for a, b in zip(recent[:-1], sent[2:6], strict=True))
    assert [s.stamp_ns for s in recent] == sorted(s.stamp_ns for s in recent)


def test_recent_states_before_the_ring_fills():
    run = Run(SupervisorConfig(history_len=50))
    run.tick()
    run.tick()
    assert [s.stamp_ns for s in run.sup.recent_states()] == [run.t - MS, run.t]
