"""Worst-case robust synthesis of k_n and the torque limit: closed loop from the model, optimization, certificate."""

from .certify import MonteCarlo, clopper_pearson
from .closed_loop import THETA, Linearization, LinearizationError, LoopParameters, SampledLoop
from .robust import RobustTuner, SynthesisError, scenario_bound
from .sets import UncertaintySets
from .tune import tune

__all__ = ["THETA", "LoopParameters", "SampledLoop", "Linearization", "LinearizationError", "UncertaintySets",
           "RobustTuner", "SynthesisError", "scenario_bound", "MonteCarlo", "clopper_pearson", "tune"]
