"""How the outside talks to a running daemon: the control socket and sd_notify.

Modules:

* ``protocol`` -- the control socket's protocol: request validation, the line
  codec, the error types of server and client; pure.
* ``server`` -- the daemon's side: line-delimited JSON over a Unix stream
  socket, on a thread of its own (:class:`ControlSocketServer`).
* ``access`` -- who may use the socket (``SO_PEERCRED`` against the allowed
  users and groups) and how often (a token bucket per connection).
* ``client`` -- one request to the daemon and its reply (:func:`request`), as
  the ``reflexd status|stop|estop|reset|load|task`` commands send it.
* ``sdnotify`` -- the service manager's notification protocol (sd_notify(3)):
  readiness, status, the watchdog.
"""

from reflexd.surface import lazy_surface

__getattr__, __dir__, __all__ = lazy_surface(__name__, {
    "reflexd.daemon.control.protocol": ("COMMANDS", "ERROR_CODES", "MAX_ID_CHARS", "MAX_ID_INT",
                                        "MAX_PATH_BYTES", "MAX_STRATEGY_CHARS", "PLAN_TIME_LIMIT_S",
                                        "STATE_COMMANDS", "URGENT_COMMANDS", "Peer", "BadRequest",
                                        "CommandError", "CommandRefused", "ControlSocketError",
                                        "ControlSocketTimeout", "DaemonNotRunning", "InvalidArguments",
                                        "RequestFailed", "SocketInUse", "decode_line", "encode_reply",
                                        "error_reply", "truncated_repr", "validate_args",
                                        "validate_request"),
    "reflexd.daemon.control.server": ("DEFAULT_BURST", "DEFAULT_IDLE_TIMEOUT_S", "DEFAULT_LINE_TIMEOUT_S",
                                      "DEFAULT_MAX_CLIENTS", "DEFAULT_MAX_LINE_BYTES",
                                      "DEFAULT_MAX_OUT_BYTES", "DEFAULT_REQUESTS_PER_S",
                                      "DEFAULT_RESERVED_CLIENTS", "AuditRecord", "ControlSocketServer",
                                      "Deferred", "Handler"),
    "reflexd.daemon.control.access": ("GROUPS_CACHE_S", "PeerAccess", "TokenBucket", "peer_of"),
    "reflexd.daemon.control.client": ("request",),
    "reflexd.daemon.control.sdnotify": ("Notifier", "parse_address", "parse_watchdog"),
})
