"""Tests of the Touch's closed-form rigid-body model, against PyBullet on the same URDF."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from importlib.resources import as_file

import numpy as np
import pytest

from reflexd.drivers.touch import kinematics as tk
from reflexd.drivers.touch.inertia import (
    DEFAULT_INERTIA,
    T_DEVICE_FROM_SERIAL,
    TIP_RADIUS_M,
    TOUCH_LIMITS,
    TouchInertia,
    device_from_serial,
    serial_from_device,
    serial_torque_from_device,
    urdf_resource,
)
from reflexd.drivers.touch.model import TouchModel

T = T_DEVICE_FROM_SERIAL
GEOM = tk.DEFAULT_GEOMETRY
MODELS = {False: TouchModel(), True: TouchModel(gripper=True)}


def random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) device joint angles uniformly inside the (coupled) joint limits."""
    lim = GEOM.limits_rad()
    v = rng.uniform(lim[:, 0], lim[:, 1], size=(n, 3))
    return np.stack([v[:, 0], v[:, 1], v[:, 1] + v[:, 2]], axis=1)


# -- the URDF carries exactly the model's parameters --------------------------------

def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split()]


@pytest.mark.parametrize("gripper", [False, True])
def test_urdf_mass_properties_and_geometry_equal_the_model(gripper: bool) -> None:
    with as_file(urdf_resource(gripper)) as path:
        root = ET.parse(path).getroot()
    links = {ln.get("name"): ln for ln in root.findall("link")}
    joints = {j.get("name"): j for j in root.findall("joint")}
    b = DEFAULT_INERTIA
    l1, l2 = GEOM.l1_m, GEOM.l2_m
    # name: (mass, COM xyz, (ixx, iyy, izz)) in the link frames documented in the URDF.
    expected = {
        "turret": (b.turret_mass_kg, (0, 0, 0),
                   (b.turret_tilt_inertia_kg_m2, b.turret_yaw_inertia_kg_m2, b.turret_tilt_inertia_kg_m2)),
        "upper_arm": (b.upper_mass_kg, (0, 0, b.upper_com_m),
                      (b.upper_inertia_pitch_kg_m2, b.upper_inertia_bend_kg_m2,
                       b.upper_inertia_axial_kg_m2)),
        "lower_arm": (b.lower_mass_kg, (0, -b.lower_com_m, 0),
                      (b.lower_inertia_pitch_kg_m2, b.lower_inertia_axial_kg_m2,
                       b.lower_inertia_bend_kg_m2)),
        "tip": ((b.gripper_mass_kg, (0, 0, 0), (b.gripper_inertia_kg_m2,) * 3) if gripper
                else (0.0, (0, 0, 0), (0.0, 0.0, 0.0))),
    }
    for name, (mass, com, diag) in expected.items():
        inertial = links[name].find("inertial")
        assert float(inertial.find("mass").get("value")) == pytest.approx(mass, rel=1e-12, abs=0)
        origin = inertial.find("origin")
        assert _floats(origin.get("xyz")) == pytest.approx(com, rel=1e-12, abs=1e-15)
        assert _floats(origin.get("rpy")) == [0.0, 0.0, 0.0]
        it = inertial.find("inertia")
        got = [float(it.get(k)) for k in ("ixx", "iyy", "izz")]
        assert got == pytest.approx(diag, rel=1e-12, abs=0), name
        assert [float(it.get(k)) for k in ("ixy", "ixz", "iyz")] == [0.0, 0.0, 0.0]
    # Joint frames and axes of the device convention (touch_kinematics' FK).
    geo = {"yaw": ((0, l2, -l1), (0, -1, 0)), "shoulder": ((0, 0, 0), (-1, 0, 0)),
           "elbow": ((0, 0, l1), (-1, 0, 0)), "tip": ((0, -l2, 0), None)}
    for name, (xyz, axis) in geo.items():
        j = joints[name]
        assert _floats(j.find("origin").get("xyz")) == pytest.approx(xyz, abs=1e-15)
        if axis is not None:
            assert _floats(j.find("axis").get("xyz")) == list(map(float, axis))
            assert float(j.find("dynamics").get("damping")) == 0.0
    lim = {"yaw": GEOM.base_limits_rad, "shoulder": GEOM.shoulder_limits_rad,
           "elbow": GEOM.elbow_limits_rad}
    for name, (lo, hi) in lim.items():
        el = joints[name].find("limit")
        assert (float(el.get("lower")), float(el.get("upper"))) == (lo, hi)
    # Only the tip collides: a ball of TIP_RADIUS_M on the tool point.
    for name, link in links.items():
        cols = link.findall("collision")
        if name == "tip":
            assert len(cols) == 1
            assert float(cols[0].find("geometry/sphere").get("radius")) == TIP_RADIUS_M
        else:
            assert cols == [], name


# -- against PyBullet on the same URDF ------------------------------------------

@pytest.fixture(scope="module")
def bullet():
    """One DIRECT client with both URDFs loaded, gravity along device -y."""
    import pybullet as p  # a required dependency: a missing one is an error, not a skip
    cid = p.connect(p.DIRECT)
    p.setGravity(0.0, -9.81, 0.0, physicsClientId=cid)
    bodies = {}
    for gripper in (False, True):
        with as_file(urdf_resource(gripper)) as path:
            bodies[gripper] = p.loadURDF(str(path), useFixedBase=True,
                                         flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
    yield p, cid, bodies
    p.disconnect(physicsClientId=cid)


# Both sides evaluate the same rigid-body model in double precision (measured
# differences are ~4e-16 relative), so 1e-9 of the scale leaves seven decades
# for round-off while a wrong term or inertia is off by 1e-4 or more.
RTOL = 1e-9


@pytest.mark.parametrize("gripper", [False, True])
def test_mass_matrix_and_inverse_dynamics_match_pybullet(bullet, gripper: bool) -> None:
    p, cid, bodies = bullet
    body, model = bodies[gripper], MODELS[gripper]
    rng = np.random.default_rng(20 + gripper)
    for q in random_q(rng, 100):
        qs = serial_from_device(q)
        m_pb = np.array(p.calculateMassMatrix(body, qs.tolist(), physicsClientId=cid))
        m_model = T.T @ model.mass_matrix(q) @ T
        np.testing.assert_allclose(m_pb, m_model, rtol=0, atol=RTOL * np.linalg.norm(m_model))
        qd_s = rng.uniform(-5.0, 5.0, 3)
        qdd_s = rng.uniform(-200.0, 200.0, 3)
        tau_pb = np.array(p.calculateInverseDynamics(body, qs.tolist(), qd_s.tolist(), qdd_s.tolist(),
                                                     physicsClientId=cid))
        qd, qdd = T @ qd_s, T @ qdd_s
        tau_dev = model.inverse_dynamics(q, qd, qdd)
        scale = (np.linalg.norm(model.mass_matrix(q) @ qdd)
                 + np.linalg.norm(model.coriolis(q, qd) @ qd) + np.linalg.norm(model.gravity(q)))
        np.testing.assert_allclose(tau_pb, T.T @ tau_dev, rtol=0, atol=RTOL * scale)
        np.testing.assert_allclose(serial_torque_from_device(tau_dev), T.T @ tau_dev, atol=1e-18)


def test_the_gripper_changes_the_dynamics(bullet) -> None:
    """The gripper check above would pass vacuously if both URDFs were the same arm."""
    p, cid, bodies = bullet
    q = np.array([0.2, 0.6, 1.0])
    qs = serial_from_device(q).tolist()
    g0 = p.calculateInverseDynamics(bodies[False], qs, [0.0] * 3, [0.0] * 3, physicsClientId=cid)
    g1 = p.calculateInverseDynamics(bodies[True], qs, [0.0] * 3, [0.0] * 3, physicsClientId=cid)
    assert abs(g1[2] - g0[2]) > 0.02  # N m: 0.03 kg at 0.13 m
    assert not np.allclose(MODELS[True].gravity(q), MODELS[False].gravity(q))


# -- structure of M, C, G -------------------------------------------------------

@pytest.mark.parametrize("gripper", [False, True])
def test_mass_matrix_is_symmetric_positive_definite(gripper: bool) -> None:
    model = MODELS[gripper]
    for q in random_q(np.random.default_rng(3), 300):
        m = model.mass_matrix(q)
        np.testing.assert_array_equal(m, m.T)
        assert np.linalg.eigvalsh(m).min() > 1e-5  # kg m^2
        assert m[0, 1] == m[0, 2] == 0.0


def _dM_dq(model: TouchModel, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """(k, i, j) central differences dM_ij / dq_k."""
    d = np.empty((3, 3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        d[k] = (model.mass_matrix(q + e) - model.mass_matrix(q - e)) / (2 * h)
    return d


@pytest.mark.parametrize("gripper", [False, True])
def test_coriolis_is_the_christoffel_form_and_mdot_minus_2c_is_skew(gripper: bool) -> None:
    model = MODELS[gripper]
    rng = np.random.default_rng(4)
    for q in random_q(rng, 100):
        qd = rng.uniform(-5, 5, 3)
        c = model.coriolis(q, qd)
        dm = _dM_dq(model, q)
        # C_ij = sum_k 1/2 (dM_ij/dq_k + dM_ik/dq_j - dM_jk/dq_i) qd_k
        c_fd = 0.5 * (np.einsum("kij,k->ij", dm, qd) + np.einsum("jik,k->ij", dm, qd)
                      - np.einsum("ijk,k->ij", dm, qd))
        np.testing.assert_allclose(c, c_fd, rtol=0, atol=1e-8)
        h = 1e-6
        m_dot = (model.mass_matrix(q + h * qd) - model.mass_matrix(q - h * qd)) / (2 * h)
        n = m_dot - 2 * c
        np.testing.assert_allclose(n, -n.T, rtol=0, atol=1e-8)
        assert np.abs(c).max() > 1e-5  # not vacuous


@pytest.mark.parametrize("gripper", [False, True])
def test_gravity_is_the_gradient_of_the_potential(gripper: bool) -> None:
    """M q̈ + C q̇ + G = τ, so G = +∂V/∂q (the torque that holds the arm)."""
    model = MODELS[gripper]
    h = 1e-6
    for q in random_q(np.random.default_rng(5), 100):
        grad = np.array([(model.potential_energy_j(q + h * e) - model.potential_energy_j(q - h * e))
                         / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(model.gravity(q), grad, rtol=0, atol=1e-9)
    # Upper arm horizontal: the shoulder holds the whole arm; lower arm down: nothing.
    g = model.gravity(np.array([0.0, 0.0, 0.0]))
    assert g[1] > 0.05 and g[2] == 0.0


def test_inverse_and_forward_dynamics_are_consistent() -> None:
    model = MODELS[False]
    rng = np.random.default_rng(6)
    for q in random_q(rng, 50):
        qd, qdd = rng.uniform(-5, 5, 3), rng.uniform(-100, 100, 3)
        tau = model.inverse_dynamics(q, qd, qdd)
        np.testing.assert_allclose(
            tau, model.mass_matrix(q) @ qdd + model.coriolis(q, qd) @ qd + model.gravity(q),
            rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(model.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-9)


def test_scaled_model_scales_masses_and_inertias() -> None:
    base = MODELS[False]
    q, qd = np.array([0.1, 0.8, 1.2]), np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(base.scaled(1.3, 7.0).gravity(q), 1.3 * base.gravity(q), rtol=1e-12)
    both = base.scaled(1.3, 1.3)
    np.testing.assert_allclose(both.mass_matrix(q), 1.3 * base.mass_matrix(q), rtol=1e-12)
    np.testing.assert_allclose(both.coriolis(q, qd), 1.3 * base.coriolis(q, qd), rtol=1e-12, atol=1e-18)
    # Inertia alone changes M but not G.
    only_i = base.scaled(1.0, 2.0)
    assert not np.allclose(only_i.mass_matrix(q), base.mass_matrix(q))
    np.testing.assert_array_equal(only_i.gravity(q), base.gravity(q))
    assert only_i.scaled(1.0, 0.5).inertia == base.inertia
    with pytest.raises(ValueError, match="mass_scale"):
        base.scaled(0.0, 1.0)


def test_gripper_is_a_composite_lower_body() -> None:
    b = DEFAULT_INERTIA
    g = MODELS[True]
    assert g.lower_mass_kg == pytest.approx(b.lower_mass_kg + b.gripper_mass_kg)
    c = (b.lower_mass_kg * b.lower_com_m + b.gripper_mass_kg * GEOM.l2_m) / g.lower_mass_kg
    assert g.lower_com_m == pytest.approx(c)
    assert MODELS[False].lower_mass_kg == b.lower_mass_kg


def test_inertia_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="upper_mass_kg"):
        TouchInertia(upper_mass_kg=-0.1)
    with pytest.raises(ValueError, match="triangle"):
        TouchInertia(lower_inertia_axial_kg_m2=1e-3)


# -- kinematics in the board frame ---------------------------------------------

def test_fk_ik_round_trip_in_the_board_frame_and_agreement_with_touch_kinematics() -> None:
    placement = tk.BoardPlacement((-0.1, 0.07, 0.09))
    model = TouchModel(placement=placement)
    q = random_q(np.random.default_rng(7), 500)
    q = q[GEOM.l1_m * np.cos(q[:, 1]) + GEOM.l2_m * np.sin(q[:, 2]) > 0.02]
    for qi in q:
        p = model.fk(qi)
        np.testing.assert_allclose(p, placement.device_to_board(tk.fk(qi)), atol=1e-15)
        np.testing.assert_allclose(model.ik(p), qi, atol=1e-9)
        np.testing.assert_allclose(model.ik(p), tk.ik(placement.board_to_device(p)), atol=1e-13)
    # The board's start corner and the paper's start are reachable with the default placement.
    start = np.array([0.02, 0.03, 0.0])
    np.testing.assert_allclose(MODELS[False].fk(MODELS[False].ik(start)), start, atol=1e-12)


def test_ik_refuses_what_touch_kinematics_refuses() -> None:
    model = MODELS[False]
    with pytest.raises(ValueError, match="out of the arm's reach"):
        model.ik(np.array([0.1, 0.05, 1.0]))
    # Reachable but only outside the limits (behind the base).
    behind = tk.device_to_board(np.array([0.0, 0.13, -0.25]))
    with pytest.raises(ValueError, match="outside the joint limits"):
        model.ik(behind)
    with pytest.raises(ValueError, match="shape"):
        model.ik(np.zeros(2))


def test_jacobian_and_its_derivative_match_finite_differences() -> None:
    model = TouchModel(placement=tk.BoardPlacement((-0.1, 0.07, 0.09)))
    rng = np.random.default_rng(8)
    h = 1e-6
    for q in random_q(rng, 100):
        jac = model.jacobian(q)
        fd = np.stack([(model.fk(q + h * e) - model.fk(q - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
        np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-9)
        qd = rng.uniform(-3, 3, 3)
        jd_fd = (model.jacobian(q + h * qd) - model.jacobian(q - h * qd)) / (2 * h)
        np.testing.assert_allclose(model.jacobian_dot(q, qd), jd_fd, rtol=0, atol=1e-8)


def test_out_arrays_are_filled_in_place_and_bad_shapes_refused() -> None:
    model = MODELS[False]
    q, qd = np.array([0.1, 0.5, 0.9]), np.array([0.3, -0.2, 0.1])
    m, c, g, j, o = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3)), np.zeros(3)
    assert model.mass_matrix(q, out=m) is m and np.array_equal(m, model.mass_matrix(q))
    assert model.coriolis(q, qd, out=c) is c and np.array_equal(c, model.coriolis(q, qd))
    assert model.gravity(q, out=g) is g and np.array_equal(g, model.gravity(q))
    assert model.jacobian_dot(q, qd, out=j) is j and np.array_equal(j, model.jacobian_dot(q, qd))
    assert model.inverse_dynamics(q, qd, qd, out=o) is o
    # Lists are accepted as well as arrays.
    np.testing.assert_array_equal(model.gravity([0.1, 0.5, 0.9]), g)
    with pytest.raises(ValueError, match="out"):
        model.mass_matrix(q, out=np.zeros(3))
    with pytest.raises(ValueError, match="q_rad"):
        model.gravity(np.zeros(4))


# -- conventions and limits --------------------------------------------------------

def test_serial_conversion_is_power_consistent() -> None:
    rng = np.random.default_rng(9)
    q_dev = rng.normal(size=3)
    np.testing.assert_allclose(device_from_serial(serial_from_device(q_dev)), q_dev, atol=1e-15)
    np.testing.assert_allclose(device_from_serial(q_dev), T @ q_dev, atol=1e-15)
    qd_s, tau_dev = rng.normal(size=3), rng.normal(size=3)
    power_dev = tau_dev @ (T @ qd_s)
    assert serial_torque_from_device(tau_dev) @ qd_s == pytest.approx(power_dev, rel=1e-12)
    # (T, 3) stacks convert row by row.
    stack = rng.normal(size=(4, 3))
    np.testing.assert_allclose(device_from_serial(stack), stack @ T.T, atol=1e-15)


def test_touch_limits() -> None:
    np.testing.assert_array_equal(TOUCH_LIMITS.tau_max_nm, [0.2, 0.35, 0.2])
    np.testing.assert_array_equal(TOUCH_LIMITS.qd_max_rad_s, [10.0] * 3)
    np.testing.assert_allclose(TOUCH_LIMITS.q_min_rad, [-0.98, 0.0, -0.81])
    np.testing.assert_allclose(TOUCH_LIMITS.q_max_rad, [0.98, 1.75, 3.0])
    # The box holds every configuration the coupled limits allow, and is the
    # tightest box that does (its corners are reached).
    q = random_q(np.random.default_rng(10), 5000)
    assert np.all((q >= TOUCH_LIMITS.q_min_rad) & (q <= TOUCH_LIMITS.q_max_rad))
    corner_lo = np.array([0.0, GEOM.shoulder_limits_rad[0], GEOM.shoulder_limits_rad[0]
                          + GEOM.elbow_limits_rad[0]])
    corner_hi = np.array([0.0, GEOM.shoulder_limits_rad[1], GEOM.shoulder_limits_rad[1]
                          + GEOM.elbow_limits_rad[1]])
    assert tk.within_limits(corner_lo) and tk.within_limits(corner_hi)
    assert corner_lo[2] == TOUCH_LIMITS.q_min_rad[2] and corner_hi[2] == TOUCH_LIMITS.q_max_rad[2]
    # Gravity never needs more than a fraction of the torque budget.
    for model in MODELS.values():
        g = np.array([model.gravity(qi) for qi in q])
        assert np.all(np.abs(g).max(axis=0) < 0.5 * TOUCH_LIMITS.tau_max_nm)
