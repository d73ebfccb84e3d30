"""The Touch model's compiled sample arrays against its Python code: the same bits.

``TouchModel.sample_arrays`` makes a simulated sample's four arrays (q, qd, the
zero gimbal and the tool point fk(q)) in ``reflexd.drivers.touch._cmodel`` when it
is built; the arrays must equal, bit for bit, those the Python code makes, for
the plain and the gripper model and another board placement, and each call's
arrays must be new. The extension must be built wherever the package is
installed, unless ``REFLEXD_KERNELS=python`` asks for the Python code.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from reflexd import compiled
from reflexd.drivers.touch import model as model_module
from reflexd.drivers.touch.kinematics import BoardPlacement
from reflexd.drivers.touch.model import TouchModel

pytestmark = pytest.mark.skipif(os.environ.get(compiled.ENV_VAR, "").lower() == "python",
                                reason="REFLEXD_KERNELS=python asks for the Python code")


def bits(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64).view(np.uint64)


@pytest.mark.parametrize("model", [TouchModel(), TouchModel(gripper=True),
                                   TouchModel(placement=BoardPlacement(p_device_board_m=(-0.1, 0.07, 0.11)))],
                         ids=["plain", "gripper", "placed"])
def test_the_compiled_sample_arrays_are_the_python_bits(model, monkeypatch):
    assert model_module._CMODEL is not None
    rng = np.random.default_rng(2)
    previous = None
    for _ in range(5000):
        q = rng.uniform([-1.0, -0.2, -0.5], [1.0, 1.6, 1.5]).tolist()
        qd = rng.normal(0, 2.0, 3).tolist()
        got = model.sample_arrays(q, qd)
        with monkeypatch.context() as m:
            m.setattr(model_module, "_CMODEL", None)
            want = model.sample_arrays(q, qd)
        for a, b in zip(got, want, strict=True):
            assert a.dtype == np.float64 and a.shape == (3,) and a.flags.c_contiguous and a.flags.writeable
            np.testing.assert_array_equal(bits(a), bits(b))
        if previous is not None:  # new arrays every call: a sample kept is never overwritten
            assert all(a is not b and not np.shares_memory(a, b) for a, b in zip(got, previous, strict=True))
        previous = got


def test_the_compiled_sample_arrays_take_python_and_numpy_numbers():
    model = TouchModel()
    a = model.sample_arrays(np.array([0.1, 0.6, 0.5]), (np.float64(0.0), 1, 2.0))
    np.testing.assert_array_equal(a[1], [0.0, 1.0, 2.0])
    with pytest.raises(TypeError):
        model.sample_arrays(["x", 0.6, 0.5], [0.0, 0.0, 0.0])


@pytest.mark.parametrize("model", [TouchModel(), TouchModel(gripper=True),
                                   TouchModel(placement=BoardPlacement(p_device_board_m=(-0.1, 0.07, 0.11)))],
                         ids=["plain", "gripper", "placed"])
def test_the_compiled_jacobian_is_the_python_bits(model, monkeypatch):
    rng = np.random.default_rng(6)
    for _ in range(3000):
        q = rng.uniform([-1.0, -0.2, -0.5], [1.0, 1.6, 1.5])
        got = model.jacobian(q)
        with monkeypatch.context() as m:
            m.setattr(model_module, "_CMODEL", None)
            want = model.jacobian(q)
        assert got.shape == (3, 3) and got.flags.c_contiguous and got is not model.jacobian(q)
        np.testing.assert_array_equal(bits(got), bits(want))
        out = np.empty((3, 3))  # an out= array takes the Python code, the same bits
        assert model.jacobian(q, out=out) is out
        np.testing.assert_array_equal(bits(out), bits(want))
