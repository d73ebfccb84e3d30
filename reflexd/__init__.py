"""reflexd: skill learning from demonstrations and a fixed-rate impedance controller.

Layers, each importing only those below it:

* :mod:`reflexd.skills` -- the learning and control mathematics (DMPs, broad
  learning, fuzzy generalisation, EMG stiffness, the TDE impedance law);
  numpy/scipy, with the tick's kernels also compiled.
* :mod:`reflexd.drivers` -- the device interfaces (arm, EMG, gripper, joint
  actuator), their value types and errors, and the hardware backends.
* :mod:`reflexd.sim_backend` -- simulated devices (PyBullet arm, MYO armband)
  and the synthetic demonstrator.
* :mod:`reflexd.daemon` -- the ``reflexd`` command, configuration, control
  loop, safety supervisor, control socket, run logs and recordings.

Modules of this package itself, usable from every layer:

* ``surface`` -- :func:`~reflexd.surface.lazy_surface`, the lazy public names of
  every package.
* ``checks`` -- the value checks every layer shares (finite numbers and their
  ranges, 3-vectors, matrices, string lists), each raising ``ValueError``
  that names the value.
* ``compiled`` -- :func:`~reflexd.compiled.load`, the optional C kernels of the
  control tick (the same bits as their Python code) and ``REFLEXD_KERNELS=python``,
  which turns them off.

``import reflexd`` imports none of the layers; each is imported on first use
(``reflexd.skills`` after a bare ``import reflexd`` works). No layer's package
imports its modules before one of its names is used, so importing a package
loads no vendor SDK, no PyBullet and no matplotlib.
"""

from reflexd.surface import lazy_surface

__version__ = "0.1.0"

__getattr__, __dir__, _layers = lazy_surface(__name__, {
    "reflexd.daemon": ("daemon",),
    "reflexd.drivers": ("drivers",),
    "reflexd.sim_backend": ("sim_backend",),
    "reflexd.skills": ("skills",),
})
__all__ = ["__version__", *_layers]
