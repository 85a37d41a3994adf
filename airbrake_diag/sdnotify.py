"""systemd's notify protocol (``sd_notify(3)``) over a plain AF_UNIX datagram socket.

A service of ``Type=notify`` tells systemd it is ready (``READY=1``), that it is alive
(``WATCHDOG=1``, at least once per ``WatchdogSec``), what it is doing (``STATUS=...``) and that
it is stopping (``STOPPING=1``). systemd passes the socket's address in ``$NOTIFY_SOCKET`` (a
path, or ``@name`` in the abstract namespace) and the watchdog period in ``$WATCHDOG_USEC``
(for the process ``$WATCHDOG_PID``, when set).

No dependency: one datagram per message. Outside systemd (no ``$NOTIFY_SOCKET``) every call is
a no-op. Sending never raises: a lost notification must not stop the service; failures are
counted in :attr:`SystemdNotifier.errors`.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping

#: A STATUS= text longer than this [characters] is cut (systemd shows one line).
MAX_STATUS_CHARS = 200


def notify_address(env: Mapping[str, str] | None = None) -> str | None:
    """The socket address from ``$NOTIFY_SOCKET``: a path, or ``"\\0name"`` for ``@name``
    (Linux abstract namespace); None when unset or empty."""
    env = os.environ if env is None else env
    value = env.get("NOTIFY_SOCKET", "")
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    return value


def watchdog_period_s(env: Mapping[str, str] | None = None, pid: int | None = None
                      ) -> float | None:
    """The watchdog timeout [s] systemd expects pings within, from ``$WATCHDOG_USEC``; None
    when there is no watchdog for this process (unset, malformed, zero, or ``$WATCHDOG_PID``
    names another process). Ping at half of it (``sd_watchdog_enabled(3)``)."""
    env = os.environ if env is None else env
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    wd_pid = env.get("WATCHDOG_PID", "")
    if wd_pid:
        try:
            if int(wd_pid) != (os.getpid() if pid is None else pid):
                return None
        except ValueError:
            return None
    return usec * 1e-6


class SystemdNotifier:
    """Sends notify messages to ``address`` (default from ``$NOTIFY_SOCKET``)."""

    def __init__(self, address: str | None = None,
                 env: Mapping[str, str] | None = None) -> None:
        self.address = address if address is not None else notify_address(env)
        self.sent = 0
        self.errors = 0
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify (running under systemd)."""
        return bool(self.address)

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; True if it was sent."""
        if not self.address:
            return False
        payload = "\n".join(assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(payload, self.address)
        except OSError:
            # systemd restarted, the socket went away, or its buffer is full: try again with
            # a fresh socket next time.
            self.errors += 1
            self.close()
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        """``READY=1`` (and a status line): start-up is complete."""
        return self.notify("READY=1", *self._status(status))

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: the service is alive and well."""
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """``STATUS=text`` (one line, shown by ``systemctl status``)."""
        return self.notify(*self._status(text))

    def stopping(self, status: str | None = None) -> bool:
        """``STOPPING=1``: a clean shutdown has begun."""
        return self.notify("STOPPING=1", *self._status(status))

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    @staticmethod
    def _status(text: str | None) -> list[str]:
        if text is None:
            return []
        line = " ".join(text.split())[:MAX_STATUS_CHARS]
        return [f"STATUS={line}"]


__all__ = ["MAX_STATUS_CHARS", "SystemdNotifier", "notify_address", "watchdog_period_s"]
