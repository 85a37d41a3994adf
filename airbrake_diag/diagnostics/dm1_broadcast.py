"""When to broadcast DM1 and what: 1 Hz and on every change of the active faults (J1939-73).

Pure: :meth:`Dm1Broadcaster.due` is given the frame time and the active faults and returns the
frames to send now (a single frame, or a BAM whose TP.DT packets the caller spaces 50 ms
apart, J1939-21), or None. The daemon sends them only when the vehicle config enables it
(``[diagnostics] dm1_broadcast``; off by default, since it transmits on the vehicle bus).
"""

from __future__ import annotations

from dataclasses import dataclass

from airbrake_diag.canbus.dm1 import Dtc, dm1_frames
from airbrake_diag.diagnostics.faults import ActiveFault

#: J1939-21 BAM: TP.DT packets 50..200 ms apart.
BAM_PACKET_SPACING_S = 0.05


@dataclass(frozen=True)
class Dm1Message:
    """One DM1 broadcast: its frames (identifier, data), lamps and the faults it carries."""

    t_ns: int
    frames: list[tuple[int, bytes]]
    amber: bool
    red: bool
    active: list[ActiveFault]
    changed: bool


class Dm1Broadcaster:
    """Schedule DM1 broadcasts from ``source_address`` every ``period_s`` and on change."""

    def __init__(self, source_address: int, period_s: float = 1.0) -> None:
        if not 0 <= source_address <= 253:
            raise ValueError(f"source address {source_address} is not a J1939 address")
        self.source_address = source_address
        self.period_ns = int(period_s * 1e9)
        self._next_ns: int | None = None
        self._last_key: tuple | None = None

    def due(self, t_ns: int, active: list[ActiveFault]) -> Dm1Message | None:
        """The broadcast due at ``t_ns`` [ns] for these active faults, or None."""
        key = tuple((a.spn, a.fmi, a.occurrences) for a in active)
        changed = key != self._last_key
        # not due: unchanged and within the period since the last broadcast (a clock that
        # went back before the last broadcast restarts the period at once)
        if (not changed and self._next_ns is not None
                and self._next_ns - self.period_ns <= t_ns < self._next_ns):
            return None
        self._last_key = key
        self._next_ns = t_ns + self.period_ns
        amber = any(a.severity == "amber" for a in active)
        red = any(a.severity == "red" for a in active)
        dtcs = [Dtc(a.spn, a.fmi, a.occurrences) for a in active]
        return Dm1Message(t_ns, dm1_frames(dtcs, self.source_address, amber=amber, red=red),
                          amber, red, list(active), changed)
