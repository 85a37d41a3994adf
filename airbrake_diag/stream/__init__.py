"""The inspector alert stream: a WebSocket of fault edges, applications and decimated samples.

* :mod:`airbrake_diag.stream.messages`: the pure part: records to JSON messages, the schema
  (``schema.json``, ``docs/stream.md``), the frame-time decimator, client-message parsing.
* :mod:`airbrake_diag.stream.hub`: :class:`StreamHub`, the server (its own thread and asyncio
  loop, websockets); the daemon and ``replay --serve`` own one and :meth:`StreamHub.publish`
  records to it.

``StreamHub`` is imported on first use: the hub module pulls in the estimator (filterpy,
numba), which a client such as ``airbrake-diag alerts`` does not need.
"""

from __future__ import annotations

from typing import Any

from airbrake_diag.stream.messages import (
    KINDS,
    MESSAGE_SCHEMA,
    STREAM_PATH,
    STREAM_VERSION,
    SampleDecimator,
    StreamError,
)


def __getattr__(name: str) -> Any:
    if name in ("StreamHub", "DEFAULT_PORT"):
        from airbrake_diag.stream import hub

        return getattr(hub, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["DEFAULT_PORT", "KINDS", "MESSAGE_SCHEMA", "STREAM_PATH", "STREAM_VERSION",
           "SampleDecimator", "StreamError", "StreamHub"]
