"""Cartesian -> joint reference: consistent with the kinematics it came from."""

from __future__ import annotations

import numpy as np
import pytest

from reflexd.drivers.touch.model import TouchModel
from reflexd.skills.joint_reference import JointReference


def test_joint_reference_is_consistent_with_forward_kinematics():
    model = TouchModel()
    jr = JointReference(model)
    dt = 1e-3
    t = np.arange(0.0, 1.0, dt)
    w = 2 * np.pi * 0.7
    p = np.column_stack([0.10 + 0.04 * np.sin(w * t), 0.06 + 0.03 * np.cos(w * t),
                         0.03 + 0.01 * np.sin(2 * w * t)])
    v = np.gradient(p, dt, axis=0)
    a = np.gradient(v, dt, axis=0)
    q = np.empty_like(p)
    qd = np.empty_like(p)
    qdd = np.empty_like(p)
    for i in range(len(t)):
        q[i], qd[i], qdd[i] = (x.copy() for x in jr.step(p[i], v[i], a[i]))
    np.testing.assert_allclose(np.array([model.fk(x) for x in q]), p, atol=1e-9)
    inner = slice(5, -5)
    np.testing.assert_allclose(np.gradient(q, dt, axis=0)[inner], qd[inner], atol=2e-4)
    np.testing.assert_allclose(np.gradient(qd, dt, axis=0)[inner], qdd[inner], atol=2e-2)


def test_unreachable_reference_raises():
    jr = JointReference(TouchModel())
    with pytest.raises(ValueError):
        jr.step(np.array([5.0, 5.0, 5.0]), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError):
        jr.step(np.array([np.nan, 0.05, 0.02]), np.zeros(3), np.zeros(3))
