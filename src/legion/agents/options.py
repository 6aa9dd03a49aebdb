"""Hyperparameters of the baselines as typed config sections (``method.AGENT.KEY`` keys).

``legion train --agent ewc method.ewc.coef=1e3`` sets EWC's λ; ``legion train --help-config``
lists every key with its documentation. Each section's defaults are the method's published
settings (``docs/baselines.md`` gives the sources); an agent reads only its own section, and
the run folder's ``config.json`` records all of them under ``config.method``.

LEGION's own settings are the ``legion.*`` section (:class:`legion.agents.legion.LegionConfig`);
plain SAC, ``finetune``, ``onehot`` and ``mtsac`` have no settings beyond ``sac.*``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any


@dataclass
class L2Options:
    coef: float = 1e5
    """λ of the quadratic penalty (Continual World: 1e5)."""
    regularize_critic: bool = False
    """Also regularise the critics (Continual World: actor only)."""


@dataclass
class EWCOptions:
    coef: float = 1e4
    """λ of the Fisher-weighted penalty (Continual World: 1e4)."""
    regularize_critic: bool = False
    """Also regularise the critics (Continual World: actor only)."""
    fisher_batches: int = 10
    """Batches of the task's transitions the Fisher is estimated on, at its end."""
    fisher_batch_size: int = 256
    """Transitions per Fisher batch."""


@dataclass
class PackNetOptions:
    retrain_fraction: float = 0.1
    """Share of a task's steps spent retraining its pruned weights (Continual World: 10 %)."""
    regularize_critic: bool = False
    """Also pack the critics (Continual World: actor only)."""
    clipnorm: float | None = None
    """Clip the gradient norm to this value (None: no clipping)."""


@dataclass
class AGEMOptions:
    memory_per_task: int = 10_000
    """Episodic-memory transitions kept per task (the paper: 10,000)."""
    memory_batch: int = 128
    """Memory transitions per reference gradient (Continual World: 128)."""


@dataclass
class ReservoirOptions:
    capacity_tasks: float = 1.0
    """Buffer size in tasks' worth of steps (one task: the authors' 1M with 1M steps/task)."""
    max_task_fraction: float = 0.5
    """Largest share of a batch one task may take (the paper: 50 %)."""


@dataclass
class PerfectMemoryOptions:
    max_task_fraction: float = 0.5
    """Largest share of a batch one task may take (the paper: 50 %)."""


@dataclass
class FiLMOptions:
    task_hidden: int = 50
    """Width of the FiLM generator's hidden layers (mtrl's task encoder: 50)."""
    task_layers: int = 2
    """Hidden layers of the FiLM generator (mtrl's task encoder: 2)."""
    language_encoder: str = "minilm"
    """Sentence encoder of the task descriptions (the shipped embedding cache)."""
    language_mode: str = "canonical"
    """Task vector: canonical description or mean of all descriptions."""


@dataclass
class CAREOptions:
    experts: int = 4
    """Encoders in the mixture, k (mtrl's CARE on MT10: 4)."""
    encoder_hidden: int = 50
    """Width of each encoder's hidden layer (mtrl: 50)."""
    encoder_layers: int = 1
    """Hidden layers of each encoder (mtrl: 2 linear layers, i.e. 1 hidden)."""
    feature_dim: int = 50
    """Output size of each encoder (mtrl's encoder_feature_dim: 50)."""
    task_dim: int = 50
    """Size of the task encoding computed from the language embedding (mtrl: 50)."""
    task_hidden: int = 50
    """Width of the task encoder's and the attention network's hidden layers (mtrl: 50)."""
    temperature: float = 1.0
    """Softmax temperature of the attention over encoders (mtrl: 1.0)."""
    detach_attention: bool = True
    """The attention reads a detached task encoding (mtrl's should_detach_task_encoding)."""
    language_encoder: str = "minilm"
    """Sentence encoder of the task descriptions (the shipped embedding cache)."""
    language_mode: str = "canonical"
    """Task vector: canonical description or mean of all descriptions."""


@dataclass
class MethodConfig:
    """One section per baseline with hyperparameters (``method.AGENT.KEY``)."""

    l2: L2Options = field(default_factory=L2Options)
    ewc: EWCOptions = field(default_factory=EWCOptions)
    packnet: PackNetOptions = field(default_factory=PackNetOptions)
    agem: AGEMOptions = field(default_factory=AGEMOptions)
    reservoir: ReservoirOptions = field(default_factory=ReservoirOptions)
    perfect_memory: PerfectMemoryOptions = field(default_factory=PerfectMemoryOptions)
    film: FiLMOptions = field(default_factory=FiLMOptions)
    care: CAREOptions = field(default_factory=CAREOptions)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MethodConfig:
        """Sections missing from ``data`` (run folders written before they existed) take
        their defaults."""
        types = {f.name: f.default_factory for f in dataclasses.fields(cls)}  # type: ignore[misc]
        return cls(**{k: types[k](**v) for k, v in data.items()})

    def options_for(self, agent: str) -> dict[str, Any]:
        """Constructor keywords of ``agent`` (empty for an agent without a section)."""
        section = getattr(self, agent.replace("-", "_"), None)
        if not dataclasses.is_dataclass(section):
            return {}
        return dataclasses.asdict(section)
