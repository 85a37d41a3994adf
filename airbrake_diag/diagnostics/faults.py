"""The fault catalogue and the debounced raise/clear logic. Pure: time is an argument.

The catalogue is data (``configs/faults.toml``): each entry has a code, severity, the kind of
evidence it needs (time a condition holds, or consecutive applications), raise and clear
debounce, a description and its DM1 SPN/FMI. A fault never rises on one sample: it needs its
condition for ``raise_s`` seconds or ``raise_n`` consecutive applications, and it clears the
same way. Raise and clear are edges in time (:class:`FaultEdge`), logged by the caller.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from airbrake_diag.errors import ConfigError

SEVERITIES = ("amber", "red")
EVIDENCE = ("time", "applications")


@dataclass(frozen=True)
class FaultDef:
    code: str
    per_chamber: bool
    severity: str
    evidence: str
    description: str
    fmi: int
    spn: int | None = None
    spn_base: int | None = None
    raise_n: int = 1
    clear_n: int = 1
    raise_s: float = 0.0
    clear_s: float = 0.0
    threshold_psig: float | None = None

    def spn_for(self, chamber_index: int | None) -> int:
        """The DTC's SPN: per-chamber faults add 16 x the chamber's index to ``spn_base``."""
        if self.per_chamber:
            return int(self.spn_base) + 16 * int(chamber_index or 0)
        return int(self.spn)


def load_catalogue(path: str | Path) -> dict[str, FaultDef]:
    """Read ``configs/faults.toml`` into fault definitions, with readable errors."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"cannot read fault catalogue {path}: {exc}") from exc
    out: dict[str, FaultDef] = {}
    known = {f for f in FaultDef.__dataclass_fields__}
    for n, raw in enumerate(data.get("fault", [])):
        unknown = set(raw) - known
        if unknown:
            raise ConfigError(f"{path}: fault[{n}] has unknown keys {sorted(unknown)}")
        try:
            fd = FaultDef(**raw)
        except TypeError as exc:
            raise ConfigError(f"{path}: fault[{n}]: {exc}") from exc
        if fd.severity not in SEVERITIES or fd.evidence not in EVIDENCE:
            raise ConfigError(f"{path}: {fd.code}: severity must be one of {SEVERITIES}, "
                              f"evidence one of {EVIDENCE}")
        if (fd.spn_base if fd.per_chamber else fd.spn) is None:
            raise ConfigError(f"{path}: {fd.code}: needs {'spn_base' if fd.per_chamber else 'spn'}")
        if not 0 <= fd.fmi <= 31:
            raise ConfigError(f"{path}: {fd.code}: FMI must be 0..31")
        if fd.code in out:
            raise ConfigError(f"{path}: fault code {fd.code} defined twice")
        out[fd.code] = fd
    return out


@dataclass(frozen=True)
class FaultEdge:
    """A fault raised (``raised`` True) or cleared at ``t_ns``."""

    t_ns: int
    code: str
    chamber_id: str | None
    raised: bool
    severity: str
    spn: int
    fmi: int
    description: str
    detail: str = ""


@dataclass
class _Track:
    active: bool = False
    since_ns: int | None = None   # when the current condition (or its absence) began
    streak: int = 0               # consecutive applications agreeing with the pending change
    occurrences: int = 0
    raised_ns: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class ActiveFault:
    code: str
    chamber_id: str | None
    severity: str
    spn: int
    fmi: int
    occurrences: int
    raised_ns: int


@dataclass
class FaultManager:
    """Debounce conditions into raise/clear edges for every (fault, chamber) pair."""

    catalogue: dict[str, FaultDef]
    chamber_ids: tuple[str, ...]
    _tracks: dict = field(default_factory=dict)

    def _track(self, code: str, chamber: str | None) -> tuple[FaultDef, _Track]:
        fd = self.catalogue[code]
        key = (code, chamber if fd.per_chamber else None)
        tr = self._tracks.get(key)
        if tr is None:
            tr = self._tracks[key] = _Track()
        return fd, tr

    def _edge(self, t_ns, fd, chamber, tr, raised, detail) -> FaultEdge:
        tr.active = raised
        tr.streak = 0
        tr.since_ns = None
        if raised:
            tr.occurrences += 1
            tr.raised_ns = t_ns
            tr.detail = detail
        idx = self.chamber_ids.index(chamber) if (fd.per_chamber and chamber) else None
        return FaultEdge(t_ns, fd.code, chamber if fd.per_chamber else None, raised,
                         fd.severity, fd.spn_for(idx), fd.fmi, fd.description, detail)

    def observe_time(self, t_ns: int, code: str, chamber: str | None, condition: bool,
                     detail: str = "") -> FaultEdge | None:
        """A time-evidence condition at ``t_ns``; returns an edge when the debounce passes."""
        fd, tr = self._track(code, chamber)
        if condition == tr.active:
            tr.since_ns = None
            return None
        if tr.since_ns is None:
            tr.since_ns = t_ns
        needed = fd.raise_s if condition else fd.clear_s
        if (t_ns - tr.since_ns) * 1e-9 >= needed:
            return self._edge(t_ns, fd, chamber, tr, condition, detail)
        return None

    def observe_application(self, t_ns: int, code: str, chamber: str | None, failing: bool,
                            detail: str = "") -> FaultEdge | None:
        """One application's verdict for an application-evidence fault."""
        fd, tr = self._track(code, chamber)
        if failing == tr.active:
            tr.streak = 0
            return None
        tr.streak += 1
        if tr.streak >= (fd.raise_n if failing else fd.clear_n):
            return self._edge(t_ns, fd, chamber, tr, failing, detail)
        return None

    def is_active(self, code: str, chamber: str | None = None) -> bool:
        """Whether fault ``code`` (of ``chamber`` for per-chamber faults) is raised now."""
        fd = self.catalogue[code]
        tr = self._tracks.get((code, chamber if fd.per_chamber else None))
        return bool(tr and tr.active)

    def any_active(self, chamber: str, codes: tuple[str, ...]) -> bool:
        """Whether any of the per-chamber ``codes`` is raised for ``chamber``."""
        return any(self.is_active(c, chamber) for c in codes)

    def restart_timers(self) -> None:
        """Forget pending time-evidence debounces (after the frame clock jumped back)."""
        for tr in self._tracks.values():
            tr.since_ns = None

    def active(self) -> list[ActiveFault]:
        out = []
        for (code, chamber), tr in sorted(self._tracks.items(), key=lambda kv: (kv[0][0],
                                                                               kv[0][1] or "")):
            if tr.active:
                fd = self.catalogue[code]
                idx = self.chamber_ids.index(chamber) if (fd.per_chamber and chamber) else None
                out.append(ActiveFault(code, chamber, fd.severity, fd.spn_for(idx), fd.fmi,
                                       tr.occurrences, tr.raised_ns))
        return out
