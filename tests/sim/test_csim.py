"""The simulated Touch's compiled write against its Python code: the same physics, bit for bit.

``reflexd.sim_backend._csim`` does SimArm's saturation, friction, motor command,
step and joint-state read in one call. Two arms, one on the compiled write and
one on the Python code, driven by the same commands (inside the limits, at and
beyond them, with friction scaled up, a push, the demonstrating hand, sensor
noise), must produce the same samples and true states bit for bit. The
extension must be built wherever the package is installed, unless
``REFLEXD_KERNELS=python`` asks for the Python code.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from reflexd import compiled
from reflexd.drivers.types import TrialLabel
from reflexd.sim_backend import arm as sim_arm
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig, SimPush
from reflexd.sim_backend.demonstrator.hand import SimHand
from reflexd.sim_backend.demonstrator.trials import synthesize_condition

pytestmark = pytest.mark.skipif(os.environ.get(compiled.ENV_VAR, "").lower() == "python",
                                reason="REFLEXD_KERNELS=python asks for the Python code")


def bits(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.uint64)


def _python_arm(cfg: SimArmConfig, monkeypatch) -> SimArm:
    with monkeypatch.context() as m:
        m.setattr(sim_arm, "_CSIM", None)
        arm = SimArm(cfg)
        arm.open()
    return arm


def _commands(rng: np.random.Generator, tau_max: np.ndarray, n: int) -> list[np.ndarray]:
    """Gravity-ish torques with noise, some exactly at the limits, some a hair inside
    the boundary check's tolerance beyond them (the saturation clips those)."""
    out = []
    for k in range(n):
        tau = rng.normal(0.0, 0.05, 3) * tau_max
        if k % 97 == 0:
            tau = tau_max * np.sign(rng.normal(size=3))
        elif k % 89 == 0:
            tau = tau_max * (1.0 + 5e-13) * np.sign(rng.normal(size=3))
        out.append(np.clip(tau, -tau_max * (1 + 5e-13), tau_max * (1 + 5e-13)))
    return out


def _hand() -> SimHand:
    return SimHand(synthesize_condition(TrialLabel(), 1, 0), lead_in_s=0.05, tail_s=0.05)


#: each makes a fresh configuration (a hand has state of its own: one per arm)
CONFIGS = {
    "nominal": lambda: SimArmConfig(),
    "friction+mass": lambda: SimArmConfig(friction_scale=2.0, mass_scale=1.3),
    "push": lambda: SimArmConfig(push=SimPush(force_board_n=(0.0, 0.0, -1.0), start_s=0.1, duration_s=0.2)),
    "hand": lambda: SimArmConfig(hand=_hand()),
    "sensor": lambda: SimArmConfig(sensor_noise_rad=1e-4, encoder_resolution_rad=4.1e-4,
                                   velocity_filter_hz=100.0, seed=3),
}


@pytest.mark.parametrize("make", CONFIGS.values(), ids=CONFIGS.keys())
def test_the_compiled_write_moves_the_arm_exactly_as_the_python_code(make, monkeypatch):
    assert sim_arm._CSIM is not None, "reflexd.sim_backend._csim is not built"
    fast = SimArm(make())
    fast.open()
    slow = _python_arm(make(), monkeypatch)
    try:
        assert fast._cstep is not None and slow._cstep is None
        rng = np.random.default_rng(7)
        for tau in _commands(rng, fast.limits.tau_max_nm, 600):
            fast.write(tau)
            slow.write(tau)
            a, b = fast.read(), slow.read()
            assert a.stamp_ns == b.stamp_ns
            for x, y in ((a.q_rad, b.q_rad), (a.qd_rad_s, b.qd_rad_s), (a.p_board_tool_m, b.p_board_tool_m)):
                np.testing.assert_array_equal(bits(x), bits(y))
            for x, y in zip(fast.true_joint_state(), slow.true_joint_state(), strict=True):
                np.testing.assert_array_equal(bits(x), bits(y))
    finally:
        fast.close()
        slow.close()


def test_a_strided_command_is_read_as_a_sequence(monkeypatch):
    fast = SimArm()
    fast.open()
    slow = _python_arm(SimArmConfig(), monkeypatch)
    try:
        wide = np.array([[0.01, 9.0], [-0.02, 9.0], [0.005, 9.0]])
        strided = wide[:, 0]  # float64 (3,), not contiguous
        assert not strided.flags.c_contiguous
        for _ in range(20):
            fast.write(strided)
            slow.write(strided)
        np.testing.assert_array_equal(bits(fast.read().q_rad), bits(slow.read().q_rad))
    finally:
        fast.close()
        slow.close()


def test_the_stepper_refuses_bad_arguments_and_passes_pybullet_errors_on():
    csim = sim_arm._CSIM
    with pytest.raises(TypeError, match="callable"):
        csim.Stepper(1, 2, 3, 0, [0, 1, 2], 0, 0, (1.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.05)
    with pytest.raises(ValueError, match="tau_max"):
        csim.Stepper(print, print, print, 0, [0, 1, 2], 0, 0, (1.0, 1.0), (0.0,) * 3, (0.0,) * 3, 0.05)
    with pytest.raises(ValueError, match="joints"):
        csim.Stepper(print, print, print, 0, [0, 1], 0, 0, (1.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.05)

    def failing(*_a, **_k):
        raise RuntimeError("physics server gone")

    s = csim.Stepper(failing, failing, failing, 0, [0, 1, 2], 0, 0, (1.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.05)
    with pytest.raises(RuntimeError, match="physics server gone"):
        s.step(np.zeros(3), [0.0, 0.0, 0.0])
    with pytest.raises(TypeError):
        s.step(np.zeros(3))
    with pytest.raises(ValueError, match="qd_true"):
        s.step(np.zeros(3), [0.0, 0.0])

    from reflexd.drivers.types import ARM_STATE_FIELDS, ArmState

    with pytest.raises(RuntimeError, match="enable_sample"):
        s.write(np.zeros(3), [0.0, 0.0, 0.0], 1)  # not armed
    fields = [ArmState.__dict__[n] for n in ARM_STATE_FIELDS]
    with pytest.raises(TypeError, match="class"):
        s.enable_sample(1, fields, np.zeros(14), 1.0, 1000.0)
    with pytest.raises(ValueError, match="six"):
        s.enable_sample(ArmState, fields[:5], np.zeros(14), 1.0, 1000.0)
    with pytest.raises(TypeError, match="slot descriptor"):
        s.enable_sample(ArmState, [1] * 6, np.zeros(14), 1.0, 1000.0)
    with pytest.raises(TypeError, match="14 values"):
        s.enable_sample(ArmState, fields, np.zeros(13), 1.0, 1000.0)

    def odd_states(*_a, **_k):
        return ((0.0, 0.0), (0.0,), (0.0, 0.0))

    s = csim.Stepper(lambda *a, **k: None, lambda *a: None, odd_states, 0, [0, 1, 2], 0, 0,
                     (1.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.05)
    with pytest.raises(TypeError, match="getJointStates"):
        s.step(np.zeros(3), [0.0, 0.0, 0.0])


def test_the_stepper_sends_the_saturated_command_less_friction_in_serial_joints():
    sent = {}

    def motors(body, joints, mode, *, forces, physicsClientId):
        sent.update(body=body, joints=joints, mode=mode, forces=forces, client=physicsClientId)

    def states(body, joints, client):
        return ((0.1, 1.0, (), 0.0), (0.2, 2.0, (), 0.0), (0.3, 3.0, (), 0.0))

    b, c, w = (0.01, 0.02, 0.03), (0.001, 0.002, 0.003), 0.05
    s = sim_arm._CSIM.Stepper(motors, lambda client: None, states, 4, (0, 1, 2), 7, 9, (1.0, 2.0, 3.0),
                              b, c, w)
    qd = [0.5, -0.25, 0.0]
    q_true, qd_true = s.step(np.array([5.0, -1.0, 0.5]), qd)
    t = [min(max(x, -m), m) for x, m in zip([5.0, -1.0, 0.5], [1.0, 2.0, 3.0], strict=True)]
    t = [t[i] - (b[i] * qd[i] + c[i] * math.tanh(qd[i] / w)) for i in range(3)]
    assert sent == dict(body=4, joints=[0, 1, 2], mode=7, forces=[t[0], t[1] + t[2], t[2]], client=9)
    assert q_true == [0.1, 0.2, 0.2 + 0.3] and qd_true == [1.0, 2.0, 2.0 + 3.0]


def test_the_compiled_write_refuses_what_the_boundary_check_refuses_and_steps_alike(monkeypatch):
    """Commands the fused write does not accept go to Arm.write: the same refusal
    (CommandRejected, zero torque stepped) and the same state afterwards."""
    from reflexd.drivers.errors import CommandRejected, NotOpen

    fast = SimArm()
    fast.open()
    slow = _python_arm(SimArmConfig(), monkeypatch)
    assert fast._cwrite is not None and slow._cwrite is None
    m = fast.limits.tau_max_nm
    bad = [np.array([np.nan, 0.0, 0.0]), m * 1.01, -m * 1.5, np.array([np.inf, 0.0, 0.0]),
           np.zeros(4), [0.01, 0.0, 0.0], np.array([0.01, 0.0, 0.0], dtype=np.float32),
           np.array([[0.01, 0.0, 0.0]])]
    try:
        for tau in bad:
            outcomes = []
            for arm in (fast, slow):
                try:
                    arm.write(tau)
                    outcomes.append("accepted")
                except CommandRejected as exc:
                    outcomes.append(str(exc))
            assert outcomes[0] == outcomes[1], tau
            np.testing.assert_array_equal(bits(fast.read().q_rad), bits(slow.read().q_rad))
            assert fast.read().stamp_ns == slow.read().stamp_ns
    finally:
        fast.close()
        slow.close()
    with pytest.raises(NotOpen):
        fast.write(np.zeros(3))


def test_the_compiled_stamp_rounds_as_python_does():
    """The stamp is int(round(step * 1e9 / rate)): halves to even, as Python rounds."""
    states = lambda *a: ((0.0, 0.0, (), 0.0),) * 3  # noqa: E731
    from reflexd.drivers.types import ARM_STATE_FIELDS, ArmState

    for rate in (1000.0, 3.0, 7.0, 333.0, 2e9, 4e9 / 3):
        s = sim_arm._CSIM.Stepper(lambda *a, **k: None, lambda *a: None, states, 0, (0, 1, 2), 0, 0,
                                  (1.0,) * 3, (0.0,) * 3, (0.0,) * 3, 0.05)
        s.enable_sample(ArmState, [ArmState.__dict__[n] for n in ARM_STATE_FIELDS],
                        np.array([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0, 0, 0, 0, 0.1, 0.1]), 1.0, rate)
        for step in (1, 2, 3, 5, 7, 1001, 123457):
            state = s.write(np.zeros(3), [0.0, 0.0, 0.0], step)[0]
            want = int(round(step * 1e9 / rate))
            assert type(state.stamp_ns) is int and state.stamp_ns == want, (rate, step)
            assert state.buttons == 0 and not state.gimbal_rad.any()


def test_a_failed_open_leaves_no_compiled_write_behind(monkeypatch):
    """SimArm.write takes the compiled write without the lifecycle check, so an open
    that fails after PyBullet connected must not leave one armed: the write is then
    refused as before open (NotOpen), not sent to a disconnected simulation."""
    from reflexd.drivers.errors import NotOpen

    arm = SimArm()

    def failing_sample(*_a, **_k):
        raise RuntimeError("the first sample failed")

    monkeypatch.setattr(arm, "_take_sample", failing_sample)
    with pytest.raises(RuntimeError, match="first sample"):
        arm.open()
    assert arm._cstep is None and arm._cwrite is None
    with pytest.raises(NotOpen):
        arm.write(np.zeros(3))
    monkeypatch.undo()
    arm.open()  # and a later open arms it
    try:
        assert arm._cwrite is not None
        arm.write(np.zeros(3))
    finally:
        arm.close()
