"""The simulated human demonstrator: synthetic, seeded demonstrations and the hand that plays them.

Everything here is a modelling choice, not a measurement: the trials made
from it carry ``synthetic=True``.

Modules:

* ``config`` -- the demonstrator's parameters and the paper's conditions
  (:class:`DemoConfig`).
* ``path`` -- the noise-free path of a demonstration: task frame, reaction
  bump, path model and clock.
* ``trials`` -- seeded, deterministic synthetic demonstrations
  (:func:`synthesize`).
* ``hand`` -- the simulated operator's hand that plays a demonstration on the
  simulated arm (:class:`SimHand`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.sim_backend.demonstrator.config": ("DemoConfig", "condition_labels", "obstacle_for"),
    "reflexd.sim_backend.demonstrator.path": ("reaction_bump", "task_frame"),
    "reflexd.sim_backend.demonstrator.trials": ("GENERATOR_NAME", "DemoMotion", "synthesize",
                                                "synthesize_condition", "synthesize_motion",
                                                "synthesize_trial"),
    "reflexd.sim_backend.demonstrator.hand": ("HandTrial", "SimHand"),
})
