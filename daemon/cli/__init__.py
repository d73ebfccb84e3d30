"""The ``reflexd`` command line: its commands, argument parsers and figures.

The console script ``reflexd`` is :func:`main`. Importing this package imports
none of the modules below; :func:`main` imports what each command needs when
it runs.

Modules:

* ``commands`` -- the parser of every command, :func:`main`, and the offline
  commands (``synth``, ``learn``, ``generalize``, ``demo``), ``run`` and the
  control-socket commands.
* ``record`` -- ``reflexd record``: its arguments, the label and obstacle
  parsers, the simulated plant ``--arm sim`` records from.
* ``devices`` -- ``reflexd devices``: what is attached and what is missing.
* ``replay`` -- ``reflexd replay``: a run log's inputs through the controller
  again, its commands compared with the logged ones.
* ``progress`` -- the long steps' progress bars (tqdm, on stderr when it is a
  terminal).
* ``plots`` -- paper-like figures of a generalised skill (matplotlib, imported
  when drawing).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.cli.commands": ("CliError", "build_parser", "main"),
    "reflexd.daemon.cli.record": ("SimPlant", "build_sim_plant", "parse_label", "parse_obstacle"),
    "reflexd.daemon.cli.devices": ("DeviceCheck", "checks_for", "render"),
    "reflexd.daemon.cli.replay": ("cmd_replay", "register"),
    "reflexd.daemon.cli.plots": ("PlotUnavailable", "plot_generalization"),
})
