"""Deployment: a frozen agent behind a robot interface, with Sim2Real/Real2Sim transforms,
a safety shield, a fixed-rate control loop, a simulated robot and a network bridge.

``robot.observe() → Real2Sim → agent → Sim2Real → safety shield → robot.send()`` (see
docs/deploy.md). Nothing here imports training code. Names are loaded on first use, so
``import legion.deploy`` stays light (no MuJoCo, no torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Agent": "interface",
    "Command": "interface",
    "Detection": "interface",
    "Robot": "interface",
    "RobotObservation": "interface",
    "RobotState": "interface",
    "RigidTransform": "transforms",
    "fit_rigid": "transforms",
    "Calibration": "calibration",
    "load_calibration": "calibration",
    "ActionMapping": "mapping",
    "GripperSpec": "mapping",
    "ObservationMapping": "mapping",
    "Real2Sim": "mapping",
    "Sim2Real": "mapping",
    "Box": "shield",
    "SafetyShield": "shield",
    "ShieldConfig": "shield",
    "load_shield_config": "shield",
    "EmergencyStop": "estop",
    "Deployment": "runtime",
    "DeploymentLog": "runtime",
    "LoopConfig": "runtime",
    "SimConfig": "sim",
    "SimRobot": "sim",
    "RemoteRobot": "bridge",
    "RobotServer": "bridge",
    "AdversarialAgent": "agents",
    "ExpertAgent": "agents",
    "RandomAgent": "agents",
    "load_frozen_agent": "agents",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'legion.deploy' has no attribute {name!r}")
    return getattr(importlib.import_module(f"legion.deploy.{module}"), name)
