"""Agents: the SAC learner and the continual-learning methods built on its hooks."""

from legion.agents import (
    baselines,  # noqa: F401  (registers the lifelong baselines)
    multitask,  # noqa: F401  (registers the multi-task baselines)
)
from legion.agents.method import METHODS, FineTune, Method, TaskVisit, make_method, register
from legion.agents.sac import SAC, STAT_NAMES, SACConfig

__all__ = [
    "METHODS",
    "SAC",
    "STAT_NAMES",
    "FineTune",
    "Method",
    "SACConfig",
    "TaskVisit",
    "make_method",
    "register",
]
