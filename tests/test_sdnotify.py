"""systemd's notify protocol, checked against a real AF_UNIX datagram socket in a temp dir."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from airbrake_diag.sdnotify import SystemdNotifier, notify_address, watchdog_period_s


@pytest.fixture
def listener(tmp_path):
    """A datagram socket where systemd's would be; yields (path, receive())."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5.0)
    yield path, lambda: sock.recv(4096).decode()
    sock.close()


def test_ready_status_watchdog_stopping_arrive_as_datagrams(listener):
    path, receive = listener
    n = SystemdNotifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("receiving on vcan0")
    assert receive() == "READY=1\nSTATUS=receiving on vcan0"
    assert n.watchdog()
    assert receive() == "WATCHDOG=1"
    n.status("bus closed,\n reconnecting")
    assert receive() == "STATUS=bus closed, reconnecting"  # one line
    n.stopping()
    assert receive() == "STOPPING=1"
    assert (n.sent, n.errors) == (4, 0)
    n.close()


def test_abstract_namespace_address():
    name = f"airbrake-diag-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(5.0)
    try:
        assert notify_address({"NOTIFY_SOCKET": "@" + name}) == "\0" + name
        n = SystemdNotifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.watchdog()
        assert sock.recv(100) == b"WATCHDOG=1"
    finally:
        sock.close()


def test_without_systemd_every_call_is_a_no_op():
    n = SystemdNotifier(env={})
    assert not n.enabled
    assert not n.ready() and not n.watchdog() and not n.status("x")
    assert (n.sent, n.errors) == (0, 0)


def test_a_vanished_socket_is_counted_not_raised(listener, tmp_path):
    path, receive = listener
    n = SystemdNotifier(path)
    assert n.watchdog()
    receive()
    os.unlink(path)  # systemd went away
    assert not n.watchdog()
    assert n.errors == 1


@pytest.mark.parametrize("env, expected", [
    ({}, None),
    ({"WATCHDOG_USEC": "30000000"}, 30.0),
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "soon"}, None),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1234"}, 2.0),   # our pid below
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "999"}, None),   # another process's
])
def test_watchdog_period_from_the_environment(env, expected):
    assert watchdog_period_s(env, pid=1234) == expected
