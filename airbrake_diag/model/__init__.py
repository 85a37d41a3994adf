"""The thesis model: parameters, compiled kernel (4.1)-(4.67), and the model object."""

from airbrake_diag.model.brake import BrakeModel, ModelState, SeriesResult, ValvePhase
from airbrake_diag.model.params import Faults, ModelParams, hold_pressure_pa, load_params

__all__ = ["BrakeModel", "Faults", "ModelParams", "ModelState", "SeriesResult", "ValvePhase",
           "hold_pressure_pa", "load_params"]
