"""Deployment: a frozen agent behind a robot interface, with Sim2Real/Real2Sim transforms,
a safety shield, a fixed-rate control loop, a simulated robot and a network bridge.

``agent → Real2Sim/Sim2Real → safety shield → robot`` (see docs/deploy.md). Nothing here
imports training code.
"""
