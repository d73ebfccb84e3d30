"""The compiled tick kernels against the Python float kernels: the same bits.

``reflexd.skills._ckernels`` (the joint reference and the TDE law for the
Touch's model) must give exactly the numbers of the Python code in
``joint_reference.py`` and ``impedance.py``, whose expressions it transcribes:
on random reachable points and law inputs for every kind of gains, through
resets and refusals, and in closed loop on the simulated arm. It must be built
wherever the package is installed (a C compiler is part of the install), so its
absence fails here unless ``REFLEXD_KERNELS=python`` asks for the Python kernels.

Also: the IK's one formula change (``math.hypot`` -> the square root of the sum
of squares, which compiled code computes to the same bit) is within 1e-12
relative of the old formula. And the DMP reference stepper's compiled tick
(d = 1 and 3) against its Python floats, through a re-plan's splice.
"""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest

from reflexd.daemon.loop.closed_loop import run_closed_loop
from reflexd.drivers.touch.inertia import TOUCH_LIMITS
from reflexd.drivers.touch.model import TouchModel
from reflexd.sim_backend.arm import SimArm
from reflexd.sim_backend.arm_config import SimArmConfig
from reflexd.skills import kernels
from reflexd.skills.frames import TaskFrame
from reflexd.skills.generalize import generalize, reference_steppers
from reflexd.skills.impedance import ImpedanceGains, TdeImpedanceLaw
from reflexd.skills.joint_reference import JointReference
from reflexd.skills.zoh import DMPStepper

TMAX = TOUCH_LIMITS.tau_max_nm
L = 0.001
LAW_ARRAYS = ("tau_nm", "tau_unclamped_nm", "tau_e_hat_nm", "k_imp_nm_s_rad", "r_rad_s", "e_rad",
              "ed_rad_s", "saturated")
GAINS = {
    "default": ImpedanceGains(),
    "unbounded": ImpedanceGains(tde_bound_nm=None),
    "computed torque": ImpedanceGains(tde=False),
    "literal, exact inertia": ImpedanceGains(law="literal", inertia_gain=1.0, accel_cutoff_hz=None),
    "per joint": ImpedanceGains(ks_nm_s_rad=(0.02, 0.05, 0.03), tde_bound_nm=(0.02, 0.04, 0.03),
                                tde_track_bound_nm=(0.1, 0.0, 0.2)),
    "paper's numbers": ImpedanceGains(ks_nm_s_rad=10.0, gamma=100.0, eps_nm=1.0),
}

pytestmark = pytest.mark.skipif(os.environ.get(kernels.ENV_VAR, "").lower() == "python",
                                reason="REFLEXD_KERNELS=python asks for the Python kernels")


@pytest.fixture
def python_kernels(monkeypatch):
    """Construct with the Python kernels while the fixture is active."""
    def make(factory, *args, **kw):
        with monkeypatch.context() as m:
            m.setattr(kernels, "_MODULE", None)
            return factory(*args, **kw)
    return make


def bits(a) -> np.ndarray:
    return np.asarray(a, dtype=float).view(np.uint64)


def test_the_compiled_kernels_are_built_and_chosen():
    assert kernels.KIND == "c" and kernels.compiled() is not None
    model = TouchModel()
    assert TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L).kernel == "c"
    assert JointReference(model).kernel == "c"

    class Other:  # a model the compiled kernels do not know runs the Python kernels
        def __getattr__(self, name):
            if name == "kernel_constants":
                raise AttributeError(name)
            return getattr(model, name)
    assert TdeImpedanceLaw(Other(), ImpedanceGains(), TMAX, L).kernel == "python"
    assert JointReference(Other()).kernel == "python"


def test_a_law_keeps_its_model():
    law = TdeImpedanceLaw(TouchModel(), ImpedanceGains(), TMAX, L)
    with pytest.raises(AttributeError):
        law.model = TouchModel(gripper=True)


def law_inputs(rng, n: int, spread: float):
    """n ticks of (q, qd, q_des, qd_des, qdd_des, X): a smooth walk with noise."""
    q = np.array([0.0, 0.6, 0.5])
    for _ in range(n):
        q = q + rng.normal(0, 2e-3, 3)
        qd = rng.normal(0, 0.5, 3)
        yield (q.copy(), qd, q + rng.normal(0, spread, 3), qd + rng.normal(0, 10 * spread, 3),
               rng.normal(0, 5.0, 3), float(rng.uniform(0.5, 3.0)))


def assert_same_terms(a, b, where) -> None:
    for f in LAW_ARRAYS:
        np.testing.assert_array_equal(bits(getattr(a, f)), bits(getattr(b, f)), err_msg=f"{f} at {where}")
    assert bits(a.v_lyapunov) == bits(b.v_lyapunov), where


@pytest.mark.parametrize("name", list(GAINS))
@pytest.mark.parametrize("delay", [0, 1, 3])
@pytest.mark.parametrize("gripper", [False, True])
def test_the_compiled_law_gives_the_python_bits(name, delay, gripper, python_kernels):
    model = TouchModel(gripper=gripper)
    c = TdeImpedanceLaw(model, GAINS[name], TMAX, L, delay_ticks=delay)
    p = python_kernels(TdeImpedanceLaw, model, GAINS[name], TMAX, L, delay_ticks=delay)
    assert (c.kernel, p.kernel) == ("c", "python")
    spread = 0.05 if name == "per joint" else 0.003
    saturated = bounded = 0
    for i, (q, qd, qs, vs, acc, x) in enumerate(law_inputs(np.random.default_rng(11), 1200, spread)):
        if i in (400, 401, 900):
            c.reset()
            p.reset()
        assert_same_terms(c.step(q, qd, qs, vs, acc, x), p.step(q, qd, qs, vs, acc, x), i)
        saturated += int(c.terms.saturated.any())
        bounded += int(np.any(c.terms.tau_e_hat_nm != 0.0))
    assert bounded > 1000 or not GAINS[name].tde
    if name in ("per joint", "paper's numbers"):
        assert saturated > 100  # the clamp was exercised


def test_the_compiled_law_takes_other_inputs_as_the_python_law_does(python_kernels):
    model = TouchModel()
    c = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L)
    p = python_kernels(TdeImpedanceLaw, model, ImpedanceGains(), TMAX, L)
    for i, (q, qd, qs, vs, acc, x) in enumerate(law_inputs(np.random.default_rng(3), 50, 0.01)):
        # lists, float32, a strided view: each as its float64 values
        args = (list(q), qd.astype(np.float32), np.repeat(qs, 2)[::2], tuple(vs), acc, x)
        assert_same_terms(c.step(*args), p.step(*args), i)
    with pytest.raises(ValueError, match=r"\(3,\) each"):
        c.step(np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 1.0)


def test_the_compiled_law_refuses_as_the_python_law_and_keeps_its_state(python_kernels):
    model = TouchModel()
    c = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L)
    p = python_kernels(TdeImpedanceLaw, model, ImpedanceGains(), TMAX, L)
    rng = np.random.default_rng(5)
    ticks = list(law_inputs(rng, 60, 0.01))
    q, z = np.array([0.0, 0.6, 0.5]), np.zeros(3)
    big = np.array([1e308, 1e308, 0.0])  # finite, but their sum overflows
    bad = [(q, z, q, z, z, float("nan")), (q, z, q, z, z, -1.0),
           (np.array([0.0, np.nan, 0.5]), z, q, z, z, 1.0), (q, np.array([np.inf, 0, 0]), q, z, z, 1.0),
           (q, z, q, z, np.array([0, 0, -np.inf]), 1.0), (q, z, q, big, z, 1.0)]
    for i, args in enumerate(ticks):
        if i % 10 == 5:
            refusal = bad[(i // 10) % len(bad)]
            with pytest.raises(ValueError) as got:
                c.step(*refusal)
            with pytest.raises(ValueError) as want:
                p.step(*refusal)
            assert str(got.value) == str(want.value)
            assert_same_terms(c.terms, p.terms, f"refusal {i}")
        assert_same_terms(c.step(*args), p.step(*args), i)


def reachable(rng, model: TouchModel, n: int):
    lo, hi = np.array([-0.8, 0.1, -0.3]), np.array([0.8, 1.6, 0.9])
    for _ in range(n):
        q = rng.uniform(lo, hi)
        q[2] = q[1] + rng.uniform(-0.2, 1.2)
        yield model.fk(q), rng.normal(0, 0.2, 3), rng.normal(0, 3.0, 3)


@pytest.mark.parametrize("gripper", [False, True])
def test_the_compiled_joint_reference_gives_the_python_bits_and_refusals(gripper, python_kernels):
    model = TouchModel(gripper=gripper)
    c, p = JointReference(model), python_kernels(JointReference, model)
    rows = np.zeros((3, 3))
    done = refused = 0
    rng = np.random.default_rng(9)
    # poses in the joint ranges, and points anywhere near the arm (many out of reach
    # or beyond a joint's range)
    anywhere = [(rng.uniform(-0.25, 0.35, 3), rng.normal(0, 0.2, 3), rng.normal(0, 3, 3)) for _ in range(999)]
    points = [*reachable(rng, model, 3000), *anywhere]
    for p_m, v, a in points:
        rows[:] = p_m, v, a
        try:
            want = [x.copy() for x in p.step(p_m, v, a)]
        except ValueError as e:
            with pytest.raises(ValueError) as got:
                c.step(p_m, v, a)
            assert str(got.value) == str(e)
            with pytest.raises(ValueError) as got:
                c.step_rows(rows)
            assert str(got.value) == str(e)
            refused += 1
            continue
        for got in (c.step(p_m, v, a), c.step_rows(rows), c.step_rows(rows.T.copy().T)):
            np.testing.assert_array_equal(bits(np.stack(got)), bits(np.stack(want)))
        done += 1
    assert done > 2500 and refused > 500
    for far in ([0.0, 0.0, 5.0], [np.nan, 0.0, 0.0]):
        with pytest.raises(ValueError) as got:
            c.step(np.array(far), np.zeros(3), np.zeros(3))
        with pytest.raises(ValueError) as want:
            p.step(np.array(far), np.zeros(3), np.zeros(3))
        assert str(got.value) == str(want.value)


def test_the_compiled_joint_reference_refuses_a_small_determinant_as_the_python_code(python_kernels):
    model = TouchModel()
    # every Touch Jacobian is "singular" against a limit of 1 m^3/rad^3
    c, p = JointReference(model, min_abs_det=1.0), python_kernels(JointReference, model, min_abs_det=1.0)
    for p_m, v, a in reachable(np.random.default_rng(4), model, 20):
        before = [x.copy() for x in (c.qd, c.qdd)]
        with pytest.raises(ValueError, match="singularity") as got:
            c.step(p_m, v, a)
        with pytest.raises(ValueError) as want:
            p.step(p_m, v, a)
        assert str(got.value) == str(want.value)
        # q is written before the check, qd and qdd are not
        np.testing.assert_array_equal(bits(c.q), bits(p.q))
        np.testing.assert_array_equal(np.stack([c.qd, c.qdd]), np.stack(before))


def test_the_ik_square_root_is_within_1e_12_of_hypot():
    model = TouchModel()
    worst = 0.0
    n = 0
    for p_m, _, _ in reachable(np.random.default_rng(1), model, 3000):
        try:
            q = model.ik(p_m)
        except ValueError:
            continue
        old = _ik_with_hypot(model, p_m)
        worst = max(worst, float(np.max(np.abs(q - old)) / np.max(np.abs(old))))
        n += 1
    assert n > 2000 and worst <= 1e-12, worst


def _ik_with_hypot(model: TouchModel, p_board: np.ndarray) -> np.ndarray:
    """The Touch's IK as it was computed with math.hypot."""
    R = np.array(model.placement.R_device_board, dtype=float)
    px, py, pz = (R @ p_board + np.asarray(model.placement.p_device_board_m, dtype=float)).tolist()
    l1, l2 = model.geometry.l1_m, model.geometry.l2_m
    hx, hz = -px, pz + l1
    r = math.hypot(hx, hz)
    yv = py - l2
    c = (r * r + yv * yv - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    delta = -math.acos(min(1.0, max(-1.0, c)))
    q2 = math.atan2(yv, r) - math.atan2(l2 * math.sin(delta), l1 + l2 * math.cos(delta))
    return np.array([math.atan2(hx, hz), q2, q2 + delta + 0.5 * math.pi])


@pytest.mark.parametrize("plant", [{}, dict(encoder_resolution_rad=4.1e-4, push=((0.0, 1.0, 0.0), 1.2, 0.3))])
def test_closed_loop_on_the_simulated_arm_gives_the_same_bits(learned_skill, plant, python_kernels):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005]),
                   np.array([0.10, 0.05, 0.04]), 0.9)
    model = TouchModel()
    cfg = dataclasses.replace(SimArmConfig(q0_rad=tuple(model.ik(g.x[0])),
                                           obstacles_board_m=((0.10, 0.05, 0.04),)), **plant)
    n = g.t_s.shape[0] + 300
    logs = []
    for make in (lambda f, *a: f(*a), python_kernels):
        pos, stiff = reference_steppers(learned_skill, g)
        law, jr = make(TdeImpedanceLaw, model, ImpedanceGains(), TMAX, L), make(JointReference, model)
        with SimArm(cfg) as arm:
            logs.append(run_closed_loop(arm, law, pos, stiff, jr, n))
    new, ref = logs
    for f in ("tau_nm", "tau_unclamped_nm", "tau_e_hat_nm", "q_rad", "qd_rad_s", "p_m", "p_ref_m",
              "q_ref_rad", "qd_ref_rad_s", "stiffness", "v_lyapunov", "saturated"):
        np.testing.assert_array_equal(bits(getattr(new, f)), bits(getattr(ref, f)), err_msg=f)


@pytest.mark.parametrize("frame", ["learned", "rotated"])
def test_the_compiled_stepper_gives_the_python_bits_through_a_splice(learned_skill, frame, python_kernels):
    g = generalize(learned_skill, np.array([0.04, 0.06, 0.005]), np.array([0.18, 0.04, 0.005]),
                   np.array([0.10, 0.05, 0.04]), 0.9)
    pairs = zip(reference_steppers(learned_skill, g), python_kernels(reference_steppers, learned_skill, g),
                strict=True)
    for c, p in pairs:
        if frame == "rotated":  # a general task frame: every entry of R^T and the origin count
            c, p = _rotated(c), python_kernels(_rotated, p)
        assert (c.kernel, p.kernel) == ("c", "python") and c.d in (1, 3)
        for k in range(c.n_steps // 2):
            np.testing.assert_array_equal(bits(c.step()), bits(p.step()), err_msg=f"d={c.d} tick {k}")
        sc, sp = c.state(), p.state()
        assert sc.k == sp.k
        np.testing.assert_array_equal(bits(np.stack([sc.x, sc.v])), bits(np.stack([sp.x, sp.v])))
        # a re-plan swaps the forcing table at the current tick
        rows = np.random.default_rng(1).normal(0, 50, (300, c.d))
        c.replace_forcing(c.splice(c.k, rows))
        p.replace_forcing(p.splice(p.k, rows))
        for k in range(c.n_steps - c.k + 400):
            np.testing.assert_array_equal(bits(c.step()), bits(p.step()), err_msg=f"d={c.d} after {k}")
        assert c.done and p.done
        c.reset()
        p.reset()
        for _ in range(50):
            np.testing.assert_array_equal(bits(c.step()), bits(p.step()))


def _rotated(st: DMPStepper) -> DMPStepper:
    """A stepper like ``st`` in a task frame turned by a random rotation, its origin shifted."""
    R = np.linalg.qr(np.random.default_rng(st.d).normal(size=(st.d, st.d)))[0]
    fr = TaskFrame(st.frame.origin + 0.01, R, st.frame.length)
    return DMPStepper(st._zf, st.forcing[:-1].copy(), st.forcing[-1].copy(), fr, st.tau_s, st.dt_s)


def test_the_compiled_kernels_allocate_nothing_on_fresh_input_arrays():
    # a new array per tick, as an arm's sample brings, kept alive as the supervisor's
    # ring keeps samples: reading it must leave nothing behind (no buffer export)
    import tracemalloc
    model = TouchModel()
    law, jr = TdeImpedanceLaw(model, ImpedanceGains(), TMAX, L), JointReference(model)
    inputs = list(law_inputs(np.random.default_rng(8), 2000, 0.003))
    rows = [np.stack([model.fk(q), np.zeros(3), np.zeros(3)]) for q, *_ in inputs]
    for i in range(200):  # warm up
        law.step(*inputs[i])
        jr.step_rows(rows[i])
    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        for i in range(200, 2000):
            law.step(*inputs[i])
            jr.step_rows(rows[i])
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert after - before < 512, after - before
