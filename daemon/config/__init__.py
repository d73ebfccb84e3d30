"""The daemon's configuration: one TOML file, its sections, their values and validation.

:func:`load_config` reads a file into a frozen :class:`Config`; every bad key
or value raises :class:`ConfigError` naming it.

Modules:

* ``root`` -- the whole configuration (:class:`Config`) and its parsing.
* ``sections`` -- one frozen, self-validating dataclass per TOML table.
* ``devices`` -- the device sections ``[touch]`` and ``[myo]``.
* ``values`` -- how one key's value is checked and spelt; the enumerations of
  the configuration (clock, pacing, law) and :class:`ConfigError`.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.config.root": ("Config", "load_config", "parse_config"),
    "reflexd.daemon.config.sections": ("ControllerConfig", "RunConfig", "SimConfig", "SupervisorConfig",
                                       "TaskConfig"),
    "reflexd.daemon.config.devices": ("MyoSection", "TouchSection"),
    "reflexd.daemon.config.values": ("NO_EMG", "SOCKET_NAME", "SYSTEM_RUNTIME_DIR", "Clock", "ConfigError",
                                     "Law", "Pacing", "default_socket_path"),
})
