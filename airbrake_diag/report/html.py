"""The inspection report as one self-contained HTML page. Pure: report in, text out.

No external resource: the styles are inline and the plots are PNG images inlined as
``data:`` URIs, drawn with matplotlib's object API on the Agg canvas (no pyplot, no display),
so the file can be mailed, archived and opened offline. Every text from the log is escaped.
"""

from __future__ import annotations

import base64
import html
import io
import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from airbrake_diag.report.cvsa import DEFECTIVE, NOT_ASSESSED, OUT_OF_SERVICE, PAST_LIMIT
from airbrake_diag.report.data import KPA_PER_PSI, ChamberTrace, InspectionReport

#: Points per plotted trace at most (min/max per bucket, so spikes survive decimation).
MAX_PLOT_POINTS = 4000
#: Plot size [in] and resolution [dpi].
TRACE_FIGSIZE_IN = (10.0, 5.2)
TIMELINE_ROW_IN = 0.45
DPI = 90

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2em auto;
max-width:1100px;color:#1b1f24;line-height:1.4;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em}h2{margin-top:1.6em;border-bottom:1px solid #ccd;
padding-bottom:.2em}table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
th,td{border:1px solid #ccd;padding:.25em .55em;text-align:left;vertical-align:top}
th{background:#f0f2f6}td.num{text-align:right;font-variant-numeric:tabular-nums}
.pass{color:#116329;font-weight:600}.fail{color:#b3261e;font-weight:700}
.na{color:#6b7280}.red{color:#b3261e;font-weight:700}.amber{color:#a15c00;font-weight:700}
.verdict{font-size:1.25em;padding:.6em .9em;border-radius:6px;margin:.6em 0;font-weight:700}
.verdict.oos{background:#fde7e4;border:2px solid #b3261e;color:#8c1d18}
.verdict.ok{background:#e6f4ea;border:2px solid #116329;color:#0b4a1f}
.verdict.incomplete{background:#fff4d6;border:2px solid #a15c00;color:#6b3d00}
.note{background:#eef3fb;border-left:4px solid #3b6cc4;padding:.5em .8em}
.small{font-size:.85em;color:#4b5563}img{max-width:100%;height:auto}
"""


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _fmt(x: float | None, digits: int = 1, unit: str = "") -> str:
    if x is None or not math.isfinite(x):
        return "&ndash;"
    return f"{x:.{digits}f}{unit}"


def _verdict_cell(verdict: str, time_s: float | None, limit_s: float) -> str:
    cls = {"pass": "pass", "fail": "fail"}.get(verdict, "na")
    t = _fmt(time_s, 3, " s")
    return (f'<td class="num">{t}</td><td class="{cls}">{_e(verdict)}</td>'
            if verdict in ("pass", "fail") else
            f'<td class="num">{t}</td><td class="{cls}" title="not a test-like application: '
            f'timing shown, not judged against {limit_s:g} s">n/a</td>')


def envelope(t: np.ndarray, ys: list[np.ndarray], max_points: int = MAX_PLOT_POINTS
             ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Decimate ``t`` and each of ``ys`` to at most ``max_points`` points by keeping, per
    bucket, the samples where the first of ``ys`` is smallest and largest (in time order),
    so that peaks and spikes survive. The same indices are taken from every series."""
    n = t.size
    if n <= max_points:
        return t, ys
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    key = np.where(np.isfinite(ys[0]), ys[0], 0.0)
    idx = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b <= a:
            continue
        seg = key[a:b]
        i, j = a + int(np.argmin(seg)), a + int(np.argmax(seg))
        idx.extend((i, j) if i <= j else (j, i))
    sel = np.asarray(idx, dtype=np.int64)
    return t[sel], [y[sel] for y in ys]


def _png(fig: Figure) -> str:
    buf = io.BytesIO()
    FigureCanvasAgg(fig)
    fig.savefig(buf, format="png", dpi=DPI)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def trace_figure(report: InspectionReport, trace: ChamberTrace) -> str:
    """Measured against model pressure and the residual of one chamber, as base64 PNG.
    Applications are shaded grey, the chamber's active faults red."""
    fig = Figure(figsize=TRACE_FIGSIZE_IN, layout="constrained")
    ax_p, ax_r = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1.0))
    t, (m, p) = envelope(trace.t_s, [trace.measured_kpa, trace.predicted_kpa])
    tr, (r,) = envelope(trace.t_s, [trace.residual_kpa])
    ax_p.plot(t, m, color="#1f5fbf", lw=1.1, label="measured")
    ax_p.plot(t, p, color="#e07b00", lw=1.1, ls="--", label="model (fault-free)")
    ax_r.plot(tr, r, color="#5b2a86", lw=0.9)
    ax_r.axhline(0.0, color="#888", lw=0.6)
    for a in report.applications:
        if a.chamber_id == trace.chamber_id:
            for ax in (ax_p, ax_r):
                ax.axvspan(a.start_s, a.end_s, color="#9aa3ad", alpha=0.15, lw=0)
    end = report.duration_s
    for s in report.fault_spans:
        if s.chamber_id in (None, trace.chamber_id):
            for ax in (ax_p, ax_r):
                ax.axvspan(s.raised_s, s.cleared_s if s.cleared_s is not None else end,
                           color="#d93025", alpha=0.10, lw=0)
            ax_p.axvline(s.raised_s, color="#d93025", lw=1.0)
            ax_p.annotate(s.code, (s.raised_s, 1.0), xycoords=("data", "axes fraction"),
                          xytext=(3, -12), textcoords="offset points", color="#b3261e",
                          fontsize=8)
    ax_p.set_ylabel("chamber pressure [kPa gauge]")
    sec = ax_p.secondary_yaxis("right", functions=(lambda k: k / KPA_PER_PSI,
                                                   lambda s: s * KPA_PER_PSI))
    sec.set_ylabel("[psig]")
    ax_p.legend(loc="upper right", fontsize=8)
    ax_p.set_title(f"{trace.chamber_id}: measured and model pressure", fontsize=10)
    ax_r.set_ylabel("residual [kPa]")
    ax_r.set_xlabel("time from the log start [s]")
    for ax in (ax_p, ax_r):
        ax.grid(True, alpha=0.3)
    return _png(fig)


def timeline_figure(report: InspectionReport) -> str | None:
    """One bar per fault from raised to cleared (or to the log's end), as base64 PNG."""
    spans = report.fault_spans
    if not spans:
        return None
    rows = sorted({(s.code, s.chamber_id or "vehicle") for s in spans})
    fig = Figure(figsize=(10.0, 1.2 + TIMELINE_ROW_IN * len(rows)), layout="constrained")
    ax = fig.subplots()
    for s in spans:
        y = rows.index((s.code, s.chamber_id or "vehicle"))
        end = s.cleared_s if s.cleared_s is not None else report.duration_s
        color = "#d93025" if s.severity == "red" else "#e8a100"
        ax.barh(y, max(end - s.raised_s, report.duration_s * 0.002), left=s.raised_s,
                height=0.5, color=color, alpha=0.85)
        if s.cleared_s is None:
            ax.annotate("active at end of log", (end, y), xytext=(-4, 0),
                        textcoords="offset points", ha="right", va="center", fontsize=8,
                        color="white")
    ax.set_yticks(range(len(rows)), [f"{c} ({ch})" for c, ch in rows], fontsize=8)
    ax.set_xlim(0.0, max(report.duration_s, 1e-3))
    ax.set_xlabel("time from the log start [s]")
    ax.grid(True, axis="x", alpha=0.3)
    return _png(fig)


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def render_html(report: InspectionReport) -> str:
    """The report as a complete HTML document (UTF-8 text)."""
    r = report
    tm = r.timing
    cv = r.cvsa
    out: list[str] = []
    w = out.append
    w(f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
      f'<meta name="viewport" content="width=device-width, initial-scale=1">'
      f'<title>Air brake inspection report: {_e(r.vehicle_name)}</title>'
      f'<style>{_CSS}</style></head><body>')
    w(f'<h1>Air brake inspection report</h1><p class="small">{_e(r.vehicle_name)} &middot; '
      f'log <code>{_e(r.source)}</code> &middot; {r.duration_s:.1f} s &middot; written by '
      f'airbrake-diag {_e(r.software_version)}</p>')

    cls = {"OUT OF SERVICE": "oos", "incomplete": "incomplete"}.get(cv.verdict, "ok")
    w(f'<div id="cvsa-verdict" class="verdict {cls}">CVSA: {_e(cv.text())}</div>')
    n_faults = len(r.fault_spans)
    fails = sum(1 for a in r.applications if "fail" in (a.apply_verdict, a.release_verdict))
    w(f'<p>{len(r.applications)} application(s), {fails} failing FMVSS 121 timing; '
      f'{n_faults} fault(s) raised, {sum(1 for s in r.fault_spans if s.cleared_s is None)} '
      f'still active at the end of the log.</p>')
    if r.diagnostics_note:
        w(f'<p class="note" id="diagnostics-note">{_e(r.diagnostics_note)}</p>')
    for note in r.notes:
        w(f'<p class="note">{_e(note)}</p>')

    # ------------------------------------------------------------- vehicle and config
    w('<h2>Vehicle and configuration</h2><table><tr><th>chamber</th><th>source address</th>'
      '<th>circuit</th><th>type</th><th>stroke</th><th>readjustment limit</th>'
      '<th>1/4 in past it (defective)</th></tr>')
    for c in r.chambers:
        w(f'<tr><td>{_e(c.id)}</td><td class="num">0x{c.source_address:02X}</td>'
          f'<td>{_e(c.circuit)}</td><td>Type {_e(c.type)}</td>'
          f'<td>{"long" if c.long_stroke else "standard"}</td>'
          f'<td class="num">{c.stroke_limit_mm:.1f} mm ({c.stroke_limit_mm / 25.4:.2f} in)</td>'
          f'<td class="num">{c.stroke_limit_mm + cv.criteria.defective_margin_mm:.1f} mm</td>'
          f'</tr>')
    w('</table><table><tr><th>log metadata</th><th></th></tr>')
    for k, v in r.log_info.items():
        w(f'<tr><td>{_e(k)}</td><td>{_e(v)}</td></tr>')
    w(f'</table><p class="small">FMVSS 121: apply to {tm.apply_threshold_psig:g} psi '
      f'({tm.apply_threshold_psig * KPA_PER_PSI:.0f} kPa) or {tm.low_pressure_fraction:.0%} of '
      f'the peak within {tm.apply_limit_s:g} s (S5.3.3); release to {tm.release_to_psig:g} psi '
      f'within {tm.release_limit_s:g} s (S5.3.4). Verdicts only for test-like (rapid) '
      f'applications reaching {tm.min_peak_psig:g} psig.</p>')

    # ------------------------------------------------------------- applications
    w(f'<h2>Applications</h2><table id="applications"><tr><th>#</th><th>chamber</th>'
      f'<th>start [s]</th><th>peak [kPa]</th><th>peak [psig]</th>'
      f'<th>apply [s] (&le; {tm.apply_limit_s:g} s)</th><th>verdict</th>'
      f'<th>release [s] (&le; {tm.release_limit_s:g} s)</th><th>verdict</th>'
      f'<th>stroke estimate [mm]</th><th>limit [mm]</th><th>past limit [mm]</th>'
      f'<th>this application&#39;s fit [mm]</th></tr>')
    if not r.applications:
        w('<tr><td colspan="13">no brake application in the log</td></tr>')
    for i, a in enumerate(r.applications, 1):
        past = a.past_limit_mm
        past_cls = ("fail" if past is not None and past >= cv.criteria.defective_margin_mm
                    else "amber" if past is not None and past >= 0 else "")
        sigma = f" &plusmn; {a.stroke_sigma_mm:.1f}" if a.stroke_sigma_mm is not None else ""
        w(f'<tr class="application"><td class="num">{i}</td><td>{_e(a.chamber_id)}</td>'
          f'<td class="num">{a.start_s:.2f}</td><td class="num">{_fmt(a.peak_kpa)}</td>'
          f'<td class="num">{_fmt(a.peak_psig)}</td>'
          f'{_verdict_cell(a.apply_verdict, a.apply_time_s, tm.apply_limit_s)}'
          f'{_verdict_cell(a.release_verdict, a.release_time_s, tm.release_limit_s)}'
          f'<td class="num">{_fmt(a.stroke_mm)}{sigma}</td>'
          f'<td class="num">{_fmt(a.stroke_limit_mm)}</td>'
          f'<td class="num {past_cls}">{"&ndash;" if past is None else f"{past:+.1f}"}</td>'
          f'<td class="num">{_fmt(a.fit_stroke_mm)}</td></tr>')
    w('</table>')

    # ------------------------------------------------------------- faults
    w('<h2>Fault timeline</h2>')
    if not r.fault_events:
        w('<p id="faults">No fault was raised.</p>')
    else:
        w('<table id="faults"><tr><th>time [s]</th><th>edge</th><th>fault</th><th>chamber</th>'
          '<th>lamp</th><th>SPN / FMI</th><th>evidence</th></tr>')
        for ev in r.fault_events:
            w(f'<tr class="fault"><td class="num">{ev.t_s:.3f}</td>'
              f'<td>{"RAISED" if ev.raised else "cleared"}</td>'
              f'<td title="{_e(ev.description)}"><b>{_e(ev.code)}</b></td>'
              f'<td>{_e(ev.chamber_id or "vehicle")}</td>'
              f'<td class="{_e(ev.severity)}">{_e(ev.severity)}</td>'
              f'<td class="num">{ev.spn} / {ev.fmi}</td><td>{_e(ev.detail)}</td></tr>')
        w('</table><ul class="small">')
        for s in r.fault_spans:
            until = (f"cleared at {s.cleared_s:.3f} s" if s.cleared_s is not None
                     else "still active at the end of the log")
            w(f'<li><b>{_e(s.code)}</b> ({_e(s.chamber_id or "vehicle")}): raised at '
              f'{s.raised_s:.3f} s, {until}. {_e(s.description)}</li>')
        w('</ul>')
        fig = timeline_figure(r)
        if fig:
            w(_img(fig, "fault timeline"))

    # ------------------------------------------------------------- CVSA
    w('<h2>CVSA out-of-service projection</h2><table id="cvsa"><tr><th>chamber</th>'
      '<th>stroke estimate [mm]</th><th>limit [mm]</th><th>past limit [mm]</th><th>state</th>'
      '<th>counts as</th></tr>')
    for c in cv.chambers:
        state_cls = {DEFECTIVE: "fail", PAST_LIMIT: "amber", NOT_ASSESSED: "na"}.get(
            c.state, "pass")
        est = ("not assessed (no application)" if c.stroke_mm is None else
               f"{c.stroke_mm:.1f} &plusmn; {_fmt(c.stroke_sigma_mm)}")
        flag = " (near a boundary: measure by hand)" if c.uncertain else ""
        w(f'<tr><td>{_e(c.chamber_id)}</td><td class="num">{est}</td>'
          f'<td class="num">{c.stroke_limit_mm:.1f}</td>'
          f'<td class="num">{"&ndash;" if c.past_limit_mm is None else f"{c.past_limit_mm:+.1f}"}'
          f'</td><td class="{state_cls}">{_e(c.state)}{_e(flag)}</td>'
          f'<td class="num">{c.weight:g}</td></tr>')
    crit = cv.criteria
    could = (" (the brakes not assessed could still reach the threshold)"
             if cv.verdict != OUT_OF_SERVICE and cv.not_assessed else "")
    w(f'</table><p class="small">Out of service when {crit.oos_fraction:.0%} or more of the '
      f'{cv.brakes} configured service brake(s) are defective. A brake '
      f'{crit.defective_margin_mm:.2f} mm (1/4 in) or more past its readjustment limit is one '
      f'defective brake; one past it by less counts as {crit.half_weight:g}. Strokes are the '
      f'diagnostics&#39; estimates after each chamber&#39;s latest application, not a '
      f'measurement: an estimate within {crit.k_sigma:g} sigma of a boundary is flagged for '
      f'a manual check. Verdict: <b>{_e(cv.verdict)}</b>{could}.</p>')

    # ------------------------------------------------------------- plots
    w('<h2>Measured against model pressure, and residuals</h2>'
      '<p class="small">The model is the fault-free thesis model run in lockstep with the '
      'measured inputs; the residual is measured minus model. Grey: applications; red: the '
      'chamber&#39;s active faults.</p>')
    for tr in r.traces:
        w(f'<h3>{_e(tr.chamber_id)}</h3><p class="small">residual RMS '
          f'{_fmt(tr.residual_rms_kpa)} kPa, largest |residual| '
          f'{_fmt(tr.residual_max_abs_kpa)} kPa over {tr.t_s.size} samples</p>')
        w(_img(trace_figure(r, tr), f"{tr.chamber_id}: measured and model pressure, residual"))
    if not r.traces:
        w('<p>No chamber data in the log.</p>')
    w(f'<p class="small">airbrake-diag inspection report of <code>{_e(r.source)}</code>.</p>'
      '</body></html>\n')
    return "".join(out)
