"""LEGION: robotic lifelong reinforcement learning.

Folders follow the boxes of the paper's Fig. 5: ``tasks`` (the task stream and its
environments), ``language`` (side information), ``knowledge`` (the Dirichlet-process
knowledge space), ``agents`` (SAC and the methods built on it), ``replay``, ``train``,
``metrics`` and ``report``.
"""

__version__ = "0.1.0"
