"""The daemon: the ``reflexd`` command and everything a run is made of.

It uses every other layer and nothing imports it. Its rooms, one package each:

* ``cli`` -- the ``reflexd`` command line: commands, argument parsers, figures.
* ``config`` -- the TOML configuration: sections, values, validation.
* ``loop`` -- the control loop: clocks and pacing, real-time setup, the run,
  replay.
* ``safety`` -- the safety supervisor: states, checks, the stop ramp.
* ``control`` -- how the outside talks to a running daemon: the control socket
  and sd_notify.
* ``runlog`` -- the MCAP run log: the tick's hand-off, the writer process,
  schemas, reading back.
* ``recording`` -- demonstration recordings: the record loop, the trial files,
  learning from them.

The names below are each room's entry points; every room's package lists its
own. Importing this package imports none of the rooms' modules (the run log's
writer process imports only :mod:`reflexd.daemon.runlog.writer` and what it
needs, and must start fast).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.cli.commands": ("main",),
    "reflexd.daemon.config.root": ("Config", "load_config", "parse_config"),
    "reflexd.daemon.config.values": ("ConfigError",),
    "reflexd.daemon.loop.runner": ("RunResult", "Runner"),
    "reflexd.daemon.loop.replay": ("ReplayResult", "replay_run"),
    "reflexd.daemon.safety.supervisor": ("Supervisor",),
    "reflexd.daemon.control.server": ("ControlSocketServer",),
    "reflexd.daemon.control.client": ("request",),
    "reflexd.daemon.runlog.logger": ("Logger",),
    "reflexd.daemon.runlog.read": ("RunLog", "load_run_log"),
    "reflexd.daemon.recording.trials": ("read_trial", "read_trials", "write_trial"),
    "reflexd.daemon.recording.decode": ("RecordingError",),
    "reflexd.daemon.recording.learn": ("learn_from_trials",),
})
