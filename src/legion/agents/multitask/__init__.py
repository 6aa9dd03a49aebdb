"""The multi-task baselines (``legion train --mode multitask --agent NAME``): every task of
the stream trained at once (:mod:`legion.train.multitask`).

==========  ==========================================================  =====================
name        method                                                      conditioning
==========  ==========================================================  =====================
``mtsac``   one SAC, one temperature per task                           one-hot task id
``film``    hidden layers of actor and critics modulated per task       language embedding
``care``    mixture of k encoders attended by the task                  language embedding
``legion``  the LEGION agent (:mod:`legion.agents.legion`) on all tasks  language + knowledge
==========  ==========================================================  =====================

Importing this package registers them; ``docs/baselines.md`` gives their hyperparameters
and sources.
"""

from legion.agents.multitask.care import CARE
from legion.agents.multitask.film import FiLM
from legion.agents.multitask.modules import CARENetwork, FiLMNetwork
from legion.agents.multitask.mtsac import MTSAC

__all__ = ["CARE", "MTSAC", "CARENetwork", "FiLM", "FiLMNetwork"]
