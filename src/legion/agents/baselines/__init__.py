"""The lifelong baselines, each one file overriding hooks of :class:`legion.agents.Method`.

==================  ===================================================  =================
name                method                                               conditioning
==================  ===================================================  =================
``finetune``        plain SAC, buffer emptied per task (in ``method``)   none
``l2``              quadratic penalty toward earlier tasks' parameters   one-hot task id
``ewc``             the same, weighted by each task's diagonal Fisher    one-hot task id
``packnet``         a pruned, frozen weight share per task               one-hot + mask
``agem``            gradients projected against an episodic memory       one-hot task id
``reservoir``       reservoir replay, at most 50 % of a batch per task   none
``perfect-memory``  reservoir with a buffer of the stream's total steps  none
==================  ===================================================  =================

Importing this package registers them (``legion train --agent NAME``); ``docs/baselines.md``
gives their hyperparameters and sources.
"""

from legion.agents.baselines.agem import AGEM
from legion.agents.baselines.ewc import EWC
from legion.agents.baselines.l2 import L2
from legion.agents.baselines.packnet import PackNet
from legion.agents.baselines.perfect_memory import PerfectMemory
from legion.agents.baselines.reservoir import Reservoir
from legion.agents.method import FineTune

__all__ = ["AGEM", "EWC", "L2", "FineTune", "PackNet", "PerfectMemory", "Reservoir"]
