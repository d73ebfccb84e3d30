"""Markers of the driver tests."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "needs(*hooks): an Arm contract test that runs only on the backend "
                                       "cases offering these hooks (tests/drivers/test_arm_contract.py)")
