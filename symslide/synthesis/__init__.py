"""Worst-case robust synthesis of k_n and the torque limit: closed loop from the model, optimization, certificate."""

from .closed_loop import Linearization, LinearizationError, LoopParameters, SampledLoop

__all__ = ["LoopParameters", "SampledLoop", "Linearization", "LinearizationError"]
