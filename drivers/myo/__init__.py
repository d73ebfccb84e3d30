"""The MYO armband over BLE (bleak): its protocol codec and the ``myo`` Emg backend.

``protocol`` and ``sample_clock`` are pure; the other modules import bleak,
which importing this package does not (each name's module is imported on
first use).

Modules:

* ``protocol`` -- the GATT protocol: UUIDs, command encoders, payload decoders.
* ``sample_clock`` -- the nominal 200 Hz clock of a stream without timestamps.
* ``link_status`` -- what the BLE link hands to the control side: status,
  notifications, the sample buffer.
* ``link`` -- the BLE link to one armband: discovery, session, reconnect
  (:class:`MyoLink`).
* ``emg`` -- the armband as an :class:`~reflexd.drivers.emg.Emg` (backend
  ``"myo"``), its configuration and its probe.
* ``scripted`` -- a scripted armband and the bleak client and scanner classes
  that serve it behind bleak's backend interface, for tests and demos.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.drivers.myo.protocol": ("ClassifierEvent", "ClassifierMode", "EmgMode", "FirmwareInfo",
                                     "FirmwareVersion", "ImuMode", "ImuSample", "MyoProtocolError"),
    "reflexd.drivers.myo.sample_clock": ("SampleClock", "TimelineMap"),
    "reflexd.drivers.myo.link_status": ("LinkStatus", "Phase"),
    "reflexd.drivers.myo.link": ("MyoLink",),
    "reflexd.drivers.myo.emg": ("MyoConfig", "MyoEmg", "probe"),
    "reflexd.drivers.myo.scripted": ("ArmbandScript", "ScriptedArmband", "ScriptedMyoClient",
                                     "ScriptedMyoScanner"),
})
