"""A three-panel figure of one simulated run, written to a PNG file.

Uses matplotlib's object API with the Agg canvas (no pyplot, no display, no global state), so it
works headless and from threads. Imported lazily by the command line: importing matplotlib
costs about half a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from airbrake_diag.errors import AirbrakeDiagError
from airbrake_diag.model.brake import SeriesResult, ValvePhase
from airbrake_diag.model.params import ModelParams
from airbrake_diag.sim.scenarios import InputSeries
from airbrake_diag.units import KPA_PA, PSI_PA

#: Figure size [in] and resolution [dpi]: 1000 x 800 px.
FIGSIZE_IN = (10.0, 8.0)
DPI = 100

#: Valve phases drawn bottom to top (exhaust, hold, apply) on the phase axis.
_PHASE_LEVEL = {int(ValvePhase.EXHAUST): -1, int(ValvePhase.HOLD): 0, int(ValvePhase.APPLY): 1}
_KPA_PER_PSI = PSI_PA / KPA_PA
#: Top of each y axis as a multiple of the data's top: room for a one-row legend.
_HEADROOM = 1.3


def plot_run(path: str | Path, inputs: InputSeries, result: SeriesResult, params: ModelParams,
             title: str, measured=None) -> None:
    """Plot one run and save it as a PNG of 1000 x 800 px.

    Parameters
    ----------
    path : str or Path
        PNG file to create (overwritten).
    inputs : InputSeries
        The inputs the model ran on: force [N], plunger [m], supply [Pa abs].
    result : SeriesResult
        Model outputs, one row per input row: pressures [Pa abs], stroke [m].
    params : ModelParams
        Parameters of the run; ``flow.p_atm_pa`` [Pa] for gauge pressures, ``chamber`` for the
        shoe-contact stroke x_bmax [m] drawn as a reference line.
    title : str
        Figure title.
    measured : SensorSamples, optional
        Measured chamber pressure, ``t_s`` [s] and ``values`` [kPa gauge], drawn as dots.

    Notes
    -----
    Top: chamber pressure [psig, kPa on the right axis] with the supply dashed (the secondary
    chamber too when its circuit is enabled). Middle: pedal force F_p [N] and plunger travel
    x_p [mm]. Bottom: push-rod stroke x_b [mm], (4.58), and the treadle valve phase.
    """
    p_atm = params.flow.p_atm_pa
    t = result.t_s

    def psig(pa: np.ndarray) -> np.ndarray:
        return (np.asarray(pa) - p_atm) / PSI_PA

    fig = Figure(figsize=FIGSIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax_p, ax_f, ax_x = fig.subplots(3, 1, sharex=True, height_ratios=(1.6, 1.0, 1.0))
    fig.suptitle(title, fontsize=13)

    # -- pressures
    ax_p.plot(t, psig(result.chamber_pa), color="C0", lw=1.8, label="chamber (model)")
    ax_p.plot(t, psig(result.supply_pa), color="C3", lw=1.2, ls="--", label="supply")
    if params.secondary.enabled:
        ax_p.plot(t, psig(result.secondary_chamber_pa), color="C2", lw=1.2,
                  label="secondary chamber (model)")
    if measured is not None:
        m_t = np.asarray(measured.t_s)
        m_psig = np.asarray(measured.values, dtype=float) / _KPA_PER_PSI
        every = max(1, len(m_t) // 400)  # dots stay dots, not a thick line
        ax_p.plot(m_t[::every], m_psig[::every], ls="none", marker=".", ms=3.5, color="k",
                  alpha=0.6, label="chamber (measured)")
    ax_p.set_ylabel("pressure [psig]")
    top = max(float(np.nanmax(psig(result.supply_pa))), float(np.nanmax(psig(result.chamber_pa))))
    ax_p.set_ylim(-0.04 * top - 1.0, _HEADROOM * top + 1.0)
    kpa_axis = ax_p.secondary_yaxis(
        "right", functions=(lambda v: v * _KPA_PER_PSI, lambda v: v / _KPA_PER_PSI))
    kpa_axis.set_ylabel("pressure [kPa gauge]")
    _joint_legend(ax_p)
    ax_p.grid(alpha=0.3)

    # -- pedal
    ax_f.plot(inputs.t_s, inputs.pedal_force_n, color="C1", lw=1.5, drawstyle="steps-post",
              label="pedal force $F_p$")
    ax_f.set_ylabel("pedal force [N]")
    ax_xp = ax_f.twinx()
    ax_xp.plot(inputs.t_s, np.asarray(inputs.plunger_m) * 1e3, color="C4", lw=1.2, ls="--",
               drawstyle="steps-post", label="plunger travel $x_p$")
    ax_xp.set_ylabel("plunger travel [mm]")
    # The built-in scenarios move the plunger in proportion to the force: on equal scales the
    # traces would lie on top of each other, so the plunger's axis is stretched.
    _from_zero(ax_f, _HEADROOM)
    _from_zero(ax_xp, 1.35 * _HEADROOM)
    _joint_legend(ax_f, ax_xp)
    ax_f.grid(alpha=0.3)

    # -- push rod and valve phase
    ax_x.plot(t, result.pushrod_m * 1e3, color="C5", lw=1.6, label="push-rod stroke $x_b$")
    ax_x.axhline(params.chamber.x_bmax_m * 1e3, color="C5", lw=0.8, ls=":",
                 label="shoe contact $x_{bmax}$")
    ax_x.set_ylabel("push-rod stroke [mm]")
    stroke_top = max(params.chamber.x_bmax_m, float(np.max(result.pushrod_m))) * 1e3
    ax_x.set_ylim(-0.05 * stroke_top, _HEADROOM * stroke_top)
    ax_ph = ax_x.twinx()
    level = np.vectorize(_PHASE_LEVEL.get, otypes=[float])(result.valve_phase.astype(int))
    ax_ph.plot(t, level, color="0.35", lw=1.0, drawstyle="steps-post", label="valve phase")
    # exhaust at 5 %, apply at 55 % of the height: below the stroke's shoe-contact plateau
    ax_ph.set_ylim(-1.2, 2.8)
    ax_ph.set_yticks([-1, 0, 1], ["exhaust", "hold", "apply"])
    ax_ph.set_ylabel("treadle valve phase")
    _joint_legend(ax_x, ax_ph)
    ax_x.grid(alpha=0.3)
    ax_x.set_xlabel("time [s]")
    ax_x.set_xlim(float(t[0]), float(t[-1]))

    try:
        fig.savefig(path, dpi=DPI)
    except OSError as exc:
        raise AirbrakeDiagError(f"cannot write plot {path}: {exc.strerror or exc}") from exc


def _from_zero(ax, headroom: float) -> None:
    """Y axis from a little below zero to ``headroom`` times the data's top."""
    hi = max(ax.get_ylim()[1] / 1.05, 1e-9)  # undo matplotlib's 5 % margin
    ax.set_ylim(-0.05 * hi, headroom * hi)


def _joint_legend(ax, twin=None) -> None:
    """One legend row across the top of ``ax`` (in the headroom) for ``ax`` and its twin."""
    handles, labels = ax.get_legend_handles_labels()
    if twin is not None:
        h2, l2 = twin.get_legend_handles_labels()
        handles, labels = handles + h2, labels + l2
    ax.legend(handles, labels, loc="upper center", ncol=len(handles), fontsize=9,
              framealpha=0.9, borderaxespad=0.3, handlelength=2.5)


__all__ = ["DPI", "FIGSIZE_IN", "plot_run"]
