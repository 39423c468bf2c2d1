"""Discrepancy workflow: where simulation and measurement disagree, and which effect is missing.

It also says how much of the gap adding the effect closes.

``Discrepancy(config).fit(log)`` (estimator style) runs replay (multi-step-ahead window
prediction, :mod:`.replay`), localization (:mod:`.localize`), the effect library
(:mod:`.effects`), fitting and selection (:mod:`.fit`, :mod:`.selection`, :mod:`.workflow`);
the results are typed records (:mod:`.results`: :class:`Effect`, ``print(d)``,
``d.summary()``); :mod:`.report` writes the HTML report with its figures.
"""

from .base import DiscrepancyError, ModelConfig, config_from_log, load_config
from .effects import EFFECT_NAMES, apply_effects, library
from .replay import WindowPredictor, closed_loop
from .results import Effect, UnexplainedChannel
from .workflow import Discrepancy

__all__ = ["Discrepancy", "Effect", "UnexplainedChannel", "DiscrepancyError", "ModelConfig", "config_from_log",
           "load_config", "EFFECT_NAMES", "library", "apply_effects", "WindowPredictor", "closed_loop"]
