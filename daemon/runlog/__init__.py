"""The MCAP run log: the tick's hand-off, the writer process, schemas, reading back.

The control process packs fixed binary records and hands whole batches to a
pipe; a writer process of its own decodes them to JSON messages and writes
zstd MCAP files. That process is a fresh interpreter importing only
``reflexd.daemon.runlog.writer``: importing this package imports none of its
modules.

Modules:

* ``records`` -- the binary wire format both processes share.
* ``pack`` -- the control side's tick path: records into a batch buffer, the
  batch to the pipe.
* ``logger`` -- the control side: :class:`Logger` starts the writer and feeds it.
* ``machine`` -- the machine facts (CPU, BLAS core, numpy SIMD) each log records.
* ``decode`` -- the writer's decoding: binary records to JSON messages.
* ``writer`` -- the writer process and its files (:func:`run_writer`).
* ``mcapfile`` -- the writer's MCAP file writer (mcap's records, a cheap
  message path).
* ``scene`` -- the writer's 3D scene: Foxglove transforms and scene entities of
  the arm, the board, the obstacle and the paths.
* ``live`` -- the live view: the writer's Foxglove WebSocket server.
* ``foxglove`` -- Foxglove's ``FrameTransforms`` and ``SceneUpdate`` JSON Schemas.
* ``schemas`` -- the message schemas of reflexd's MCAP files (run logs and
  recordings): topics, JSON Schema, stamps.
* ``readable`` -- an MCAP stream's records up to the first unreadable byte (a
  file cut off by kill -9 or power loss, or damaged).
* ``read`` -- a run log read back into its loop's inputs and outputs
  (:func:`load_run_log`).
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.runlog.logger": ("Logger", "LogWriterError"),
    "reflexd.daemon.runlog.readable": ("ReadableRecords",),
    "reflexd.daemon.runlog.writer": ("LOG_FORMAT", "WriterConfig", "WriterSummary", "log_files",
                                     "run_writer"),
    "reflexd.daemon.runlog.schemas": ("ARM_COMMAND_TOPIC", "ARM_STATE_TOPIC", "DEMO_TRIAL_TOPIC",
                                      "EMG_RAW_TOPIC", "EMG_STIFFNESS_TOPIC", "EVENTS_TOPIC",
                                      "LOOP_TIMING_TOPIC", "REFERENCE_TOPIC", "stamp_from_json",
                                      "stamp_to_json"),
    "reflexd.daemon.runlog.read": ("ReplayLogError", "RunLog", "load_run_log"),
})
