"""The safety supervisor: states, checks and the stop ramp, between the law and the arm.

Modules:

* ``types`` -- the supervisor's value types: states, events, checks, verdicts
  and settings.
* ``supervisor`` -- the state machine and the per-tick checks between the
  impedance law and ``arm.write`` (:class:`Supervisor`).
* ``latch`` -- a FAULT or ESTOP recorded in the state directory, so that it
  outlives the process until ``reflexd reset`` (:class:`StopLatch`).
* ``workspace`` -- whether a whole planned reference stays inside the
  supervisor's workspace, checked before a task is accepted
  (:func:`check_reference_inside`).
* ``instance`` -- one run per state directory: an exclusive lock taken before
  any file is touched (:class:`InstanceLock`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.safety.types": ("Check", "Event", "EventKind", "State", "SupervisorConfig", "Verdict"),
    "reflexd.daemon.safety.supervisor": ("Supervisor",),
    "reflexd.daemon.safety.latch": ("LatchedStop", "StopLatch", "StopLatched"),
    "reflexd.daemon.safety.workspace": ("OutsideWorkspace", "check_reference_inside"),
    "reflexd.daemon.safety.instance": ("AlreadyRunning", "InstanceLock"),
})
