"""The inspection report: one self-contained HTML page from a recorded log.

* :mod:`airbrake_diag.report.cvsa`: the CVSA out-of-service projection (pure).
* :mod:`airbrake_diag.report.data`: :func:`build_report`, the report's content computed from a
  log's messages (pure).
* :mod:`airbrake_diag.report.html`: :func:`render_html`, the page with its plots inlined
  (pure: text out).
* :mod:`airbrake_diag.report.load`: :func:`load_report`, the shell that reads the log (and
  runs the diagnostics over it when it has none).

``airbrake-diag report LOG.mcap --out report.html`` (``airbrake_diag/cli/report.py``);
``docs/report.md``.
"""
