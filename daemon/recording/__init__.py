"""Demonstration recordings: the record loop, the trial files, learning from them.

One demonstration is one :class:`~reflexd.drivers.types.Trial` and one MCAP
file.

Modules:

* ``record`` -- ``reflexd record``: records demonstrations from a passive arm,
  one recording per trial (``from reflexd.daemon.recording.record import
  record``: the function shares its module's name, so it is not a name of this
  package).
* ``trials`` -- the recording files: :func:`write_trial`, :func:`read_trial`,
  :func:`read_trials`.
* ``decode`` -- the validation and decoding of a recording's messages, and
  :class:`RecordingError`.
* ``learn`` -- recorded trials to a learned skill (:func:`learn_from_trials`).
* ``update`` -- recorded reactive trials added to a learned skill
  (:func:`update_from_trials`, ``reflexd learn --update``).
* ``calibration`` -- the EMG calibration from calibration recordings
  (:func:`calibration_from_recordings`, :func:`calibration_from_trials`,
  :func:`choose_calibration`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.recording.record": ("RecordError", "RecordResult", "RecordSettings", "TrialSegmenter"),
    "reflexd.daemon.recording.trials": ("RECORDING_FORMAT", "find_recordings", "read_trial", "read_trials",
                                        "write_trial"),
    "reflexd.daemon.recording.decode": ("RecordingError",),
    "reflexd.daemon.recording.learn": ("learn_from_trials", "movement_span", "trial_to_demo"),
    "reflexd.daemon.recording.update": ("update_from_trials",),
    "reflexd.daemon.recording.calibration": ("CalibrationError", "calibration_from_recordings",
                                             "calibration_from_trials", "choose_calibration"),
})
