"""Shared fixtures: one synthetic data set and one learned skill per test session."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="session")
def synthetic_trials():
    from reflexd.sim_backend.demonstrator import synthesize

    return synthesize(trials_per_condition=3, seed=7)


@pytest.fixture(scope="session")
def learned_skill(synthetic_trials):
    from reflexd.daemon.learn import learn_from_trials

    return learn_from_trials(synthetic_trials)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
