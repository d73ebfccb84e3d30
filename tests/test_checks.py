"""reflexd.checks, and the configuration sections derived from the components' settings."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reflexd.checks import Bounds, bounded, check_fields, finite_number, integer, vec3
from reflexd.daemon.config.devices import MyoSection, TouchSection
from reflexd.daemon.config.sections import SimSection, SupervisorSection
from reflexd.daemon.config.values import ConfigError
from reflexd.daemon.safety.types import SupervisorConfig
from reflexd.drivers.myo.emg import MyoConfig
from reflexd.drivers.touch.config import TouchConfig
from reflexd.sim_backend.arm_config import SimArmConfig


@pytest.mark.parametrize("bounds, text", [
    (Bounds(gt=0), "a number > 0"), (Bounds(ge=0), "a number >= 0"), (Bounds(), "a number"),
    (Bounds(ge=0, le=1), "a number in [0, 1]"), (Bounds(gt=0, le=10), "a number > 0 and <= 10"),
])
def test_bounds_are_named_as_messages_say_them(bounds, text):
    assert bounds.describe() == text


def test_checks_name_the_value_and_normalise_it():
    assert finite_number(np.float32(2.5), "x", Bounds(gt=0)) == 2.5
    with pytest.raises(ValueError, match=r"^rate must be a finite number > 0, got inf$"):
        finite_number(float("inf"), "rate", Bounds(gt=0))
    with pytest.raises(ValueError, match=r"^flag must be a finite number, got True$"):
        finite_number(True, "flag")
    assert integer(np.int64(3), "n", Bounds(ge=1)) == 3
    with pytest.raises(ValueError, match=r"^n must be an integer from 1 to 99, got 100$"):
        integer(100, "n", Bounds(ge=1, le=99))
    assert vec3(np.array([1, 2, 3]), "p") == (1.0, 2.0, 3.0)
    for bad in ((1.0, 2.0), (1.0, float("nan"), 2.0), "abc", None):
        with pytest.raises(ValueError, match=r"^p must be 3 finite numbers"):
            vec3(bad, "p")
    with pytest.raises(ValueError, match=r"^p must be >= 0"):
        vec3((1, -1, 0), "p", nonneg=True)


def test_check_fields_checks_the_bounded_fields():
    @dataclasses.dataclass(frozen=True)
    class Settings:
        rate_hz: float = bounded(100.0, gt=0)
        count: int = bounded(1, ge=1)
        cutoff_hz: float | None = bounded(None, gt=0)

        def __post_init__(self) -> None:
            check_fields(self)

    assert Settings(rate_hz=5).rate_hz == 5.0 and isinstance(Settings(rate_hz=5).rate_hz, float)
    with pytest.raises(ValueError, match=r"^Settings\.count must be an integer >= 1, got 0$"):
        Settings(count=0)
    with pytest.raises(ValueError, match=r"^Settings\.cutoff_hz must be a finite number > 0"):
        Settings(cutoff_hz=-1.0)


@pytest.mark.parametrize("section, component", [
    (SupervisorSection, SupervisorConfig), (SimSection, SimArmConfig), (TouchSection, TouchConfig),
    (MyoSection, MyoConfig),
])
def test_a_derived_section_has_its_components_defaults(section, component):
    defaults = component()
    for key, field in section.FIELDS.items():
        assert getattr(section(), key) == getattr(defaults, field), key
    assert section().build() == defaults


def test_a_derived_section_names_the_key_of_a_refused_value():
    with pytest.raises(ConfigError) as e:
        SupervisorSection(stop_ramp_s=-1.0)
    assert e.value.key == "supervisor.stop_ramp_s"
    with pytest.raises(ConfigError) as e:
        TouchSection(velocity_filter_hz=600.0).touch_config(1000.0)
    assert e.value.key == "touch.velocity_filter_hz" and "rate_hz / 2" in str(e.value)
    assert SimSection(obstacles_m=[[0.1, 0.05, 0.04]]).arm_config(500.0).obstacles_board_m == (
        (0.1, 0.05, 0.04),)
