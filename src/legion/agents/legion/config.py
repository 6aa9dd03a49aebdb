"""Settings of the LEGION agent (:class:`LegionConfig`, the ``legion.*`` config keys).

The defaults are the authors' (the ``paper`` preset); the ``quick`` and ``smoke`` presets
scale the schedules and shapes down (``legion.train.config.PRESETS``). ``docs/legion.md``
explains every field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from legion.errors import LegionError
from legion.knowledge.config import DPMMConfig

#: How the latent z handed to the actor and critics is formed.
Z_MODES = ("sample", "mean", "recall")
ASSIGNMENTS = ("soft", "hard")
TASK_INPUTS = ("language", "onehot")
EMBED_REDUCTIONS = ("sum", "mean")
MEMO_KEYS = ("task", "refit")
OBS_NORMS = ("workspace", "running", "none")
CLONE_INDEXES = ("task", "component")


@dataclass
class LegionConfig:
    """Every knob of the LEGION agent, with the authors' values as defaults."""

    z_dim: int = 10
    """Dimension of the task latent z (the authors: 10)."""
    encoder_hidden: int = 400
    """Width of the task encoder's layers (the authors: 400)."""
    encoder_layers: int = 3
    """Linear-ReLU layers of the task encoder before its mean and log-variance heads (3)."""
    decoder_hidden: int = 400
    """Width of the hidden layers of both decoders (400)."""
    decoder_layers: int = 3
    """Hidden layers of each decoder (3)."""
    dyn_weight: float = 0.5
    """ζ of eq. (12): weight of the dynamics loss (MSE of the predicted next state)."""
    embed_weight: float = 1.0
    """η of eq. (12): weight of the language-embedding reconstruction loss."""
    embed_reduction: str = "sum"
    """Reduction of the embedding loss: sum (squared errors summed over the batch and the
    embedding dimensions, the authors) or mean (summed over dimensions, averaged over rows)."""
    kl_weight: float = 0.001
    """ξ of eq. (12): weight of the knowledge-space KL of eq. (11)."""
    upstream_every: int = 50
    """Train the encoder and decoders once every this many env steps (the authors: 50)."""
    upstream_lr: float = 3e-4
    """Adam learning rate of the encoder and decoders (their own optimiser)."""
    upstream_batch_size: int = 0
    """Transitions per encoder/decoder update; 0 reuses the SAC batch of that step (the
    authors); otherwise a batch of this size is drawn from the buffer."""
    first_fit_step: int = 10_000
    """First knowledge-space fit at this step of every task (the authors: 10,000)."""
    refit_every: int = 100_000
    """Then refit every this many steps of the task (the authors: 100,000)."""
    refit_samples: int = 3_000
    """Transitions drawn uniformly from the whole buffer for each fit (the authors: 3,000)."""
    memo: str = "task"
    """Memoized-VB batches of the knowledge space: task (one batch per task, so a task whose
    data left the buffer keeps its summary) or refit (one batch replaced at every fit)."""
    refit_min_points: int = 32
    """With memo=task, a task with fewer latents in a fit's sample keeps its old summary."""
    record_per_task: int = 150
    """Latents per task kept in each knowledge record (a 150-step trajectory, as Fig. 3)."""
    z_mode: str = "sample"
    """z for acting and for the SAC batches during training: sample (reparameterised, the
    authors), mean (the encoder's mean) or recall (the mean of the most responsible
    knowledge-space component)."""
    eval_z_mode: str = "sample"
    """z during the evaluation rounds (the success matrix and curves)."""
    compare_z_modes: bool = True
    """At the end of every task also evaluate with the other z modes (z_modes.csv)."""
    probe_every_task: bool = False
    """At the end of every task, evaluate every task's environment under the latent of every
    task seen so far (its instruction as side information): the cross-conditioning probe,
    ``probe.csv``. One evaluation round per seen task."""
    detach_z: bool = True
    """Detach z for SAC (the authors): SAC gradients never reach the encoder. False lets them
    flow into the encoder, which SAC's optimiser then also steps."""
    obs_norm: str = "workspace"
    """Normalisation of the observations the encoder and the dynamics decoder see: workspace
    (every position mapped from Meta-World's workspace onto [-1, 1], a fixed map that cannot
    drift from task to task), running (running per-dimension mean and standard deviation,
    kept in the checkpoint) or none."""
    language_encoder: str = "minilm"
    """Sentence encoder of the task descriptions (read from the shipped embedding cache)."""
    language_mode: str = "canonical"
    """Task vector: canonical (the canonical description) or mean (of all descriptions)."""
    knowledge_space: bool = True
    """Ablation: false drops the knowledge space (KL to N(0, I) throughout, a plain VAE)."""
    language: bool = True
    """Ablation: false removes the task's side information (input and decoder): observation only."""
    observation: bool = True
    """Ablation: false feeds only the side information to the encoder (language only)."""
    language_decoder: bool = True
    """Ablation: false drops the language decoder p(I | z) and its loss."""
    dynamics_decoder: bool = True
    """Ablation: false drops the dynamics decoder p(s' | s, a, z) and its loss."""
    assignment: str = "soft"
    """Ablation: soft (eq. (11), responsibilities p_ik) or hard (the most responsible component)."""
    task_input: str = "language"
    """Ablation: side information is the task's language embedding or a one-hot task id."""
    clone_weight: float = 0.0
    """λ_π of behaviour cloning (:mod:`legion.agents.cloning`, the ClonEx-SAC mechanism of
    Wołczyk et al. 2022): at every task end the actor's outputs on ``clone_samples`` of the
    task's states are kept; later updates add λ_π·KL(old ‖ current) on a minibatch of the
    stored states of earlier tasks. 0 (the paper) switches it off."""
    clone_critic_weight: float = 0.0
    """λ_Q: the same for the critics, an MSE to their stored Q(s, a) (ClonEx's
    ``regularize_critic``, a distillation of the old critic); 0 switches it off."""
    clone_samples: int = 10_000
    """States kept per task for cloning, drawn from the replay buffer when the task ends."""
    clone_batch_size: int = 128
    """Stored states per update in the cloning terms."""
    clone_index: str = "component"
    """Which stored states are cloned while a task is learned: task (those of every other
    task, ClonEx) or component (of those, only the ones whose latent falls outside the
    knowledge-space components the current task occupies, so that a task that shares a
    component with an earlier one may change it; the task rule before the first fit)."""
    heads: int = 0
    """Knowledge-indexed output heads (:mod:`legion.agents.legion.heads`): this many slots of
    the actor's and critics' output layer, one per knowledge-space component, mixed by the
    component's responsibility for z; 0 (the paper) keeps one output layer."""
    dpmm: DPMMConfig = field(default_factory=DPMMConfig)

    def __post_init__(self) -> None:
        if isinstance(self.dpmm, dict):
            self.dpmm = DPMMConfig.from_dict(self.dpmm)
        choices = {
            "z_mode": (self.z_mode, Z_MODES),
            "eval_z_mode": (self.eval_z_mode, Z_MODES),
            "assignment": (self.assignment, ASSIGNMENTS),
            "task_input": (self.task_input, TASK_INPUTS),
            "embed_reduction": (self.embed_reduction, EMBED_REDUCTIONS),
            "memo": (self.memo, MEMO_KEYS),
            "obs_norm": (self.obs_norm, OBS_NORMS),
            "clone_index": (self.clone_index, CLONE_INDEXES),
        }
        for key, (value, valid) in choices.items():
            if value not in valid:
                raise LegionError(
                    f"config key legion.{key} must be one of {', '.join(valid)}, got {value!r}"
                )
        positive = {
            "z_dim": self.z_dim,
            "encoder_hidden": self.encoder_hidden,
            "encoder_layers": self.encoder_layers,
            "decoder_hidden": self.decoder_hidden,
            "decoder_layers": self.decoder_layers,
            "upstream_every": self.upstream_every,
            "refit_every": self.refit_every,
            "refit_samples": self.refit_samples,
            "refit_min_points": self.refit_min_points,
            "clone_samples": self.clone_samples,
            "clone_batch_size": self.clone_batch_size,
        }
        for key, value in positive.items():
            if value < 1:
                raise LegionError(f"config key legion.{key} must be >= 1, got {value}")
        for key, value in {
            "upstream_batch_size": self.upstream_batch_size,
            "first_fit_step": self.first_fit_step,
            "record_per_task": self.record_per_task,
            "heads": self.heads,
            "dyn_weight": self.dyn_weight,
            "embed_weight": self.embed_weight,
            "kl_weight": self.kl_weight,
            "clone_weight": self.clone_weight,
            "clone_critic_weight": self.clone_critic_weight,
        }.items():
            if value < 0:
                raise LegionError(f"config key legion.{key} must be >= 0, got {value}")
        if not self.upstream_lr > 0:
            raise LegionError(f"config key legion.upstream_lr must be > 0, got {self.upstream_lr}")
        if not (self.language or self.observation):
            raise LegionError(
                "legion.language=false and legion.observation=false leave the task encoder "
                "without input; switch one of them on"
            )
        if self.heads and not self.knowledge_space:
            raise LegionError(
                "legion.heads indexes output heads by knowledge-space component; it needs "
                "legion.knowledge_space=true"
            )
        if not self.knowledge_space:
            for key in ("z_mode", "eval_z_mode"):
                if getattr(self, key) == "recall":
                    raise LegionError(
                        f"legion.{key}=recall needs the knowledge space (legion.knowledge_space "
                        "is false)"
                    )

    # ------------------------------------------------------------------ derived

    @property
    def uses_side_input(self) -> bool:
        """Whether the encoder sees the side information (language or one-hot)."""
        return self.language

    @property
    def cloning(self) -> bool:
        """Whether either cloning term is on."""
        return self.clone_weight > 0 or self.clone_critic_weight > 0

    @property
    def uses_language_decoder(self) -> bool:
        return self.language and self.language_decoder

    def parts(self) -> dict[str, Any]:
        """Which parts of the method are on (recorded in the run folder)."""
        side = "language embedding" if self.task_input == "language" else "one-hot task id"
        return {
            "knowledge_space": self.knowledge_space,
            "side_input": self.uses_side_input,
            "observation_input": self.observation,
            "language_decoder": self.uses_language_decoder,
            "dynamics_decoder": self.dynamics_decoder,
            "assignment": self.assignment,
            "task_input": self.task_input,
            "side_information": side if self.language else None,
        }

    def parts_off(self) -> list[str]:
        """Names of the ablated parts (empty for the full method)."""
        p = self.parts()
        off = [
            name
            for name in (
                "knowledge_space",
                "side_input",
                "observation_input",
                "language_decoder",
                "dynamics_decoder",
            )
            if not p[name]
        ]
        if self.assignment == "hard":
            off.append("soft_assignment")
        if self.task_input == "onehot":
            off.append("language_embedding")
        return off

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LegionConfig:
        data = dict(data)
        dpmm = DPMMConfig.from_dict(data.pop("dpmm", {}))
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise LegionError(f"unknown legion config key(s): {', '.join(unknown)}")
        return cls(**data, dpmm=dpmm)
