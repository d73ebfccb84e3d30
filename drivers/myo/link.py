"""BLE link to one MYO armband over bleak: discovery, session setup, notifications, reconnect.

Thread. :meth:`MyoLink.start` starts one thread (``myo-link``; the interpreter
waits for it at exit) running its own asyncio event loop; :meth:`MyoLink.stop` asks it to finish and
:meth:`MyoLink.join` joins it. Everything bleak does, every callback and the
sample clock run in that thread. Other threads read :attr:`MyoLink.status` (an
immutable snapshot, replaced atomically), wait for attempts to end
(:meth:`MyoLink.wait_attempt`) and drain :attr:`MyoLink.buffer`.

Session, replayed in full on every (re)connection (EMG streaming stops on a
disconnect): discover (by the control-service UUID, or by MAC address) -> a new
``BleakClient`` -> connect -> read the firmware version (checks the link) ->
read firmware info and battery (2A19) where exposed -> never-sleep ->
subscribe to all four EMG characteristics -> set_mode -> optionally vibrate.
A failing step ends the attempt (its client is disconnected); a write the
armband refuses is counted in ``refused_writes`` and named in ``last_error``,
and the next attempt replays everything. What a failure means for the user
(permission, adapter, ...) is decided by the owner from ``last_exception``.

Reconnect. An unexpected disconnect starts a new attempt at once; after n
consecutive failed attempts the next waits ``min(initial * 2**(n-1), max)``
seconds; a completed setup resets n. BlueZ fires the disconnected callback on
our own ``disconnect()`` too, so it is ignored once :attr:`MyoLink.intentional`
is set (by stop) and for clients the link has given up. On stop the link sets
the armband back to no streaming and normal sleep (best effort), disconnects.

Notifications. Each EMG notification is stamped ``time.monotonic_ns()`` on
arrival, decoded, stamped on the nominal grid and checked for loss by the
:class:`~reflexd.drivers.myo.sample_clock.SampleClock`, and pushed into the
bounded :class:`SampleBuffer`. Every exception in a callback is caught,
counted in the status and logged (throttled), never lost silently.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any, Protocol, TypeVar

from bleak import BleakClient, BleakScanner
from bleak.exc import BleakDBusError, BleakGATTProtocolError

from reflexd.drivers.myo.link_status import (
    LinkStatus,
    Notification,
    Phase,
    SampleBuffer,
    backoff_s,
    is_myo_advertisement,
)
from reflexd.drivers.myo.protocol import (
    BATTERY_LEVEL_UUID,
    COMMAND_UUID,
    CONTROL_SERVICE_UUID,
    EMG_DATA_UUIDS,
    EMG_SAMPLES_PER_PAYLOAD,
    FIRMWARE_INFO_UUID,
    FIRMWARE_VERSION_UUID,
    ClassifierMode,
    ImuMode,
    MyoProtocolError,
    SleepMode,
    VibrationType,
    decode_battery,
    decode_emg,
    decode_firmware_info,
    decode_firmware_version,
    set_mode,
    set_sleep_mode,
    vibrate,
)
from reflexd.drivers.myo.sample_clock import SampleClock

__all__ = ["LinkSettings", "MyoLink"]

_log = logging.getLogger(__name__)
_T = TypeVar("_T")
_BATTERY_REFRESH_S = 60.0
_TEARDOWN_TIMEOUT_S = 2.0
_BACKOFF_HISTORY = 32


class LinkSettings(Protocol):
    """What the link reads of its owner's configuration (the ``myo`` backend's config
    satisfies it); times in s.

    ``address`` (None: the first armband advertising the control service),
    ``scan_timeout_s`` (one discovery scan), ``connect_timeout_s`` (bound of each
    GATT step), ``reconnect_backoff_initial_s`` / ``reconnect_backoff_max_s``,
    ``vibrate_on_connect``, ``emg_mode`` (set_mode's emg byte), ``buffer_samples``
    (capacity of :attr:`MyoLink.buffer`) and ``ble_backend`` ((client, scanner)
    classes for bleak's ``backend=``, or None for the platform's).
    """

    @property
    def address(self) -> str | None: ...
    @property
    def scan_timeout_s(self) -> float: ...
    @property
    def connect_timeout_s(self) -> float: ...
    @property
    def reconnect_backoff_initial_s(self) -> float: ...
    @property
    def reconnect_backoff_max_s(self) -> float: ...
    @property
    def vibrate_on_connect(self) -> bool: ...
    @property
    def emg_mode(self) -> int: ...
    @property
    def buffer_samples(self) -> int: ...
    @property
    def ble_backend(self) -> tuple[type, type | None] | None: ...


class _Throttle:
    """At most one log line per key every ``period_s``; says how many were suppressed."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._seen: dict[str, tuple[float, int]] = {}

    def log(self, key: str, level: int, msg: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        last, suppressed = self._seen.get(key, (None, 0))
        if last is not None and now - last < self.period_s:
            self._seen[key] = (last, suppressed + 1)
            return
        if suppressed:
            msg, args = msg + " (%d similar suppressed)", (*args, suppressed)
        _log.log(level, msg, *args, exc_info=exc_info)
        self._seen[key] = (now, 0)


class _AttemptFailed(Exception):
    def __init__(self, phase: Phase, message: str) -> None:
        super().__init__(message)
        self.phase, self.message = phase, message


class _Stopped(Exception):
    pass


class MyoLink:
    """The link thread and its BLE session (module docstring).

    Lifecycle: construct (no I/O) -> :meth:`start` -> :meth:`wait_attempt` ->
    read :attr:`status`, drain :attr:`buffer` -> :meth:`stop` -> :meth:`join`.
    """

    def __init__(self, config: LinkSettings) -> None:
        self.config = config
        client_cls, scanner_cls = config.ble_backend if config.ble_backend else (None, None)
        self._client_kw: dict[str, Any] = {} if client_cls is None else {"backend": client_cls}
        self._scanner_kw: dict[str, Any] = {} if scanner_cls is None else {"backend": scanner_cls}
        self.buffer = SampleBuffer(config.buffer_samples)
        self.status = LinkStatus()
        #: set by stop(): every disconnect from now on is ours and never reconnects.
        self.intentional = False
        #: the exception behind the latest attempt's failure (for ``raise ... from``), or None.
        self.last_exception: BaseException | None = None
        self._clock = SampleClock()
        self._progress = threading.Condition()
        self._finished = False
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop_event: asyncio.Event | None = None
        self._client: BleakClient | None = None
        self._session_lost: asyncio.Event | None = None
        self._throttle = _Throttle()

    # ------------------------------------------------------- other threads
    def start(self) -> None:
        """Start the link thread (returns at once). Once per object."""
        if self._thread is not None:
            raise RuntimeError("MyoLink.start() called twice")
        self._thread = threading.Thread(target=self._thread_main, name="myo-link", daemon=False)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_attempt(self, done: int, timeout_s: float) -> int:
        """Block up to ``timeout_s`` until more than ``done`` attempts ended (or the thread did).

        Returns ``status.attempts_done``.
        """
        with self._progress:
            self._progress.wait_for(lambda: self.status.attempts_done > done or self._finished, timeout_s)
            return self.status.attempts_done

    def stop(self) -> None:
        """Ask the link to disconnect (intentionally) and end; returns at once. Safe twice."""
        self.intentional = True
        loop, event = self._loop, self._stop_event
        if loop is not None and event is not None:
            with contextlib.suppress(RuntimeError):  # the loop has already closed
                loop.call_soon_threadsafe(event.set)

    def join(self, timeout_s: float = 10.0) -> bool:
        """Join the link thread (after :meth:`stop`); True when it ended."""
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                _log.error("MYO link thread did not end within %.1f s", timeout_s)
                return False
        return True

    # ---------------------------------------------------------- link thread
    def _thread_main(self) -> None:
        loop = asyncio.new_event_loop()
        try:
            loop.run_until_complete(self._main())
        except Exception:  # the thread ends; status() shows it down and the supervisor acts on that
            _log.exception("MYO link thread failed")
        finally:
            try:
                loop.run_until_complete(loop.shutdown_asyncgens())
            finally:
                loop.close()
                self._finished = True
                self._ended_attempt()

    async def _main(self) -> None:
        self._stop_event = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        if self.intentional:
            return
        cfg = self.config
        failures = 0
        try:
            while not self.intentional:
                delay = backoff_s(failures, cfg.reconnect_backoff_initial_s, cfg.reconnect_backoff_max_s)
                if delay > 0:
                    self._set(backoffs_s=(*self.status.backoffs_s, delay)[-_BACKOFF_HISTORY:])
                    if await self._stopped_within(delay):
                        break
                self._set(attempts=self.status.attempts + 1)
                self.last_exception = None
                try:
                    client = await self._until_stopped(self._attempt())
                except _Stopped:
                    raise
                except Exception as e:
                    failures += 1
                    phase, words = (e.phase, e.message) if isinstance(e, _AttemptFailed) else (
                        Phase.SETUP, f"{type(e).__name__}: {e}")
                    if not isinstance(e, _AttemptFailed):
                        self.last_exception = e
                        _log.exception("MYO attempt %d failed unexpectedly", self.status.attempts)
                    self._throttle.log("attempt", logging.WARNING, "MYO attempt %d failed: %s",
                                       self.status.attempts, words)
                    self._set(last_error=words, last_phase=phase)
                    self._ended_attempt()
                    continue
                failures = 0
                self._ended_attempt()
                await self._hold(client)
        except _Stopped:
            pass
        finally:
            await self._teardown()

    def _ended_attempt(self) -> None:
        with self._progress:
            if self.status.attempts_done < self.status.attempts:
                self._set(attempts_done=self.status.attempts)
            self._progress.notify_all()

    async def _stopped_within(self, delay_s: float) -> bool:
        assert self._stop_event is not None
        try:
            await asyncio.wait_for(self._stop_event.wait(), delay_s)
        except TimeoutError:
            return False
        return True

    async def _until_stopped(self, coro: Awaitable[_T]) -> _T:
        """Run ``coro``; raise _Stopped (after cancelling it) when stop() comes first."""
        assert self._stop_event is not None
        task = asyncio.ensure_future(coro)
        stopper = asyncio.ensure_future(self._stop_event.wait())
        try:
            await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
        if not task.done():
            task.cancel()
            # The attempt is abandoned (it disconnects its client itself); its outcome no longer matters.
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
            raise _Stopped()
        return task.result()

    async def _attempt(self) -> BleakClient:
        cfg = self.config
        device = await self._step("discovery", self._discover(), Phase.DISCOVERY, cfg.scan_timeout_s + 1.0)
        self._session_lost = asyncio.Event()
        client = BleakClient(device, disconnected_callback=self._on_disconnected,
                             timeout=cfg.connect_timeout_s, **self._client_kw)
        self._client = client
        try:
            await self._step("connect", client.connect(), Phase.CONNECT)
            await self._setup(client)
        except BaseException:
            self._client = None  # from here on its disconnect is ours
            await self._drop(client)
            raise
        self._set(connected=True, address=client.address, sessions=self.status.sessions + 1)
        _log.info("MYO %s set up (session %d), streaming EMG mode %d", client.address,
                  self.status.sessions, cfg.emg_mode)
        return client

    async def _discover(self) -> Any:
        cfg = self.config
        if cfg.address is not None:
            device = await BleakScanner.find_device_by_address(cfg.address, timeout=cfg.scan_timeout_s,
                                                               **self._scanner_kw)
            what = f"no MYO with address {cfg.address} advertising"
        else:
            device = await BleakScanner.find_device_by_filter(
                is_myo_advertisement, timeout=cfg.scan_timeout_s,
                service_uuids=[CONTROL_SERVICE_UUID], **self._scanner_kw)
            what = f"no MYO advertising the control service {CONTROL_SERVICE_UUID}"
        if device is None:
            raise _AttemptFailed(Phase.NOT_FOUND, f"{what} within a {cfg.scan_timeout_s:g} s scan")
        return device

    async def _setup(self, client: BleakClient) -> None:
        fw = decode_firmware_version(await self._step("read firmware version",
                                                      client.read_gatt_char(FIRMWARE_VERSION_UUID)))
        info = await self._optional_read(client, FIRMWARE_INFO_UUID, decode_firmware_info)
        battery = await self._optional_read(client, BATTERY_LEVEL_UUID, decode_battery)
        self._set(firmware=fw, firmware_info=info, battery_pct=battery)
        await self._write(client, "never-sleep", set_sleep_mode(SleepMode.NEVER))
        self._clock.reset()  # the stream restarts: the next arrival anchors the grid again
        for uuid in EMG_DATA_UUIDS:
            await self._step(f"subscribe {uuid}", client.start_notify(uuid, self._on_emg))
        await self._write(client, "set_mode",
                          set_mode(self.config.emg_mode, ImuMode.NONE, ClassifierMode.DISABLED))
        if self.config.vibrate_on_connect:
            await self._write(client, "vibrate", vibrate(VibrationType.SHORT))

    async def _step(self, what: str, aw: Awaitable[_T], phase: Phase = Phase.SETUP,
                    timeout_s: float | None = None) -> _T:
        """Await one step, bounded; any failure becomes _AttemptFailed naming the step."""
        self._set(step=what)
        try:
            async with asyncio.timeout(self.config.connect_timeout_s if timeout_s is None else timeout_s):
                return await aw
        except (_AttemptFailed, asyncio.CancelledError):
            raise
        except Exception as e:
            self.last_exception = e
            raise _AttemptFailed(phase, f"{what}: {type(e).__name__}: {e}") from e

    async def _write(self, client: BleakClient, what: str, command: bytes) -> None:
        try:
            await self._step(what, client.write_gatt_char(COMMAND_UUID, command, response=True),
                             Phase.REFUSED)
        except _AttemptFailed as e:
            if not isinstance(e.__cause__, (BleakGATTProtocolError, BleakDBusError)):
                e.phase = Phase.SETUP  # not an answer of the armband (timeout, link gone)
                raise
            self._set(refused_writes=self.status.refused_writes + 1)
            e.message = f"the armband refused {what} ({command.hex(' ')}); retrying: {e.message}"
            raise

    async def _optional_read(self, client: BleakClient, uuid: str,
                             decode: Callable[[bytes], _T]) -> _T | None:
        if client.services.get_characteristic(uuid) is None:
            return None
        try:
            return decode(await self._step(f"read {uuid}", client.read_gatt_char(uuid)))
        except (_AttemptFailed, MyoProtocolError) as e:
            _log.info("MYO: optional read of %s failed: %s", uuid, e)
            return None

    async def _hold(self, client: BleakClient) -> None:
        """Wait for an unexpected disconnect or stop(); refresh the battery meanwhile."""
        assert self._stop_event is not None and self._session_lost is not None
        lost, stop = self._session_lost, self._stop_event
        while not (lost.is_set() or stop.is_set()):
            waiters = {asyncio.ensure_future(lost.wait()), asyncio.ensure_future(stop.wait())}
            done, pending = await asyncio.wait(waiters, timeout=_BATTERY_REFRESH_S,
                                               return_when=asyncio.FIRST_COMPLETED)
            for w in pending:
                w.cancel()
            if done:
                break
            if not client.is_connected:
                self._on_disconnected(client)  # a backend that missed the callback
                break
            level = await self._optional_read(client, BATTERY_LEVEL_UUID, decode_battery)
            if level is not None:
                self._set(battery_pct=level)

    async def _drop(self, client: BleakClient) -> None:
        try:
            async with asyncio.timeout(_TEARDOWN_TIMEOUT_S):
                await client.disconnect()
        except Exception as e:  # best effort: the client is abandoned either way
            _log.info("MYO: disconnect of an abandoned client failed: %s", e)

    async def _teardown(self) -> None:
        self.intentional = True
        client, self._client = self._client, None
        if client is not None and client.is_connected:
            # Best effort: stop streaming and let the armband sleep again, then disconnect.
            for what, command in (("set_mode none", set_mode(0, 0, 0)),
                                  ("normal sleep", set_sleep_mode(SleepMode.NORMAL))):
                try:
                    async with asyncio.timeout(_TEARDOWN_TIMEOUT_S):
                        await client.write_gatt_char(COMMAND_UUID, command, response=True)
                except Exception as e:  # best effort on close: the link goes down regardless
                    _log.info("MYO: %s on close failed: %s", what, e)
            await self._drop(client)
        self._set(connected=False)

    # ------------------------------------------------------------ callbacks
    def _on_disconnected(self, client: BleakClient) -> None:
        try:
            if self.intentional or client is not self._client:
                _log.debug("MYO %s: disconnect of our own making", client.address)
                return
            self._client = None
            _log.warning("MYO %s disconnected unexpectedly; reconnecting", client.address)
            self._set(connected=False, disconnects=self.status.disconnects + 1)
            if self._session_lost is not None:
                self._session_lost.set()
        except Exception:  # bleak swallows callback errors: count and log them here instead
            self._callback_error("disconnected callback")

    def _on_emg(self, sender: Any, data: bytearray) -> None:
        arrival_ns = time.monotonic_ns()
        try:
            samples = decode_emg(data)
        except MyoProtocolError as e:
            self._set(bad_payloads=self.status.bad_payloads + 1)
            self._throttle.log("payload", logging.WARNING, "MYO: EMG notification dropped: %s", e)
            return
        try:
            stamp_ns, lost = self._clock.on_notification(arrival_ns, EMG_SAMPLES_PER_PAYLOAD)
            if self.buffer.push(Notification(stamp_ns, samples, lost)):
                self._set(dropped_samples=self.buffer.dropped_samples)
                self._throttle.log("overflow", logging.WARNING,
                                   "MYO: sample buffer full (%d samples); oldest dropped, counted lost",
                                   self.buffer.capacity * EMG_SAMPLES_PER_PAYLOAD)
        except Exception:  # bleak swallows callback errors: count and log them here instead
            self._callback_error("EMG callback")

    def _callback_error(self, where: str) -> None:
        self._set(callback_errors=self.status.callback_errors + 1)
        self._throttle.log(where, logging.ERROR, "MYO: exception in %s", where, exc_info=True)

    def _set(self, **changes: Any) -> None:
        # Written only by the link thread; readers see one snapshot or the next.
        self.status = replace(self.status, **changes)
