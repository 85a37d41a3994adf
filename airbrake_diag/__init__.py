"""airbrake-diag: model-based diagnostics for S-cam air brakes (Subramanian 2003 thesis model)."""

__version__ = "0.1.0"
