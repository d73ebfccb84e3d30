"""Shared fixtures: one synthetic data set and one learned skill per test session."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_addoption(parser: pytest.Parser) -> None:
    """Hardware-in-the-loop runs, off unless asked for: the contract tests then
    also run on the real device."""
    group = parser.getgroup("reflexd hardware", "run the device contract tests on real hardware")
    group.addoption("--hil-touch", action="store_true", default=False,
                    help="also run the Arm contract on a Touch through the installed libHD.so")
    group.addoption("--hil-myo", metavar="ADDRESS", default=None,
                    help="also run the Emg contract on the MYO armband with this MAC address "
                         "(or 'any' for the first one advertising)")
    group.addoption("--hil-dynamixel", metavar="PORT", default=None,
                    help="also run the gripper tests on a Dynamixel servo id 1 on this serial port")
    group.addoption("--hil-can", metavar="INTERFACE:CHANNEL", default=None,
                    help="also run the actuator tests on a MIT-mode motor id 1 on this CAN bus "
                         "(e.g. socketcan:can0)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil(option): a hardware test, collected only when the "
                                       "command line gives that option (e.g. --hil-can)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Hardware tests (``@pytest.mark.hil("--hil-...")``) are deselected, not
    skipped, unless their option is given: a plain run does not list them."""
    keep, drop = [], []
    for item in items:
        mark = item.get_closest_marker("hil")
        wanted = mark is None or config.getoption(mark.args[0])
        (keep if wanted else drop).append(item)
    if drop:
        config.hook.pytest_deselected(items=drop)
        items[:] = keep


@pytest.fixture(autouse=True)
def _private_state_dir(tmp_path_factory, monkeypatch):
    """Every test latches its stops in a state directory of its own: a FAULT a test
    provokes must not refuse the next test's run, nor the user's real ones."""
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.mktemp("state")))


@pytest.fixture(scope="session")
def synthetic_trials():
    from reflexd.sim_backend.demonstrator.trials import synthesize

    return synthesize(trials_per_condition=3, seed=7)


@pytest.fixture(scope="session")
def learned_skill(synthetic_trials):
    from reflexd.daemon.recording.learn import learn_from_trials

    return learn_from_trials(synthetic_trials)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def stub_path(tmp_path_factory):
    """The libHD stub, compiled once per test session (tests/standins/hdstub.py)."""
    from standins import hdstub

    return hdstub.build_stub(tmp_path_factory.mktemp("hdstub"))


@pytest.fixture
def stub(stub_path):
    """A handle on the stub's controls, reset before and after the test."""
    from standins import hdstub

    s = hdstub.StubHD(stub_path)
    s.reset()
    yield s
    s.reset()
