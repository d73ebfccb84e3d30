"""The skills: learning from demonstrations and the control law, in numpy/scipy
(and one optional C extension for the control tick's arithmetic, ``kernels``).

Imports nothing of reflexd's other layers and no device library.

Modules:

* ``dmp`` -- the discrete dynamic movement primitive in a task frame (:class:`DMP`).
* ``zoh`` -- the DMP's transformation system discretised exactly, stepped per tick.
* ``frames`` -- task frames, the frame a DMP integrates a task in.
* ``smoothing`` -- Savitzky-Golay derivatives of sampled paths.
* ``bls`` -- broad-learning enhancement nodes.
* ``ridge`` -- exact ridge solvers, batch and incremental over column blocks.
* ``greville`` -- the Greville pseudo-inverse update, for comparison only.
* ``reactive`` -- reactive skills: forcing terms added to the ordinary DMP.
* ``fuzzy`` -- the fuzzy rule base that blends reactive styles.
* ``skill`` -- the whole skill, :func:`learn_skill` and :func:`update_skill`.
* ``generalize`` -- a learned skill generalised to a new task
  (``from reflexd.skills.generalize import generalize``: the function shares
  its module's name, so it is not a name of this package).
* ``replan`` -- the rest of a running reference re-planned for an obstacle that
  appears during the motion (:func:`replan`).
* ``skillfile`` -- the versioned JSON skill file.
* ``emg_calibration`` -- the EMG calibration and stiffness map.
* ``emg`` -- raw EMG to the muscle stiffness factor.
* ``joint_reference`` -- a Cartesian reference to a joint reference.
* ``impedance`` -- the time-delay-estimation adaptive impedance law.
* ``kernels`` -- which arithmetic the joint reference and the law run: the
  compiled extension ``_ckernels`` or their Python float code (the same bits).
* ``_checks``, ``_fuzzy_kernels`` -- private helpers of the modules above.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.skills.dmp": ("DMP", "Rollout"),
    "reflexd.skills.zoh": ("DMPStepper", "ForcingSplice", "StepperState", "ZohFilter"),
    "reflexd.skills.frames": ("TaskFrame", "task_frame"),
    "reflexd.skills.smoothing": ("smooth_derivatives",),
    "reflexd.skills.bls": ("EnhancementGroup", "make_group", "make_group_from_seed"),
    "reflexd.skills.ridge": ("IncrementalRidge", "NearlyDependentColumnsError", "ridge_solve"),
    "reflexd.skills.reactive": ("ReactiveBasis", "ReactiveFit", "fit_reactive"),
    "reflexd.skills.fuzzy": ("BlendInfo", "RuleBase"),
    "reflexd.skills.skill": ("Demo", "LearnConfig", "LearningStatistics", "Skill", "learn_skill",
                             "update_skill"),
    "reflexd.skills.generalize": ("GeneralizationError", "Generalized", "reference_steppers",
                                  "strategy_value"),
    "reflexd.skills.skillfile": ("MAX_JSON_DEPTH", "SkillFileError", "dumps_skill", "load_skill",
                                 "loads_skill", "save_skill", "skill_from_dict", "skill_hash",
                                 "skill_to_dict"),
    "reflexd.skills.emg_calibration": ("EmgCalibration", "StiffnessMap"),
    "reflexd.skills.emg": ("EmgStiffnessFilter", "estimate_calibration", "stiffness_offline"),
    "reflexd.skills.joint_reference": ("JointReference", "KinematicModel"),
    "reflexd.skills.impedance": ("DynamicsModel", "ImpedanceGains", "JointPD", "LawTerms",
                                 "TdeImpedanceLaw"),
})
