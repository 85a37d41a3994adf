"""Shared fixtures: the embedded Table I parameters and pressure helpers."""

from __future__ import annotations

import pytest

from airbrake_diag.model import load_params
from airbrake_diag.units import PSI_PA


@pytest.fixture(scope="session")
def params():
    """The embedded default parameters (configs/table1.toml)."""
    return load_params()


@pytest.fixture(scope="session")
def p_atm(params):
    return params.flow.p_atm_pa


@pytest.fixture(scope="session")
def psig(params):
    """Gauge psi -> absolute Pa."""
    return lambda value: params.flow.p_atm_pa + value * PSI_PA
