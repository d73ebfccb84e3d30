"""The control loop: clocks and pacing, real-time setup, the tick, the run's lifecycle, replay.

Modules:

* ``clock`` -- the clocks (real time, lockstep, fake) and the fixed-rate pacer.
* ``realtime`` -- asks the OS for real-time treatment of the control thread
  and reports what it granted.
* ``setup`` -- what a run is built from, read off the configuration: arm, EMG,
  stiffness filter, supervisor settings, clock.
* ``runner`` -- the run: wires devices, skill, law, supervisor, logger, control
  socket and notifier together and runs the loop (:class:`Runner`).
* ``closed_loop`` -- a lockstep closed loop as fast as the arm steps, with
  everything logged (:func:`run_closed_loop`).
* ``replay`` -- ``reflexd replay``: reruns the controller on a run log's inputs
  and compares the commands (:func:`replay_run`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.loop.clock": ("FakeClock", "LockstepClock", "Pacer", "RealtimeClock", "TickTiming"),
    "reflexd.daemon.loop.realtime": ("RealtimePolicy", "RealtimeReport", "apply_realtime", "undo_realtime"),
    "reflexd.daemon.loop.runner": ("RunResult", "Runner"),
    "reflexd.daemon.loop.closed_loop": ("ClosedLoopLog", "run_closed_loop"),
    "reflexd.daemon.loop.replay": ("ReplayResult", "replay_run"),
})
