"""Run configuration: one dataclass tree, named presets, ``key=value`` overrides.

``legion train --preset quick sac.batch_size=256 steps_per_task=20000`` starts from the
``quick`` preset and overrides two fields; ``legion train --help-config`` lists every field
with its documentation. The resolved configuration is written to the run folder and is what
``--resume`` continues with.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from legion.agents.legion import LegionConfig
from legion.agents.options import MethodConfig
from legion.agents.sac import SACConfig
from legion.errors import LegionError, closest
from legion.replay import ReplayConfig
from legion.train.recipes import recipe_overrides


@dataclass
class TrainConfig:
    stream: str = "easy-to-hard"
    """Task stream: a name (easy-to-hard, reverse, random, few-shot), a list a,b,c or a file."""
    steps_per_task: int = 1_000_000
    """Env steps spent on each task."""
    loops: int = 0
    """Repetitions of the stream (0: the stream's default, 3 for few-shot, else 1)."""
    agent: str = "legion"
    """Continual-learning method (``legion train --help`` lists them)."""
    mode: str = "lifelong"
    """lifelong (one task after another) or multitask (every task of the stream at once)."""
    seed: int = 0
    """Seed of everything: layouts, networks, replay sampling, exploration."""
    obs_layout: str = "paper12"
    """Observation layout: paper12 (the paper's 12-d state) or full39."""
    layout_mode: str = "fixed"
    """Object/goal layouts: fixed (one per task and seed, as the authors ran) or random."""
    episode_steps: int = 150
    """Steps per episode (episodes end by truncation)."""
    warmup_steps: int = 1500
    """Uniform random-action steps at the start of every task."""
    updates_per_step: float = 1.0
    """Gradient updates per env step (fractions allowed, e.g. 0.5)."""
    recipe: str = "plain"
    """A named group of learner settings applied before the other overrides
    (``legion.train.recipes``: plain, layernorm, simba, crossq, utd2-resets)."""
    eval_every: int = 10_000
    """Evaluate every task of the stream every this many env steps (and at each task end)."""
    eval_protocol: str = "heldout"
    """Where evaluation episodes play: heldout (one episode on each of eval_layouts held-out
    layouts per task, the same for every method and seed; the training layout's success is
    logged beside it in fixed mode) or training (eval_episodes episodes of the training
    layout(s), the protocol of runs written before held-out layouts existed)."""
    eval_layouts: int = 20
    """Held-out evaluation layouts per task (eval_protocol=heldout)."""
    eval_seed: int = 0
    """Seed of the held-out layouts and of a sampling policy's evaluation noise, independent
    of the training seed."""
    eval_episodes: int = 10
    """Evaluation episodes per task under eval_protocol=training (deterministic actions)."""
    checkpoint_every: int = 50_000
    """Checkpoint at the first episode boundary after every this many env steps (0: never)."""
    log_every: int = 1_000
    """Training statistics are averaged and written every this many env steps."""
    diagnostics: bool = False
    """At every task end, measure every seen task's value error, action drift and gradient
    interference (``legion.train.diagnostics``; ``diagnostics.csv``). It leaves training
    unchanged."""
    diagnostic_episodes: int = 5
    """Evaluation layouts per task on which the value error is measured (episodes run to the
    time limit)."""
    diagnostic_states: int = 256
    """Stored states per task kept at its end to measure later action drift."""
    diagnostic_batch: int = 256
    """Transitions per task in each gradient of the interference measurement."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    threads: int = 0
    """Torch intra-op threads (0: all cores)."""
    progress: bool = True
    """Show a progress bar."""
    tensorboard: bool = True
    """Also write TensorBoard event files."""
    sac: SACConfig = field(default_factory=SACConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    legion: LegionConfig = field(default_factory=LegionConfig)
    method: MethodConfig = field(default_factory=MethodConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        data = dict(data)
        sac = SACConfig(**data.pop("sac", {}))
        replay = ReplayConfig(**data.pop("replay", {}))
        legion = LegionConfig.from_dict(data.pop("legion", {}))
        method = MethodConfig.from_dict(data.pop("method", {}))
        return cls(**data, sac=sac, replay=replay, legion=legion, method=method)


#: Settings that change what a run records or shows, not how it trains (dotted for nested
#: options): two runs that differ only in these train identically, step for step. The
#: diagnostics and LEGION's probe restore every random stream they draw from
#: (tests/test_diagnostics.py), which is what lets one experiment's runs stand for another's.
OBSERVING = (
    "diagnostics",
    "diagnostic_episodes",
    "diagnostic_states",
    "diagnostic_batch",
    "legion.probe_every_task",
    "progress",
    "tensorboard",
)


def training_settings(cfg: TrainConfig) -> dict[str, Any]:
    """The configuration as flat ``dotted.key -> value`` without :data:`OBSERVING`: equal
    for two runs that train identically."""
    flat: dict[str, Any] = {}
    for key, value in cfg.to_dict().items():
        if isinstance(value, dict):
            flat.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            flat[key] = value
    return {k: v for k, v in flat.items() if k not in OBSERVING}


#: Training modes: tasks one after another, or all tasks at once.
MODES = ("lifelong", "multitask")
#: Evaluation protocols (``eval_protocol``).
EVAL_PROTOCOLS = ("heldout", "training")

#: The ``table-stream`` preset's stream: the seven subtasks of "clean the table", each in
#: the composite ``table`` scene, in the paper's easy-to-hard order (drawer-open, not one of
#: the paper's ten, just before drawer-close, as the command does them).
TABLE_STREAM = (
    "table/push",
    "table/faucet-open",
    "table/drawer-open",
    "table/drawer-close",
    "table/button-press-topdown",
    "table/peg-unplug-side",
    "table/window-close",
)

#: The ``cpu`` preset's stream: Meta-World tasks that plain SAC of the CPU size learns alone
#: on random layouts, held-out evaluation, within 50k env steps (docs/training.md, "The CPU
#: stream", from ``results/stream-screen*/``).
CPU_STREAM = ("reach", "drawer-close", "door-close", "coffee-button")

PAPER_SAC = SACConfig(hidden=300, layers=4, style="paper", batch_size=512)

#: Network sizes and LEGION schedules of the presets that run on a 2-core CPU (`quick`,
#: `table-stream`): the measured choice of docs/training.md.
CPU_SIZES: dict[str, Any] = {
    "sac": {"hidden": 256, "layers": 2, "style": "relu", "batch_size": 128},
    "legion": {
        "embed_reduction": "mean",
        "encoder_hidden": 256,
        "encoder_layers": 2,
        "decoder_hidden": 256,
        "decoder_layers": 2,
        "upstream_every": 10,
        "first_fit_step": 5_000,
        "refit_every": 10_000,
    },
}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "stream": "easy-to-hard",
        "steps_per_task": 1_000_000,
        "layout_mode": "fixed",
        "warmup_steps": 1500,
        "eval_every": 10_000,
        "eval_episodes": 10,
        "checkpoint_every": 50_000,
        "sac": dataclasses.asdict(PAPER_SAC),
        "replay": {"policy": "perfect-memory", "capacity": 10_000_000},
    },
    "quick": {
        "stream": "reach,drawer-close,handle-press",
        "steps_per_task": 40_000,
        "layout_mode": "fixed",
        "warmup_steps": 1500,
        "eval_every": 5_000,
        "eval_episodes": 10,
        "checkpoint_every": 20_000,
        **CPU_SIZES,
    },
    "cpu": {
        "stream": ",".join(CPU_STREAM),
        "steps_per_task": 50_000,
        "layout_mode": "random",
        "eval_protocol": "heldout",
        "eval_layouts": 20,
        "warmup_steps": 1500,
        "eval_every": 5_000,
        "checkpoint_every": 10_000,
        **CPU_SIZES,
    },
    "table-stream": {
        "stream": ",".join(TABLE_STREAM),
        "steps_per_task": 200_000,
        "layout_mode": "fixed",
        "warmup_steps": 1500,
        "eval_every": 10_000,
        "eval_episodes": 10,
        "checkpoint_every": 50_000,
        **CPU_SIZES,
    },
    "smoke": {
        "stream": "reach,drawer-close",
        "steps_per_task": 1_500,
        "layout_mode": "fixed",
        "warmup_steps": 300,
        "eval_every": 750,
        "eval_episodes": 2,
        "eval_layouts": 2,
        "checkpoint_every": 600,
        "log_every": 150,
        "sac": {"hidden": 64, "layers": 2, "style": "relu", "batch_size": 64},
        "legion": {
            "embed_reduction": "mean",
            "encoder_hidden": 64,
            "decoder_hidden": 64,
            "decoder_layers": 2,
            "upstream_every": 5,
            "first_fit_step": 500,
            "refit_every": 500,
            "refit_samples": 600,
        },
    },
}
PRESET_HELP = {
    "paper": "the paper: 10 tasks x 1M steps, the authors' networks and settings (GPU-sized)",
    "quick": "three tasks that SAC learns on a 2-core CPU; shows learning and forgetting",
    "cpu": "the CPU stream: four tasks on random layouts, held-out evaluation, 50k steps each "
    "(200k env steps); every cpu-scale `legion reproduce` experiment",
    "table-stream": "the 7 subtasks of 'clean the table', each in the table scene, x 200k steps, "
    "quick's networks (overnight on a 2-core CPU); then `legion compose 'clean the table'`",
    "smoke": "two tasks, a few thousand steps, tiny networks: for tests",
}
#: What to run after a preset's training, printed at its end (``{run}``: the run folder).
PRESET_NEXT = {
    "table-stream": "legion compose 'clean the table' --policy {run} --order random --orders 10 "
    "--with-expert",
}


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def all_keys(cls: type = TrainConfig, prefix: str = "") -> dict[str, tuple[Any, str]]:
    """Every settable key (dotted for nested sections) with its type and documentation."""
    docs = _field_docs(cls)
    out: dict[str, tuple[Any, str]] = {}
    for f in dataclasses.fields(cls):
        typ = _field_types(cls)[f.name]
        if dataclasses.is_dataclass(typ):
            out.update(all_keys(typ, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = (typ, docs.get(f.name, ""))
    return out


def _field_docs(cls: type) -> dict[str, str]:
    """Field docstrings (the string literal after each field) read from the source."""
    import ast
    import inspect
    import textwrap

    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            docs[node.target.id] = nxt.value.value.strip()
    return docs


def _parse_value(key: str, raw: str, typ: Any) -> Any:
    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (types.UnionType, typing.Union):
        if raw.lower() in ("none", "null") and type(None) in args:
            return None
        typ = next(a for a in args if a is not type(None))
    try:
        if typ is bool:
            low = raw.lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError(raw)
        if typ is int:
            return int(float(raw)) if ("e" in raw.lower() and raw.lower() != "e") else int(raw)
        if typ is float:
            return float(raw)
        return str(raw)
    except ValueError:
        raise LegionError(
            f"override {key}={raw!r}: expected {getattr(typ, '__name__', typ)}"
        ) from None


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``key=value`` strings (dotted keys for nested sections) to a config dict."""
    keys = all_keys()
    data = json.loads(json.dumps(data))
    for item in overrides:
        if "=" not in item:
            raise LegionError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        key = key.strip().replace("-", "_")
        if key not in keys:
            hint = closest(key, keys)
            raise LegionError(
                f"unknown config key {key!r}"
                + (f" (closest: {', '.join(hint)})" if hint else "")
                + f"; valid keys: {', '.join(keys)}"
            )
        value = _parse_value(key, raw.strip(), keys[key][0])
        node = data
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return data


def resolve_config(preset: str = "quick", overrides: list[str] | None = None) -> TrainConfig:
    """The preset's configuration, then its ``recipe``'s settings, then ``overrides``,
    validated."""
    if preset not in PRESETS:
        hint = closest(preset, PRESETS)
        raise LegionError(
            f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}"
            + (f" (closest: {', '.join(hint)})" if hint else "")
        )
    base = TrainConfig().to_dict()
    preset_data = PRESETS[preset]
    for k, v in preset_data.items():
        if isinstance(v, dict):
            base[k].update(v)
        else:
            base[k] = v
    overrides = list(overrides or [])
    recipe = base["recipe"]
    for item in overrides:
        key, _, value = item.partition("=")
        if key.strip() == "recipe":
            recipe = value.strip()
    data = apply_overrides(base, recipe_overrides(recipe) + overrides)
    cfg = TrainConfig.from_dict(data)
    validate(cfg)
    return cfg


def validate(cfg: TrainConfig) -> None:
    """Range checks that would otherwise fail deep inside a run."""
    from legion.tasks.env import check_layout_mode, check_obs_layout

    check_obs_layout(cfg.obs_layout)
    if cfg.mode not in MODES:
        raise LegionError(f"config key mode must be one of {', '.join(MODES)}, got {cfg.mode!r}")
    check_layout_mode(cfg.layout_mode)
    from legion.replay.device import GATHER

    if cfg.replay.gather not in GATHER:
        raise LegionError(
            f"config key replay.gather must be one of {', '.join(GATHER)}, "
            f"got {cfg.replay.gather!r}"
        )
    if cfg.eval_protocol not in EVAL_PROTOCOLS:
        raise LegionError(
            f"config key eval_protocol must be one of {', '.join(EVAL_PROTOCOLS)}, "
            f"got {cfg.eval_protocol!r}"
        )
    positive = {
        "eval_layouts": cfg.eval_layouts,
        "steps_per_task": cfg.steps_per_task,
        "episode_steps": cfg.episode_steps,
        "eval_every": cfg.eval_every,
        "eval_episodes": cfg.eval_episodes,
        "log_every": cfg.log_every,
        "sac.batch_size": cfg.sac.batch_size,
        "sac.hidden": cfg.sac.hidden,
        "sac.layers": cfg.sac.layers,
        "sac.policy_delay": cfg.sac.policy_delay,
        "diagnostic_episodes": cfg.diagnostic_episodes,
        "diagnostic_states": cfg.diagnostic_states,
        "diagnostic_batch": cfg.diagnostic_batch,
    }
    for key in ("sac.actor_hidden", "sac.actor_layers"):
        value = getattr(cfg.sac, key.split(".")[1])
        if value is not None:
            positive[key] = value
    for key, value in positive.items():
        if value < 1:
            raise LegionError(f"config key {key} must be >= 1, got {value}")
    for key, value in {
        "warmup_steps": cfg.warmup_steps,
        "checkpoint_every": cfg.checkpoint_every,
        "loops": cfg.loops,
        "threads": cfg.threads,
        "sac.reset_every": cfg.sac.reset_every,
        "sac.weight_decay": cfg.sac.weight_decay,
    }.items():
        if value < 0:
            raise LegionError(f"config key {key} must be >= 0, got {value}")
    if cfg.updates_per_step < 0:
        raise LegionError(f"config key updates_per_step must be >= 0, got {cfg.updates_per_step}")
    if cfg.diagnostics and cfg.mode != "lifelong":
        raise LegionError(
            "diagnostics=true measures the tasks of a lifelong stream at its task ends; "
            f"mode={cfg.mode} has none"
        )
    heldout = cfg.eval_protocol == "heldout"
    if cfg.diagnostics and heldout and cfg.diagnostic_episodes > cfg.eval_layouts:
        raise LegionError(
            f"diagnostic_episodes ({cfg.diagnostic_episodes}) must not exceed eval_layouts "
            f"({cfg.eval_layouts}): they are the first of the evaluation layouts"
        )
    from legion.agents.networks import STYLES
    from legion.agents.sac import COMPILE_MODES

    if cfg.sac.compile not in COMPILE_MODES:
        raise LegionError(
            f"config key sac.compile must be one of {', '.join(COMPILE_MODES)}, "
            f"got {cfg.sac.compile!r}"
        )

    if cfg.sac.style not in STYLES:
        raise LegionError(
            f"config key sac.style must be one of {', '.join(STYLES)}, got {cfg.sac.style!r}"
        )
    if cfg.sac.style == "batchrenorm" and cfg.sac.target_network:
        raise LegionError(
            "sac.style=batchrenorm is CrossQ's critic and trains without target networks: "
            "add sac.target_network=false"
        )
