"""The control loop: clocks and pacing, real-time setup, the tick, the run's lifecycle, replay.

Modules:

* ``clock`` -- the clocks (real time, lockstep, fake) and the fixed-rate pacer.
* ``realtime`` -- asks the OS for real-time treatment of the control thread
  and reports what it granted.
* ``idle_poll`` -- keeps the CPUs the loop runs on out of their idle state while
  it runs in real time (the CPU latency request, or SCHED_IDLE pollers).
* ``gil_ceiling`` -- the threads that share the loop's interpreter lock run at
  SCHED_FIFO just below it, so no ordinary process can hold the loop up through them.
* ``tick`` -- the control tick every entry point steps: read, reference,
  stiffness, joint reference, law, supervisor, write (:class:`Tick`), and the
  record it fills for the log (:class:`TickRecord`).
* ``backends`` -- the device backends by name (arm, EMG, gripper, joint
  actuator), imported lazily: where the parts of a run are composed.
* ``setup`` -- what a run is built from, read off the configuration: arm, EMG,
  stiffness filter, supervisor settings, clock.
* ``runner`` -- the run's lifecycle (open in a safe order, close with the torque
  zeroed first), the run/serve state machine and the housekeeping between
  ticks (:class:`Runner`).
* ``planner`` -- the socket's ``load`` and ``task`` read, checked and planned
  on a worker thread with a time limit, off the control loop (:class:`Planner`).
* ``gripper_link`` -- the loop's non-blocking line to a gripper, a device's
  I/O on a worker thread (:class:`GripperLink`).
* ``pickplace`` -- pick and place as a task: grasp, carry, release, driven
  between ticks (:class:`PickPlace`).
* ``gripper_setup`` -- the run's gripper and pick-and-place machine, read off
  ``[gripper]`` (:func:`build_pick_place`).
* ``react`` -- an obstacle announced during a task: re-planned on a worker
  thread, swapped in by the loop at a tick chosen ahead (:class:`ObstacleReactor`).
* ``closed_loop`` -- the tick stepped in lockstep for benchmarks and tests, with
  every tick kept in arrays (:func:`run_closed_loop`).
* ``replay`` -- ``reflexd replay``: reruns the controller on a run log's inputs
  and compares the commands (:func:`replay_run`).
* ``gripper_replay`` -- a pick and place's gripper replayed from its log, the
  logged reading at each poll (:class:`ReplayLink`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.loop.clock": ("FakeClock", "LockstepClock", "Pacer", "RealtimeClock", "TickTiming"),
    "reflexd.daemon.loop.tick": ("EmgInput", "Law", "PassiveLaw", "Reference", "SampleClock", "Stepper",
                                 "Tick", "TickRecord"),
    "reflexd.daemon.loop.backends": ("ACTUATOR_BACKENDS", "ARM_BACKENDS", "EMG_BACKENDS", "GRIPPER_BACKENDS",
                                     "actuator_backend", "arm_backend", "arm_runs_in_real_time",
                                     "emg_backend", "gripper_backend"),
    "reflexd.daemon.loop.realtime": ("RealtimePolicy", "RealtimeReport", "apply_realtime", "undo_realtime"),
    "reflexd.daemon.loop.runner": ("RunResult", "Runner"),
    "reflexd.daemon.loop.planner": ("MAX_SKILL_BYTES", "Job", "Planner", "read_skill_file"),
    "reflexd.daemon.loop.gripper_link": ("GripperLink", "GripperSnapshot"),
    "reflexd.daemon.loop.pickplace": ("PickPlace", "PickPlaceSettings"),
    "reflexd.daemon.loop.gripper_setup": ("build_gripper", "build_pick_place"),
    "reflexd.daemon.loop.react": ("ObstacleReactor", "ScriptedObstacle"),
    "reflexd.daemon.loop.closed_loop": ("ClosedLoopLog", "run_closed_loop"),
    "reflexd.daemon.loop.replay": ("ReplayResult", "replay_run"),
    "reflexd.daemon.loop.gripper_replay": ("ReplayLink",),
})
