"""reflexd: skill learning from demonstrations and a fixed-rate impedance controller.

Sub-packages: :mod:`reflexd.skills` (pure numpy skills), :mod:`reflexd.drivers`
(device interfaces and value types), :mod:`reflexd.sim_backend` (simulated
devices and the synthetic demonstrator), :mod:`reflexd.daemon` (recordings,
CLI, later the control loop). Importing this package imports no vendor SDK and
no PyBullet.
"""

__version__ = "0.1.0"
