"""The daemon's configuration: one TOML file, its sections, their values and validation.

:func:`load_config` reads a file into a frozen :class:`Config`; every bad key
or value raises :class:`ConfigError` naming it.

Modules:

* ``root`` -- the whole configuration (:class:`Config`) and its parsing.
* ``sections`` -- the run's own tables (``[run]``, ``[task]``, ``[controller]``)
  and ``[supervisor]``, ``[sim]`` derived from their components' settings.
* ``devices`` -- the device sections ``[touch]`` and ``[myo]``, derived from
  the Touch's and the MYO's settings.
* ``gripper`` -- the ``[gripper]`` section: the gripper backend and the
  pick-and-place settings.
* ``loader`` -- builds a section from a component's settings dataclass: its
  keys, types, defaults and ranges in one place.
* ``values`` -- how one key's value is checked and spelt; the enumerations of
  the configuration (clock kind, law kind) and :class:`ConfigError`.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.config.root": ("Config", "load_config", "parse_config"),
    "reflexd.daemon.config.sections": ("ControllerConfig", "RunConfig", "SimSection", "SupervisorSection",
                                       "TaskConfig"),
    "reflexd.daemon.config.devices": ("MyoSection", "TouchSection"),
    "reflexd.daemon.config.gripper": ("GripperSection",),
    "reflexd.daemon.config.loader": ("derived_section",),
    "reflexd.daemon.config.values": ("NO_EMG", "SOCKET_NAME", "SYSTEM_RUNTIME_DIR", "ClockKind",
                                     "ConfigError", "LawKind", "default_socket_path", "default_state_dir"),
})
