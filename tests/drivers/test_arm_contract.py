"""Contract of every arm backend (reflexd.drivers.arm.Arm), parametrised over backends.

Cases:

* ``sim`` — :class:`~reflexd.sim_backend.arm.SimArm` with its default
  configuration; its time advances one period per ``write``, so one tick is
  one ``write`` and not writing is a stall.
* ``touch-stub`` — :class:`~reflexd.drivers.touch.arm.TouchArm` on the libHD
  stub compiled from ``tests/standins/stub_hd/stub_hd.c`` (real time: a tick is the
  next servo callback; a stall is the stub's paused servo; a disconnect is an
  injected HD_COMM_ERROR).
* ``touch-hil`` — TouchArm on the installed OpenHaptics (``libHD.so``) and a
  real Touch. Generated only when asked for::

      pytest tests/drivers/test_arm_contract.py --hil-touch

  (``GTDD_HOME`` set, the Touch plugged in, the user in group dialout, the
  stylus in the inkwell). Without the flag the case is not generated at all,
  so nothing is reported as skipped. Stall and disconnect cannot be produced
  on the hardware from a test, so those tests do not run on it. The torques
  written are at most 0.02 N m.

Each case is an :class:`ArmCase`, given to a test as the fixture ``backend``;
the tests use only the Arm interface, the daemon's backend table and the case's
hooks. A test that needs a hook not every case has says so with
``@pytest.mark.needs("stall")`` (names as in ``_CAPS``) and runs only on the
cases that have it. To add a backend, add a case to
:func:`_cases` and an entry to ``_FACTORIES``. The capabilities each backend
states (time base, servo clock, command delay) are checked against what the
case expects; the replay arm, built from a track rather than by name, has its
own test at the end.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from standins.hdstub import wait_until

from reflexd.daemon.loop.backends import arm_backend
from reflexd.drivers.arm import Arm, ArmLimits
from reflexd.drivers.errors import CommandRejected, DeviceError, NotOpen
from reflexd.drivers.types import ArmState, TimeBase

MS = 1_000_000
SMALL_TORQUE_NM = np.array([0.02, -0.01, 0.01])


@dataclass
class ArmCase:
    """One backend under the contract.

    Attributes:
        name: the case id; table_name: its name in the daemon's backend table.
        make: a fresh, unopened backend.
        time_base / has_servo_clock / command_delay_ticks: the capabilities it states.
        tick: advance by (at least) one servo period and return.
        stall / unstall: stop and restart the servo (None: cannot be done).
        applied_torque_nm: what the device applies now (None: not observable).
        disconnect: make the device drop off (None: cannot be done).
    """

    name: str
    table_name: str
    make: Callable[[], Arm]
    tick: Callable[[Arm], None]
    time_base: TimeBase
    has_servo_clock: bool
    command_delay_ticks: int
    stall: Callable[[Arm], None] | None = None
    unstall: Callable[[Arm], None] | None = None
    applied_torque_nm: Callable[[], np.ndarray] | None = None
    disconnect: Callable[[Arm], None] | None = None


def _sim_case(request: pytest.FixtureRequest) -> ArmCase:
    def tick(arm: Arm) -> None:
        arm.write(np.zeros(3))

    return ArmCase("sim", "sim", arm_backend("sim"), tick, TimeBase.SIMULATED, False, 0,
                   stall=lambda arm: None, unstall=lambda arm: None)


def _touch_tick(arm: Arm) -> None:
    arm.servo_clock().sleep_until_ns(arm.read().stamp_ns + 1)


def _stub_case(request: pytest.FixtureRequest) -> ArmCase:
    from standins import hdstub

    from reflexd.drivers.touch.config import TouchConfig

    tmp: Path = request.getfixturevalue("tmp_path")
    stub = hdstub.StubHD(request.getfixturevalue("stub_path"))
    stub.reset()
    request.addfinalizer(stub.reset)
    (tmp / "ttyACM0").touch()
    # A command lasts 1 s, so a check of the applied torque does not race the expiry
    # on a loaded machine (the expiry is tested in test_touch_servo.py).
    cfg = TouchConfig(library=stub.path, tty_glob=str(tmp / "ttyACM*"), command_timeout_ms=1000.0)

    def stall(arm: Arm) -> None:
        stub.pause_servo(True)
        # Stalled for sure once the clock has seen no tick for its whole limit.
        with pytest.raises(DeviceError):
            arm.servo_clock().sleep_until_ns(time.monotonic_ns() + 10_000 * MS)

    return ArmCase("touch-stub", "touch", lambda: arm_backend("touch")(cfg), _touch_tick,
                   TimeBase.MONOTONIC, True, 1, stall=stall, unstall=lambda arm: stub.pause_servo(False),
                   applied_torque_nm=lambda: stub.applied_torque_mnm() / 1000.0,
                   disconnect=lambda arm: stub.inject_error(0x0302, 0))


def _hil_case(request: pytest.FixtureRequest) -> ArmCase:
    return ArmCase("touch-hil", "touch", lambda: arm_backend("touch")(), _touch_tick,
                   TimeBase.MONOTONIC, True, 1)


_FACTORIES = {"sim": _sim_case, "touch-stub": _stub_case, "touch-hil": _hil_case}
#: what each case offers beyond the basics, for ``@pytest.mark.needs``
_CAPS = {"sim": {"stall", "simulated"}, "touch-stub": {"stall", "disconnect", "monotonic"},
         "touch-hil": {"monotonic"}}


def _cases(config: pytest.Config) -> list[str]:
    names = ["sim", "touch-stub"]
    if config.getoption("--hil-touch"):
        names.append("touch-hil")
    return names


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "backend" in metafunc.fixturenames:
        mark = metafunc.definition.get_closest_marker("needs")
        needs = set(mark.args) if mark is not None else set()
        names = [n for n in _cases(metafunc.config) if needs <= _CAPS[n]]
        metafunc.parametrize("backend", names, indirect=True, ids=names)


@pytest.fixture
def backend(request: pytest.FixtureRequest) -> ArmCase:
    return _FACTORIES[request.param](request)


def read_until_raises(case: ArmCase, arm: Arm, timeout_s: float = 2.0) -> Exception:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            arm.read()
            case.tick(arm)
        except Exception as e:  # what the backend reports
            return e
    raise AssertionError("the backend never reported the disconnect")


# -- contract -------------------------------------------------------------------------

def test_registry_gives_the_class(backend: ArmCase) -> None:
    arm = backend.make()
    assert isinstance(arm, arm_backend(backend.table_name)) and isinstance(arm, Arm)
    assert arm.backend == backend.table_name and not arm.is_open


def test_open_and_close_twice(backend: ArmCase) -> None:
    arm = backend.make()
    for _ in range(2):
        arm.open()
        arm.open()
        assert arm.is_open and isinstance(arm.read(), ArmState)
        arm.close()
        arm.close()
        assert not arm.is_open


def test_context_manager_closes_also_on_error(backend: ArmCase) -> None:
    arm = backend.make()
    with arm as entered:
        assert entered is arm and arm.is_open
    assert not arm.is_open
    arm2 = backend.make()
    with pytest.raises(RuntimeError, match="inside"), arm2:
        raise RuntimeError("inside")
    assert not arm2.is_open


def test_not_open_outside_the_lifecycle(backend: ArmCase) -> None:
    arm = backend.make()
    with pytest.raises(NotOpen):
        arm.read()
    with pytest.raises(NotOpen):
        arm.write(np.zeros(3))
    with arm:
        arm.read()
    with pytest.raises(NotOpen):
        arm.read()
    with pytest.raises(NotOpen):
        arm.write(np.zeros(3))


def observed_rate_hz(case: ArmCase, arm: Arm, span_ns: int = 500 * MS) -> float:
    """Distinct stamps per second of stamp time, reading after every tick for ``span_ns``."""
    first = arm.read().stamp_ns
    stamps = {first}
    while max(stamps) - first < span_ns:
        case.tick(arm)
        stamps.add(arm.read().stamp_ns)
    return (len(stamps) - 1) / ((max(stamps) - first) * 1e-9)


def test_read_rate_is_the_servo_rate(backend: ArmCase) -> None:
    with backend.make() as arm:
        expected_hz = 1.0 / arm.period_s
        # A reader starved of CPU misses ticks, so the observed rate can only
        # drop under load: the best of up to three windows must be within 20 %
        # (a wrong servo rate, higher or lower, fails every window).
        rates = []
        for _ in range(3):
            rates.append(observed_rate_hz(backend, arm))
            if rates[-1] == pytest.approx(expected_hz, rel=0.2):
                break
        assert max(rates) == pytest.approx(expected_hz, rel=0.2), rates


def test_state_is_well_formed_and_consistent_with_the_model(backend: ArmCase) -> None:
    with backend.make() as arm:
        assert isinstance(arm.limits, ArmLimits)
        assert np.isfinite(arm.period_s) and arm.period_s > 0
        prev = arm.read().stamp_ns
        for _ in range(5):
            backend.tick(arm)
            s = arm.read()
            assert isinstance(s.stamp_ns, int) and s.stamp_ns > prev
            prev = s.stamp_ns
            for a in (s.q_rad, s.qd_rad_s, s.gimbal_rad, s.p_board_tool_m):
                assert a.shape == (3,) and np.all(np.isfinite(a))
            np.testing.assert_allclose(arm.model.fk(s.q_rad), s.p_board_tool_m, atol=1e-9)
            assert np.all(s.q_rad >= arm.limits.q_min_rad - 0.05)
            assert np.all(s.q_rad <= arm.limits.q_max_rad + 0.05)
            assert arm.model.mass_matrix(s.q_rad).shape == (3, 3)


@pytest.mark.needs("stall")
def test_a_stalled_servo_leaves_the_state_stale(backend: ArmCase) -> None:
    with backend.make() as arm:
        backend.tick(arm)
        backend.stall(arm)
        s0 = arm.read().stamp_ns
        backend.stall(arm)  # and still stalled
        assert arm.read().stamp_ns == s0
        backend.unstall(arm)
        backend.tick(arm)
        assert arm.read().stamp_ns > s0


@pytest.mark.parametrize("bad", [[np.nan, 0.0, 0.0], [0.0, 10.0, 0.0]], ids=["nan", "over-limit"])
def test_a_refused_command_writes_zero_torque(backend: ArmCase, bad: list[float]) -> None:
    with backend.make() as arm:
        written: list[np.ndarray] = []
        hook = arm._write

        def spy(tau: np.ndarray) -> None:
            written.append(np.array(tau))
            hook(tau)

        arm._write = spy  # the backend hook the base class calls
        arm.write(SMALL_TORQUE_NM)
        if backend.applied_torque_nm is not None:
            assert wait_until(lambda: np.allclose(backend.applied_torque_nm(), SMALL_TORQUE_NM))
        with pytest.raises(CommandRejected):
            arm.write(np.array(bad))
        np.testing.assert_array_equal(written[-1], 0.0)
        if backend.applied_torque_nm is not None:
            assert wait_until(lambda: np.all(backend.applied_torque_nm() == 0.0))
        backend.tick(arm)


@pytest.mark.needs("disconnect")
def test_disconnect_is_reported_and_reopening_recovers(backend: ArmCase) -> None:
    arm = backend.make()
    with arm:
        arm.write(SMALL_TORQUE_NM)
        backend.tick(arm)
        backend.disconnect(arm)
        err = read_until_raises(backend, arm)
        assert isinstance(err, DeviceError)
        if backend.applied_torque_nm is not None:
            np.testing.assert_array_equal(backend.applied_torque_nm(), 0.0)
    with arm:
        s0 = arm.read().stamp_ns
        backend.tick(arm)
        assert arm.read().stamp_ns > s0


# -- capabilities ------------------------------------------------------------------------

def test_every_backend_states_its_capabilities(backend: ArmCase) -> None:
    arm = backend.make()
    # stated by the class, so known before open() (and from the class alone)
    assert isinstance(arm.time_base, TimeBase) and arm.time_base is backend.time_base
    assert type(arm).time_base is arm.time_base
    assert isinstance(arm.command_delay_ticks, int) and arm.command_delay_ticks == backend.command_delay_ticks
    with arm:
        clock = arm.servo_clock()
        assert (clock is not None) == backend.has_servo_clock


@pytest.mark.needs("simulated")
def test_a_simulated_sample_read_right_after_a_write_carries_the_writes_time(backend: ArmCase) -> None:
    assert backend.time_base is TimeBase.SIMULATED
    with backend.make() as arm:
        period_ns = arm.period_s * 1e9
        assert arm.read().stamp_ns == 0  # simulated time starts at open
        for k in range(1, 6):
            arm.write(np.zeros(3))
            s = arm.read()
            assert s.stamp_ns == round(k * period_ns)
            assert arm.read().stamp_ns == s.stamp_ns  # sampled once per write, not per read


@pytest.mark.needs("monotonic")
def test_monotonic_stamps_are_on_clock_monotonic(backend: ArmCase) -> None:
    assert backend.time_base is TimeBase.MONOTONIC
    with backend.make() as arm:
        for _ in range(5):
            before = time.monotonic_ns()
            # the second tick began after the first was published, i.e. after `before`
            backend.tick(arm)
            backend.tick(arm)
            s = arm.read()
            after = time.monotonic_ns()
            assert before < s.stamp_ns <= after


def test_a_servo_clock_is_clock_monotonic_paced_by_the_servo_ticks(backend: ArmCase) -> None:
    if not backend.has_servo_clock:
        with backend.make() as arm:
            assert arm.servo_clock() is None
        return
    with backend.make() as arm:
        clock = arm.servo_clock()
        assert clock is not None
        t0 = time.monotonic_ns()
        now = clock.now_ns()
        assert t0 <= now <= time.monotonic_ns()
        deadline = now + int(2 * arm.period_s * 1e9)
        clock.sleep_until_ns(deadline)
        assert clock.now_ns() >= deadline
        assert arm.read().stamp_ns >= deadline  # a tick stamped at or after the deadline came


def test_the_replay_arm_states_its_capabilities() -> None:
    from reflexd.drivers.replay import ArmTrack, ReplayArm
    from reflexd.drivers.touch.model import TouchModel

    model = TouchModel()
    q = np.tile(model.ik(np.array([0.1, 0.05, 0.02])), (3, 1))
    stamps = np.array([5_000_000, 6_000_000, 8_000_000])
    track = ArmTrack(stamps, q, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, np.int64),
                     np.array([model.fk(r) for r in q]))

    def make(**kw: object) -> ReplayArm:
        return ReplayArm(track, model=model, limits=model.limits, period_s=1e-3, **kw)

    arm = make()
    assert arm.time_base is TimeBase.RECORDED and type(arm).time_base is TimeBase.RECORDED
    assert arm.command_delay_ticks == 0 and arm.servo_clock() is None
    assert make(command_delay_ticks=1).command_delay_ticks == 1
    assert make(command_delay_ticks=np.int64(2)).command_delay_ticks == 2
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="command_delay_ticks"):
            make(command_delay_ticks=bad)
    with arm:
        seen = []
        for _ in range(3):
            seen.append(arm.read().stamp_ns)
            arm.write(np.zeros(3))
    assert seen == stamps.tolist()  # the recorded stamps, in order, unchanged
