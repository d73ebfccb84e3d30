"""What every arm with the Touch's mechanics shares: :class:`TouchModelArm`.

The device (:class:`~reflexd.drivers.touch.arm.TouchArm`) and any simulation of
it present the *nominal* :class:`~reflexd.drivers.touch.model.TouchModel` of
their configuration's board placement and gripper, and a servo period of
``1 / rate_hz``.
"""

from __future__ import annotations

from reflexd.drivers.arm import Arm, ArmLimits
from reflexd.drivers.touch.kinematics import BoardPlacement
from reflexd.drivers.touch.model import TouchModel

__all__ = ["TouchModelArm"]


class TouchModelArm(Arm):
    """An :class:`~reflexd.drivers.arm.Arm` whose model is the nominal Touch.

    Args:
        placement: where the device stands on the board.
        gripper: whether the gripper is mounted on the stylus (its mass is in the model).
        rate_hz: the servo rate, Hz (> 0; the configuration has checked it).

    ``limits`` are the model's (a subclass that learns them from the device overrides it).
    """

    def __init__(self, placement: BoardPlacement, gripper: bool, rate_hz: float) -> None:
        super().__init__()
        self._model = TouchModel(placement=placement, gripper=gripper)
        self._period_s = 1.0 / rate_hz

    @property
    def limits(self) -> ArmLimits:
        return self._model.limits

    @property
    def model(self) -> TouchModel:
        """The nominal model: what a controller may know of the arm (never a simulated plant's error)."""
        return self._model

    @property
    def period_s(self) -> float:
        """The servo period, s."""
        return self._period_s
