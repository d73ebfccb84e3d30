"""How the outside talks to a running daemon: the control socket and sd_notify.

Modules:

* ``protocol`` -- the control socket's protocol: request validation, the line
  codec, the error types of server and client; pure.
* ``server`` -- the daemon's side: line-delimited JSON over a Unix stream
  socket, on a thread of its own (:class:`ControlSocketServer`).
* ``client`` -- one request to the daemon and its reply (:func:`request`), as
  the ``reflexd status|stop|estop|reset|load|task`` commands send it.
* ``sdnotify`` -- the service manager's notification protocol (sd_notify(3)):
  readiness, status, the watchdog.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.control.protocol": ("COMMANDS", "ERROR_CODES", "MAX_ID_CHARS", "MAX_ID_INT",
                                        "MAX_PATH_BYTES", "MAX_STRATEGY_CHARS", "BadRequest",
                                        "CommandError", "CommandRefused", "ControlSocketError",
                                        "ControlSocketTimeout", "DaemonNotRunning", "InvalidArguments",
                                        "RequestFailed", "SocketInUse", "decode_line", "encode_reply",
                                        "error_reply", "truncated_repr", "validate_args",
                                        "validate_request"),
    "reflexd.daemon.control.server": ("DEFAULT_MAX_CLIENTS", "DEFAULT_MAX_LINE_BYTES",
                                      "DEFAULT_MAX_OUT_BYTES", "ControlSocketServer", "Handler"),
    "reflexd.daemon.control.client": ("request",),
    "reflexd.daemon.control.sdnotify": ("Notifier", "parse_address", "parse_watchdog"),
})
