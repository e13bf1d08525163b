"""Running under systemd: the notify protocol, the watchdog, and the daemon's service hooks.

The protocol (``sd_notify(3)``, documented by systemd as a stable interface)
is a datagram of newline-separated ``KEY=VALUE`` assignments sent to the
AF_UNIX socket named by ``$NOTIFY_SOCKET``; a name starting with ``@`` is in
the abstract namespace (a leading NUL byte). No libsystemd is needed, and
without ``$NOTIFY_SOCKET`` (a terminal, a test, another init) every call is a
no-op, so the daemon runs the same everywhere.

Layout, as elsewhere in bioai2d: the pure part (:func:`encode`,
:func:`parse_address`, :func:`watchdog_interval`, the message builders) does
no I/O and is tested without sockets; :class:`Notifier` is the thin I/O
adapter (one non-blocking ``sendto``); :class:`ServiceHooks` ties both to the
runtime for ``bioai2d run``:

* ``READY=1`` once :meth:`Runtime.start` returned, i.e. every sink's
  ``start()`` completed (the websocket is listening) and every stage's task
  exists; ``STATUS=`` says what is running.
* ``WATCHDOG=1`` every ``WATCHDOG_USEC / 2`` from a task on the event loop, so
  a loop blocked by a stage stops the pings and systemd restarts the service
  (``WatchdogSec=``): exactly the failure a thread-based pinger would hide.
* ``RELOADING=1`` with ``MONOTONIC_USEC=`` (systemd >= 253 matches the two to
  time the reload) when a reload begins, then ``READY=1`` and a ``STATUS=``
  saying whether the new config was taken or the old graph kept.
* ``STOPPING=1`` as soon as a stop is asked for.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from typing import Any, Mapping

log = logging.getLogger("bioai2d.service")

# --------------------------------------------------------------------- pure


def encode(fields: Mapping[str, Any]) -> bytes:
    """One notification datagram: ``KEY=VALUE`` lines in the given order.

    Values are single lines (a newline would start a new assignment, so it is
    replaced by a space); ``STATUS=`` is kept short enough for one datagram.
    """
    out = []
    for key, value in fields.items():
        if not key or "=" in key or "\n" in key:
            raise ValueError(f"invalid notify key {key!r}")
        text = str(value).replace("\n", " ")
        if key == "STATUS" and len(text) > 1024:
            text = text[:1021] + "..."
        out.append(f"{key}={text}")
    return ("\n".join(out) + "\n").encode("utf-8", "replace")


def decode(data: bytes) -> dict[str, str]:
    """The assignments of one datagram (for tests and tools): the inverse of :func:`encode`."""
    fields: dict[str, str] = {}
    for line in data.decode("utf-8", "replace").split("\n"):
        if "=" in line:
            k, v = line.split("=", 1)
            fields[k] = v
    return fields


def parse_address(value: str | None) -> str | bytes | None:
    """The socket address of ``$NOTIFY_SOCKET``: a path, an abstract name (bytes), or None.

    ``@name`` is the abstract namespace: on the wire a NUL byte then ``name``.
    Other schemes (``vsock:``, systemd >= 254 in VMs) are not supported and
    give None, which disables notifications with a warning from the caller.
    """
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_interval(env: Mapping[str, str], pid: int | None = None) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings: half of ``WATCHDOG_USEC``, or None if no watchdog.

    Half, as ``sd_watchdog_enabled(3)`` recommends, so one late ping is not yet
    a missed deadline. ``WATCHDOG_PID``, when set, must be this process (a
    child that inherited the environment must not ping for its parent).
    """
    usec = env.get("WATCHDOG_USEC", "")
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    want_pid = env.get("WATCHDOG_PID")
    if want_pid:
        try:
            if int(want_pid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return value / 2e6


def monotonic_usec() -> int:
    """CLOCK_MONOTONIC in microseconds, the clock systemd compares ``MONOTONIC_USEC`` with."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


def ready(status: str | None = None) -> dict[str, Any]:
    return {"READY": 1, **({"STATUS": status} if status else {})}


def reloading(status: str | None = "reloading") -> dict[str, Any]:
    return {"RELOADING": 1, "MONOTONIC_USEC": monotonic_usec(), **({"STATUS": status} if status else {})}


def stopping(status: str | None = "stopping") -> dict[str, Any]:
    return {"STOPPING": 1, **({"STATUS": status} if status else {})}


WATCHDOG = {"WATCHDOG": 1}

#: Environment variables meant for this process only; removed once read so
#: that children (tools a stage may spawn) do not notify in our name.
ENV_KEYS = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


# ---------------------------------------------------------------------- I/O


class Notifier:
    """Sends notifications to ``$NOTIFY_SOCKET``; a no-op when there is none.

    ``sendto`` is non-blocking: if systemd's queue is full (it never is in
    practice) the notification is dropped and counted rather than stalling
    the event loop. A send error is logged once and counted, never raised:
    the service must keep running even if its manager went away.
    """

    def __init__(self, address: str | bytes | None, watchdog: float | None = None):
        self.address = address
        self.watchdog = watchdog if address is not None else None
        self.sent = 0
        self.failed = 0
        self._sock: socket.socket | None = None
        self._warned = False

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, *, consume: bool = False) -> "Notifier":
        """From the environment (``os.environ`` by default); ``consume`` removes the variables."""
        env = os.environ if env is None else env
        raw = env.get("NOTIFY_SOCKET")
        address = parse_address(raw)
        if raw and address is None:
            log.warning("NOTIFY_SOCKET=%r is not supported (only paths and @abstract names); not notifying", raw)
        wd = watchdog_interval(env)
        if consume and env is os.environ:
            for k in ENV_KEYS:
                os.environ.pop(k, None)
        return cls(address, wd)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, fields: Mapping[str, Any]) -> bool:
        if self.address is None:
            return False
        data = encode(fields)
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(data, self.address)
        except OSError as exc:
            self.failed += 1
            if not self._warned:
                self._warned = True
                log.warning("cannot notify the service manager at %r: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


async def watchdog_loop(notifier: Notifier, interval: float) -> None:
    """Ping every ``interval`` s from the event loop (see the module docstring for why)."""
    loop = asyncio.get_running_loop()
    due = loop.time()
    while True:
        notifier.notify(WATCHDOG)
        due += interval
        await asyncio.sleep(max(due - loop.time(), 0.0))
        if loop.time() - due > interval:  # blocked for a while: re-base instead of bursting
            due = loop.time()


class ServiceHooks:
    """What ``bioai2d run`` does around the runtime: notify, watchdog, stats, metrics.

    The CLI calls :meth:`started` after ``Runtime.start()``, :meth:`reloading`
    and :meth:`reloaded` around a reload, :meth:`stopping` on a stop signal and
    :meth:`close` at the end. Everything here is best-effort: a failing
    notification or metrics endpoint never stops the signal path.
    """

    def __init__(self, rt: Any, notifier: Notifier | None = None):
        from .metrics import LoopLag, StatsPublisher

        self.rt = rt
        self.notifier = notifier if notifier is not None else Notifier.from_env(consume=True)
        self.loop_lag = LoopLag()
        self.stats = StatsPublisher(rt, loop_lag=self.loop_lag)
        self.metrics_server: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self.reloads = 0
        self.reload_failures = 0

    def describe(self, stats: dict[str, Any] | None = None) -> str:
        """The ``STATUS=`` line ``systemctl status`` shows; with a ``stats`` detail, a few figures too."""
        nodes = getattr(self.rt, "nodes", {})
        active = sum(1 for n in nodes.values() if n.active)
        text = f"running: {len(nodes)} stages ({active} active)"
        if stats:
            st = stats.get("stages", {})
            rate = sum(s.get("emit_rate") or 0 for s in st.values() if s.get("kind") == "source")
            clients = sum(int(s.get("metrics", {}).get("clients", 0)) for s in st.values())
            errors = sum(s.get("errors", 0) for s in st.values())
            text += f", {rate:.0f} blocks/s in, {clients} client(s), {errors} stage error(s)"
        return text

    def _on_status(self, msg: Any) -> None:
        # Each periodic stats event refreshes the STATUS= line (no extra timer, no extra work).
        if getattr(msg, "kind", "") == "stats":
            self.notifier.notify({"STATUS": self.describe(msg.detail)})

    async def started(self) -> None:
        from .metrics import MetricsServer

        opts = self.rt.config.runtime
        metrics_opts = getattr(opts, "metrics", None)
        if metrics_opts is not None:
            # A user mistake (port busy) is raised before READY=1: the unit fails to start, visibly.
            self.metrics_server = MetricsServer(self.rt, metrics_opts.host, metrics_opts.port, hooks=self)
            await self.metrics_server.start()
            self.rt.report("", "metrics_listening", host=metrics_opts.host, port=self.metrics_server.port)
        self._tasks.append(asyncio.create_task(self.stats.run(), name="bioai2d:stats"))
        self.rt.status_listeners.append(self._on_status)
        self._tasks.append(asyncio.create_task(self.loop_lag.run(), name="bioai2d:looplag"))
        if self.notifier.watchdog is not None:
            self._tasks.append(asyncio.create_task(
                watchdog_loop(self.notifier, self.notifier.watchdog), name="bioai2d:watchdog"))
        self.notifier.notify(ready(self.describe()))

    def reloading(self, reason: str) -> None:
        self.notifier.notify(reloading(f"reloading ({reason})"))

    def reloaded(self, ok: bool, error: str | None = None) -> None:
        if ok:
            self.reloads += 1
            status = self.describe()
        else:
            self.reload_failures += 1
            first = (error or "").strip().splitlines()[0:1]
            status = f"{self.describe()}; reload failed, old config kept" + (f": {first[0]}" if first else "")
        self.notifier.notify(ready(status))

    def stopping(self) -> None:
        self.notifier.notify(stopping())

    async def close(self) -> None:
        if self._on_status in self.rt.status_listeners:
            self.rt.status_listeners.remove(self._on_status)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks.clear()
        if self.metrics_server is not None:
            await self.metrics_server.stop()
            self.metrics_server = None
        self.notifier.close()
