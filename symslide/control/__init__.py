"""High-level controllers: the paper's normal-force control and the impedance baseline."""

from .base import Controller, ControlOutput, Measurements
from .gains import Gains
from .laws import CONTROLLERS, ImpedanceController, NormalForceController, make_controller

__all__ = ["Measurements", "ControlOutput", "Controller", "Gains", "NormalForceController",
           "ImpedanceController", "CONTROLLERS", "make_controller"]
