"""Diagnostics on top of the lockstep model: applications and FMVSS timing, fault decisions,
estimation, DM1."""
