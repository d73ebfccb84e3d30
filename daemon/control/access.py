"""Who may use the control socket, and how often: peer credentials and token buckets.

:func:`peer_of` reads a connection's ``SO_PEERCRED`` (pid, uid, gid of the
process that connected) into a :class:`~reflexd.daemon.control.protocol.Peer`.
:class:`PeerAccess` decides whether that peer may talk to the daemon:

* root (uid 0) and the daemon's own user always;
* a user named or numbered in ``control.allowed_users``;
* a peer whose gid, or any supplementary group of its user, is named or
  numbered in ``control.allowed_groups``; an empty ``allowed_groups`` means
  the daemon's own group (the socket file's group: systemd's
  ``reflexd`` group, or the user's own group off systemd).

Names are resolved once, when the daemon starts (:meth:`PeerAccess.resolve`), so
a typo fails the start, naming the key, instead of silently locking operators
out. A user's supplementary groups come from the group database
(``os.getgrouplist``), which can be slow (LDAP): they are cached per uid for
:data:`GROUPS_CACHE_S`.

:class:`TokenBucket` is the per-connection request rate limit. Pure apart
from the system's user and group databases; no sockets of its own, no threads.
"""

from __future__ import annotations

import grp
import os
import pwd
import socket
import struct
import time
from collections.abc import Iterable

from reflexd.daemon.config.values import ConfigError
from reflexd.daemon.control.protocol import Peer

__all__ = ["GROUPS_CACHE_S", "PeerAccess", "TokenBucket", "peer_of"]

#: How long a user's supplementary groups are remembered, s.
GROUPS_CACHE_S = 60.0
_UCRED = struct.Struct("3i")  # struct ucred: pid, uid, gid
_MAX_CACHED_USERS = 256


def peer_of(sock: socket.socket) -> Peer:
    """The peer credentials of a connected Unix socket (``SO_PEERCRED``).

    Raises:
        OSError: the kernel did not give them (not a Unix socket, not connected).
    """
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _UCRED.size)
    pid, uid, gid = _UCRED.unpack(raw)
    return Peer(pid=pid, uid=uid, gid=gid)


def _ids(key: str, entries: Iterable[str | int], lookup: str) -> frozenset[int]:
    """Names or numbers -> numeric ids; a name unknown to the system is a ConfigError."""
    out: set[int] = set()
    for entry in entries:
        if isinstance(entry, int):
            out.add(entry)
            continue
        try:
            out.add(pwd.getpwnam(entry).pw_uid if lookup == "user" else grp.getgrnam(entry).gr_gid)
        except KeyError:
            raise ConfigError(key, f"no {lookup} named {entry!r} on this system "
                                   f"(give a {lookup} name or a numeric id)") from None
    return frozenset(out)


class PeerAccess:
    """The access rule of the control socket (module docstring).

    Args:
        uids: users allowed besides root and ``own_uid``.
        gids: groups whose members (primary or supplementary) are allowed.
        own_uid: the daemon's own user (default: this process's effective uid).
    """

    def __init__(self, uids: Iterable[int] = (), gids: Iterable[int] = (), *,
                 own_uid: int | None = None) -> None:
        self.own_uid = os.geteuid() if own_uid is None else int(own_uid)
        self.uids = frozenset({0, self.own_uid, *(int(u) for u in uids)})
        self.gids = frozenset(int(g) for g in gids)
        self._groups: dict[int, tuple[float, frozenset[int]]] = {}

    @classmethod
    def resolve(cls, users: Iterable[str | int], groups: Iterable[str | int]) -> PeerAccess:
        """The rule of ``control.allowed_users`` and ``control.allowed_groups``
        (names or numbers; empty groups: the daemon's own group).

        Raises:
            ConfigError: a name the system does not know, naming the key.
        """
        gids = _ids("control.allowed_groups", groups, "group")
        return cls(_ids("control.allowed_users", users, "user"), gids or (os.getegid(),))

    def allows(self, peer: Peer) -> bool:
        """Whether ``peer`` may use the socket. May consult the group database (cached)."""
        if peer.uid in self.uids or peer.gid in self.gids:
            return True
        return bool(self.gids) and not self.gids.isdisjoint(self._supplementary(peer))

    def _supplementary(self, peer: Peer) -> frozenset[int]:
        now = time.monotonic()
        hit = self._groups.get(peer.uid)
        if hit is not None and now - hit[0] < GROUPS_CACHE_S:
            return hit[1]
        try:
            groups = frozenset(os.getgrouplist(pwd.getpwuid(peer.uid).pw_name, peer.gid))
        except (KeyError, OSError):  # a uid without a name (a container's): no groups known
            groups = frozenset()
        if len(self._groups) >= _MAX_CACHED_USERS:
            self._groups.clear()
        self._groups[peer.uid] = (now, groups)
        return groups


class TokenBucket:
    """A token bucket: ``rate`` tokens a second, at most ``burst`` saved up (full at start).

    Raises:
        ValueError: ``rate`` <= 0 or ``burst`` < 1.
    """

    __slots__ = ("rate", "burst", "_tokens", "_stamp_s")

    def __init__(self, rate: float, burst: float, now_s: float) -> None:
        if not (rate > 0 and burst >= 1):
            raise ValueError("a token bucket needs rate > 0 and burst >= 1")
        self.rate, self.burst = float(rate), float(burst)
        self._tokens, self._stamp_s = float(burst), now_s

    def take(self, now_s: float) -> bool:
        """Spend one token if there is one; False when the bucket is empty."""
        self._tokens = min(self.burst, self._tokens + (now_s - self._stamp_s) * self.rate)
        self._stamp_s = now_s
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False
