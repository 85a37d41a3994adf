"""The fault-free brake model as an object that advances to a requested time.

Pure: no clock, no I/O. Time is an argument. Inputs are held (zero-order hold) from the time
they are set until the next :meth:`BrakeModel.set_inputs`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from airbrake_diag.model import kernel
from airbrake_diag.model.params import ModelParams


class ValvePhase(IntEnum):
    """Treadle valve phase, (4.5)-(4.7): hold x_pp = x_pt, apply x_pp > x_pt, exhaust x_pp < x_pt."""

    HOLD = kernel.PHASE_HOLD
    APPLY = kernel.PHASE_APPLY
    EXHAUST = kernel.PHASE_EXHAUST

    @property
    def label(self) -> str:
        return _LABELS[self]


_PHASES = {int(p): p for p in ValvePhase}
_LABELS = {p: p.name.lower() for p in ValvePhase}
_LABEL_OF = {int(p): p.name.lower() for p in ValvePhase}

_advance_queued = kernel.advance_queued
# slots of the work vector the hot path reads and writes
_T, _T_END, _DT, _N_PEND = kernel.W_T, kernel.W_T_END, kernel.W_DT, kernel.W_N_PEND
_HELD, _PEND_T, _PEND_IN = kernel.W_HELD, kernel.W_PEND_T, kernel.W_PEND_IN
_PB = kernel.W_STATE + kernel.S_PB
_PRES = kernel.W_STATE + kernel.S_PRES
_PHASE = kernel.W_STATE + kernel.S_PHASE
_XB = kernel.W_DIAG + kernel.D_XB
_CPHASE = kernel.W_DIAG + kernel.D_CPHASE


@dataclass(frozen=True)
class ModelState:
    """A snapshot of the model at ``t_s`` [s]; pressures absolute [Pa]."""

    t_s: float
    chamber_pa: float
    pushrod_m: float
    valve_phase: ValvePhase
    chamber_phase: int
    inlet_opening_m: float
    exhaust_opening_m: float
    mass_flow_kg_s: float
    supply_pa: float
    secondary_chamber_pa: float
    secondary_valve_phase: ValvePhase


@dataclass(frozen=True)
class SeriesResult:
    """Model outputs over a sampled run; one row per input sample. Pressures [Pa abs]."""

    t_s: np.ndarray
    chamber_pa: np.ndarray
    secondary_chamber_pa: np.ndarray
    supply_pa: np.ndarray
    pushrod_m: np.ndarray
    valve_phase: np.ndarray
    chamber_phase: np.ndarray
    secondary_valve_phase: np.ndarray
    mass_flow_kg_s: np.ndarray
    inlet_opening_m: np.ndarray
    exhaust_opening_m: np.ndarray


class BrakeModel:
    """One treadle valve feeding a primary (and optionally a secondary) brake chamber.

    Parameters
    ----------
    params : ModelParams
        Model parameters (Table I, assumptions, faults).
    t0_s : float
        Initial time [s].
    chamber_pa : float, optional
        Initial chamber pressure [Pa abs]; atmospheric by default (brakes released).
    supply_pa : float, optional
        Initial regulated supply pressure [Pa abs]; in reservoir mode the reservoir starts at
        ``params.supply.reservoir_initial_pa`` unless this is given.
    """

    def __init__(self, params: ModelParams, t0_s: float = 0.0, chamber_pa: float | None = None,
                 supply_pa: float | None = None) -> None:
        self.params = params
        self._prm = params.kernel_vector()
        self._p_atm = params.flow.p_atm_pa
        self._reservoir = params.supply.mode == "reservoir"
        # the whole mutable state in one vector (kernel.W_* layout): advancing is one compiled
        # call of two arguments; the arrays below are views of it, and the memoryview reads
        # and writes its slots as Python floats (cheaper than numpy scalars)
        w = np.zeros(kernel.W_SIZE)
        self._w = w
        self._mv = memoryview(w)
        self._state = w[kernel.W_STATE:kernel.W_STATE + kernel.N_STATE]
        self._diag = w[kernel.W_DIAG:kernel.W_DIAG + kernel.N_DIAG]
        #: accumulated port masses [kg]: primary inlet, exhaust, leak; secondary inlet,
        #: exhaust, leak (positive into the chamber)
        self.port_mass_kg = w[kernel.W_MASS:kernel.W_MASS + 6]
        # held inputs F_p [N], x_p [m], regulated P_s [Pa abs]
        self._held = w[kernel.W_HELD:kernel.W_HELD + 3]
        # queued input changes (set_inputs_at), integrated by the next advance_to
        self._pend_t = w[kernel.W_PEND_T:kernel.W_PEND_T + kernel.QUEUE_LEN]
        self._pend_in = w[kernel.W_PEND_IN:kernel.W_SIZE].reshape(kernel.QUEUE_LEN, 3)
        self._mv[kernel.W_DT] = params.numerics.dt_s
        self.t_s = float(t0_s)
        p0 = self._p_atm if chamber_pa is None else float(chamber_pa)
        if self._reservoir:
            p_res = params.supply.reservoir_initial_pa if supply_pa is None else float(supply_pa)
        else:
            p_res = self._p_atm
        self._state[kernel.S_PB] = p0
        self._state[kernel.S_PSD] = p0
        self._state[kernel.S_PRES] = p_res
        self._state[kernel.S_COMP] = 0.0
        self.steps = 0
        self._f_p = 0.0
        self._x_p = 0.0
        self._p_supply = p_res if self._reservoir else (
            self._p_atm if supply_pa is None else float(supply_pa))
        self._state[kernel.S_XPE] = 0.0
        self._refresh_phase()

    # ------------------------------------------------------------ work vector
    @property
    def t_s(self) -> float:
        """Model time [s]."""
        return self._mv[kernel.W_T]

    @t_s.setter
    def t_s(self, value: float) -> None:
        self._mv[kernel.W_T] = float(value)

    @property
    def _f_p(self) -> float:
        return self._mv[kernel.W_HELD]

    @_f_p.setter
    def _f_p(self, value: float) -> None:
        self._mv[kernel.W_HELD] = float(value)

    @property
    def _x_p(self) -> float:
        return self._mv[kernel.W_HELD + 1]

    @_x_p.setter
    def _x_p(self, value: float) -> None:
        self._mv[kernel.W_HELD + 1] = float(value)

    @property
    def _p_supply(self) -> float:
        return self._mv[kernel.W_HELD + 2]

    @_p_supply.setter
    def _p_supply(self, value: float) -> None:
        self._mv[kernel.W_HELD + 2] = float(value)

    @property
    def _n_pend(self) -> int:
        return int(self._mv[kernel.W_N_PEND])

    # ------------------------------------------------------------------ inputs
    def set_inputs(self, pedal_force_n: float, plunger_m: float,
                   supply_pa: float | None = None) -> None:
        """Set the inputs held from now on.

        ``pedal_force_n`` F_p [N], ``plunger_m`` x_p [m], ``supply_pa`` regulated supply P_s
        [Pa abs] (ignored in reservoir mode, where the reservoir state is the supply). Cheap:
        nothing is evaluated until the next step, so :attr:`valve_phase` and the flows keep
        describing the last step (the daemon sets inputs once per frame).
        """
        mv = self._mv
        n = int(mv[_N_PEND])
        if n:  # the queued changes first, up to the last one
            self.advance_to(mv[_PEND_T + n - 1])
        mv[_HELD] = float(pedal_force_n)
        mv[_HELD + 1] = float(plunger_m)
        if supply_pa is not None:
            mv[_HELD + 2] = float(supply_pa)

    def set_inputs_at(self, t_s: float, pedal_force_n: float, plunger_m: float,
                      supply_pa: float) -> None:
        """Queue an input change that takes effect at ``t_s`` [s] (>= the model's time).

        Equivalent to ``advance_to(t_s); set_inputs(...)`` but integrated lazily: the queued
        changes are integrated in one compiled call by the next :meth:`advance_to`. A time at
        or before the model's own sets the inputs at once.
        """
        mv = self._mv
        t_s = float(t_s)
        k = int(mv[_N_PEND])
        if k == 0:
            if t_s <= mv[_T]:
                self.set_inputs(pedal_force_n, plunger_m, supply_pa)
                return
        elif k == kernel.QUEUE_LEN or t_s < mv[_PEND_T + k - 1]:
            self.advance_to(t_s)
            self.set_inputs(pedal_force_n, plunger_m, supply_pa)
            return
        mv[_PEND_T + k] = t_s
        j = _PEND_IN + 3 * k
        mv[j] = pedal_force_n
        mv[j + 1] = plunger_m
        mv[j + 2] = supply_pa
        mv[_N_PEND] = k + 1

    # ----------------------------------------------------------------- advance
    def advance_to(self, t_s: float) -> int:
        """Integrate to time ``t_s`` [s] with the held inputs; returns the RK4 steps taken.

        Queued input changes (:meth:`set_inputs_at`) due by ``t_s`` take effect at their
        times. A time earlier than the model's own is a no-op (returns 0): the caller decides
        what a backwards timestamp means.
        """
        self._mv[_T_END] = t_s
        n = _advance_queued(self._w, self._prm)
        self.steps += n
        return n

    def resync(self, t_s: float, chamber_pa: float) -> None:
        """Jump to time ``t_s`` [s] without integrating and take the chamber pressure
        ``chamber_pa`` [Pa abs] from a measurement (after a data gap or a clock jump)."""
        mv = self._mv
        n = int(mv[_N_PEND])
        if n:  # inputs queued before the jump take effect at once, unintegrated
            j = _PEND_IN + 3 * (n - 1)
            last = (mv[j], mv[j + 1], mv[j + 2])
            mv[_N_PEND] = 0
            self.set_inputs(*last)
        self.t_s = float(t_s)
        self.reset_chamber(chamber_pa)

    def reset_chamber(self, chamber_pa: float, secondary_pa: float | None = None) -> None:
        """Resynchronise the chamber pressure [Pa abs] to a measurement (after a data gap)."""
        self._state[kernel.S_PB] = float(chamber_pa)
        if secondary_pa is not None:
            self._state[kernel.S_PSD] = float(secondary_pa)
        self._refresh_phase()

    def _refresh_phase(self) -> None:
        x_pv, x_ppe, x_sv, x_rpe, _ = kernel.treadle_valve(
            self._state[kernel.S_PB], self._state[kernel.S_PSD], self.supply_pa, self._f_p,
            self._x_p, self._state[kernel.S_XPE], self._prm)
        self._state[kernel.S_PHASE] = kernel._phase(x_pv, x_ppe)
        if self._state[kernel.S_PHASE] != kernel.PHASE_EXHAUST:
            self._state[kernel.S_XPE] = self._x_p
        if self.params.secondary.enabled:
            self._state[kernel.S_PHASE2] = kernel._phase(x_sv, x_rpe)
        # flows at the current state, so that mass_flow_kg_s is meaningful before a step
        kernel.end_of_step_readouts(self._state[kernel.S_PB], self._prm, self._diag)
        kernel.mass_flows(self._state[kernel.S_PB], self._state[kernel.S_PSD],
                           self._state[kernel.S_PRES], self._f_p, self._x_p, self._p_supply,
                           self._state[kernel.S_XPE], self._state[kernel.S_COMP], self._prm,
                           self._diag)

    # -------------------------------------------------------------- read-outs
    @property
    def chamber_pa(self) -> float:
        """Primary chamber pressure P_b [Pa abs]."""
        return self._mv[_PB]

    @property
    def secondary_chamber_pa(self) -> float:
        """Secondary chamber pressure P_sd [Pa abs] (equals P_b's start value when off)."""
        return float(self._state[kernel.S_PSD])

    @property
    def supply_pa(self) -> float:
        """Supply pressure P_s [Pa abs] feeding the valve (reservoir or regulated)."""
        return self._mv[_PRES] if self._reservoir else self._mv[_HELD + 2]

    @property
    def pushrod_m(self) -> float:
        """Push-rod stroke x_b [m], (4.58)."""
        return self._mv[_XB]

    @property
    def chamber_phase(self) -> int:
        """Chamber volume phase of (4.55): 1 before push-out, 2 stroking, 3 at shoe contact."""
        return int(self._mv[_CPHASE])

    @property
    def valve_phase(self) -> ValvePhase:
        """Primary valve phase at the end of the last step."""
        return _PHASES[int(self._mv[_PHASE])]

    @property
    def valve_phase_label(self) -> str:
        """:attr:`valve_phase` as its label (``"apply"``, ``"hold"``, ``"exhaust"``)."""
        return _LABEL_OF[int(self._mv[_PHASE])]

    @property
    def secondary_valve_phase(self) -> ValvePhase:
        return _PHASES[int(self._state[kernel.S_PHASE2])]

    @property
    def inlet_opening_m(self) -> float:
        """Primary inlet opening x_pv after the lift bound [m], step average, (4.8)/(4.51)."""
        return float(self._diag[kernel.D_XIN])

    @property
    def exhaust_opening_m(self) -> float:
        """Primary exhaust opening x_ppe after the lift bound [m], step average, (4.17)/(4.51)."""
        return float(self._diag[kernel.D_XEX])

    @property
    def mass_flow_kg_s(self) -> float:
        """Net mass flow into the primary chamber [kg/s] over the last step (inlet+exhaust+leak)."""
        d = self._diag
        return float(d[kernel.D_MIN] + d[kernel.D_MEX] + d[kernel.D_MLEAK])

    @property
    def leak_mass_flow_kg_s(self) -> float:
        """Leak mass flow of the primary chamber [kg/s], negative out of it."""
        return float(self._diag[kernel.D_MLEAK])

    def chamber_air_mass_kg(self) -> float:
        """Air mass in the primary chamber [kg], (4.52) with the T_b of the current phase."""
        if self.valve_phase == ValvePhase.EXHAUST:
            p_o, t_o = self._p_atm, self.params.flow.t_atm_k
        else:
            p_o, t_o = self.supply_pa, self.params.flow.t_o_k
        return float(kernel.chamber_air_mass(self.chamber_pa, p_o, t_o, self._prm))

    def run_series(self, t_s: np.ndarray, pedal_force_n: np.ndarray, plunger_m: np.ndarray,
                   supply_pa: np.ndarray) -> SeriesResult:
        """Run over sampled inputs (held between samples) from the model's current state.

        Row i of the result is the model at ``t_s[i]`` after the inputs of row i-1 were held
        over [t_s[i-1], t_s[i]]; ``t_s[0]`` must equal the model's time. After the call the
        model stands at ``t_s[-1]`` with the last row's inputs set. The loop runs in compiled
        code (:func:`kernel.simulate_series`): the same steps as repeated :meth:`advance_to`.
        """
        t = np.ascontiguousarray(t_s, dtype=np.float64)
        if len(t) == 0:
            raise ValueError("empty input series")
        if abs(t[0] - self.t_s) > 1e-12:
            raise ValueError(f"series starts at {t[0]} s, model is at {self.t_s} s")
        f = np.ascontiguousarray(pedal_force_n, dtype=np.float64)
        x = np.ascontiguousarray(plunger_m, dtype=np.float64)
        ps = np.ascontiguousarray(supply_pa, dtype=np.float64)
        self.set_inputs(f[0], x[0], ps[0])
        out = np.empty((len(t), len(kernel.SERIES_COLUMNS)))
        self.steps += kernel.simulate_series(self._state, t, f, x, ps, self._mv[_DT], self._prm,
                                             self._diag, self.port_mass_kg, out)
        self.t_s = float(t[-1])
        self.set_inputs(f[-1], x[-1], ps[-1])
        return SeriesResult(t_s=t.copy(), **{name: out[:, k].copy()
                                            for k, name in enumerate(kernel.SERIES_COLUMNS)})

    def snapshot(self) -> ModelState:
        return ModelState(
            t_s=self.t_s, chamber_pa=self.chamber_pa, pushrod_m=self.pushrod_m,
            valve_phase=self.valve_phase, chamber_phase=self.chamber_phase,
            inlet_opening_m=self.inlet_opening_m, exhaust_opening_m=self.exhaust_opening_m,
            mass_flow_kg_s=self.mass_flow_kg_s, supply_pa=self.supply_pa,
            secondary_chamber_pa=self.secondary_chamber_pa,
            secondary_valve_phase=self.secondary_valve_phase)
