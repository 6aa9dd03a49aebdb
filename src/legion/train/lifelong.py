"""The lifelong training loop: one task after another, every task evaluated throughout.

For each visit of the stream (task, position, loop):

1. the method's ``on_task_start`` hook runs; the optimiser is re-created and/or the replay
   buffer emptied when the method says so;
2. ``warmup_steps`` uniform random actions, then actions from the policy; every env step is
   stored in the replay buffer and followed by ``updates_per_step`` SAC updates (after the
   warm-up);
3. every ``eval_every`` global steps, and at the end of the visit, **all** tasks of the stream
   are evaluated by the vectorised evaluator (deterministic actions);
4. ``on_task_end`` runs.

Checkpoints are written at episode boundaries (and task ends), where the only environment
state is its layout generator, so a resumed run continues bit for bit: the same curves as a
run never interrupted. SIGINT (Ctrl-C) or SIGTERM (a cluster's preemption) asks the loop to
write one more checkpoint at the end of the episode under way and stop
(:class:`TrainingStopped`); a second signal stops at once (:mod:`legion.train.signals`).
The run's clock and update statistics are :mod:`legion.train.clock`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from legion.agents.method import Method, TaskVisit
from legion.agents.policy import build_policy
from legion.agents.sac import SAC
from legion.errors import LegionError, NonFiniteError
from legion.replay import Batch
from legion.replay.device import DeviceReplay, gathers_on_device
from legion.tasks.catalogue import load_catalogue
from legion.tasks.env import ACTION_DIM, OBS_LAYOUTS, NonFiniteObservation, TaskEnv
from legion.tasks.evaluate import EvalResult, Evaluator
from legion.tasks.layouts import layout_table
from legion.tasks.streams import Stream, parse_stream
from legion.train.checkpoint import CheckpointWriter, latest_checkpoint, load_checkpoint
from legion.train.clock import TRAIN_CLOCK_VERSION, RunClock, TrainStats
from legion.train.config import TrainConfig
from legion.train.diagnostics import Diagnostics
from legion.train.provenance import (
    close_stretch,
    git_state,
    machine_load,
    sample_load,
    start_stretch,
)
from legion.train.rundir import RunFolder
from legion.train.signals import StopRequest, TrainingStopped

__all__ = [
    "Learner",
    "LoopView",
    "NonFiniteError",
    "Position",
    "TrainingStopped",
    "agents_for_mode",
    "eval_protocol",
    "make_evaluators",
    "make_learner",
    "resume",
    "train",
]

#: Seed offset between loops of a stream in ``random`` layout mode (a revisit sees new
#: layouts; in ``fixed`` mode it sees the task's one layout again).
LOOP_SEED_STRIDE = 100_003


class LoopView:
    """The :class:`~legion.agents.contract.LearnerView` the loop hands its method: these
    attributes of the learner and nothing else."""

    __slots__ = ("_learner",)

    def __init__(self, learner: Learner) -> None:
        self._learner = learner

    sac = property(lambda self: self._learner.sac)
    buffer = property(lambda self: self._learner.buffer)
    device = property(lambda self: self._learner.device)
    cfg = property(lambda self: self._learner.cfg)
    tasks = property(lambda self: self._learner.tasks)
    catalogue = property(lambda self: self._learner.catalogue)
    schedule = property(lambda self: self._learner.schedule)
    pos = property(lambda self: self._learner.pos)
    run = property(lambda self: self._learner.run)
    evals = property(lambda self: self._learner.evals)

    def evaluate(self) -> EvalResult:
        return self._learner.evaluate()


@dataclass
class Position:
    """Where the loop is: visit index into the stream's schedule, step within the visit,
    global env step."""

    visit: int = 0
    step: int = 0
    global_step: int = 0


class Learner:
    """Owns the run: stream, method, SAC, replay, environments, evaluator, run folder."""

    def __init__(self, cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False) -> None:
        self.cfg = cfg
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.device = torch.device(cfg.device)
        self.catalogue = load_catalogue()
        self.stream: Stream = self._make_stream()
        if self.stream.steps_per_task != cfg.steps_per_task:
            # a stream file's own steps_per_task wins: one number for the loop, the replay
            # sizes and the recorded config
            cfg = self.cfg = dataclasses.replace(cfg, steps_per_task=self.stream.steps_per_task)
        self.tasks = self.stream.unique_tasks
        self.schedule: list[TaskVisit] = self._make_schedule()
        self.obs_dim = OBS_LAYOUTS[cfg.obs_layout]
        torch.manual_seed(cfg.seed)
        self.method: Method
        self.sac: SAC
        self.method, self.sac = build_policy(cfg, len(self.tasks), self.device)
        if cfg.mode not in self.method.modes:
            raise LegionError(
                f"agent {cfg.agent!r} does not run in {cfg.mode} mode; {cfg.mode} agents: "
                + ", ".join(agents_for_mode(cfg.mode))
            )
        replay = self.method.replay_config(cfg.replay, self.stream)
        self.buffer = replay.build(self.obs_dim, ACTION_DIM, seed=cfg.seed)
        if replay.policy == "perfect-memory" and replay.capacity < self.stream.total_steps:
            raise LegionError(
                f"replay.capacity={replay.capacity:,} is smaller than the stream's "
                f"{self.stream.total_steps:,} steps: perfect memory must keep every transition"
            )
        self.method.setup(LoopView(self))
        self.rng = np.random.default_rng(cfg.seed)
        self.pos = Position()
        self.evals: list[dict[str, Any]] = []
        self.update_debt = 0.0
        self.n_updates = 0
        self.stats = TrainStats(max(cfg.log_every, 1) * 4, self.device)
        self.clock = RunClock()
        self.stop = StopRequest()
        self._batch = Batch.allocate(cfg.sac.batch_size, self.obs_dim, ACTION_DIM)
        self._tbatch = self._batch.to_torch(self.device)
        #: copy every sampled batch to the device (off the CPU; on the CPU the torch batch
        #: shares the sampled arrays' memory). Tests set it on the CPU to run the copy path.
        self.copy_batches = self.device.type != "cpu"
        #: the storage mirrored on the device, batches gathered there (replay.gather)
        self.device_replay = (
            DeviceReplay(self.buffer, cfg.sac.batch_size, self.device)
            if gathers_on_device(cfg.replay.gather, self.device)
            else None
        )
        self.eval_layouts, self.evaluator, self.train_evaluator = make_evaluators(
            cfg, self.tasks, self.catalogue
        )
        self.run = RunFolder(run_dir, progress=cfg.progress, tensorboard=cfg.tensorboard)
        self.writer = CheckpointWriter(self.run.path)
        self.diagnostics = Diagnostics(self) if cfg.diagnostics else None
        self._env_rng_state: dict[str, Any] | None = None
        #: the run's stretches so far (:mod:`legion.train.provenance`); the last one is open
        self.stretches: list[dict[str, Any]] = []
        if resume:
            self._restore()
        else:
            self.run.create(cfg, self.stream, self.method)
            self.run.write_eval_layouts(self.eval_layouts, self.protocol())
        self.stretches.append(
            start_stretch(self.pos.global_step, threads=torch.get_num_threads(), device=cfg.device)
        )

    def _make_stream(self) -> Stream:
        cfg = self.cfg
        return parse_stream(
            cfg.stream,
            steps_per_task=cfg.steps_per_task,
            loops=cfg.loops or None,
            seed=cfg.seed,
            catalogue=self.catalogue,
        )

    def _make_schedule(self) -> list[TaskVisit]:
        """The visits the loop trains, in order: one per task of every loop of the stream."""
        return [
            TaskVisit(task=t, index=self.tasks.index(t), position=p, loop=loop)
            for loop, p, t in self.stream.schedule
        ]

    # ------------------------------------------------------------------ acting

    def _tid(self, index: int | np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(index), dtype=torch.long, device=self.device)

    def act(
        self,
        obs: np.ndarray,
        task_index: np.ndarray,
        deterministic: bool,
        noise: np.ndarray | None = None,
    ) -> np.ndarray:
        """Actions for a batch of observations of the given tasks (indices into ``tasks``);
        ``noise``: the evaluator's per-episode draws for a sampling method."""
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device)
        n = None if noise is None else torch.as_tensor(noise, device=self.device)
        return self.method.act(o, self._tid(task_index), deterministic, noise=n).cpu().numpy()

    def evaluate(self, evaluator: Evaluator | None = None) -> EvalResult:
        """One evaluation round of every task (deterministic actions), on the held-out
        layouts unless another ``evaluator`` is given; its time counts as evaluation."""
        t0 = time.perf_counter()
        res = (evaluator or self.evaluator).run(
            lambda o, t, n=None: self.act(o, t, deterministic=True, noise=n),
            noise_dim=self.method.evaluation_noise(),
        )
        self.clock.eval_seconds += time.perf_counter() - t0
        return res

    def protocol(self) -> dict[str, Any]:
        """How this run is evaluated (recorded in ``eval_layouts.json`` and the summary)."""
        return eval_protocol(self.cfg, self.evaluator, self.method.evaluation_z_mode())

    # ------------------------------------------------------------------ updating

    def _update(self) -> None:
        if self.device_replay is not None:
            b = self.device_replay.sample()
        else:
            self.buffer.sample(self.cfg.sac.batch_size, out=self._batch)
            b = self._batch.to_torch(self.device) if self.copy_batches else self._tbatch
        ctx, next_ctx = self.method.contexts(b)
        stats = self.sac.update(
            b,
            ctx,
            next_ctx,
            auxiliary_loss=self.method.auxiliary_loss(b),
            adjust_gradients=self.method.adjust_gradients,
        )
        self.method.after_update(b)
        if self.stats.full:
            self._flush_stats()
        self.stats.add(stats, self.pos.global_step)
        self.n_updates += 1

    def _flush_stats(self) -> None:
        """Average the statistics since the last flush, check them, write one row."""
        visit = self.schedule[min(self.pos.visit, len(self.schedule) - 1)]
        mean = self.stats.mean(
            lambda: (f"task {visit.task!r}, loop {visit.loop + 1}", self._latest_name())
        )
        if mean is not None:
            self.run.log_train(
                self.pos.global_step, visit.task, mean, self.n_updates, self.buffer_size()
            )

    def buffer_size(self) -> int:
        return len(self.buffer)

    def _latest_name(self) -> str:
        latest = latest_checkpoint(self.run.path)
        return latest.name if latest else "none written yet"

    # ------------------------------------------------------------------ the loop

    def _env_for(self, visit: TaskVisit) -> TaskEnv:
        seed = self.cfg.seed
        if self.cfg.layout_mode == "random":
            seed += visit.loop * LOOP_SEED_STRIDE
        return TaskEnv(
            self.catalogue.get(visit.task),
            obs_layout=self.cfg.obs_layout,
            layout_mode=self.cfg.layout_mode,
            seed=seed,
            max_episode_steps=self.cfg.episode_steps,
        )

    def train(self) -> dict[str, Any]:
        """Run (or continue) the whole stream; returns the run's summary."""
        total = self.stream.total_steps
        bar = self.run.progress_bar(total, self.pos.global_step)
        try:
            with self.stop.handling():
                while self.pos.visit < len(self.schedule):
                    self._run_visit(bar)
            self._flush_stats()
        except NonFiniteObservation as err:
            visit = self.schedule[self.pos.visit]
            raise NonFiniteError(
                f"at env step {self.pos.global_step:,} (task {visit.task!r}): {err}; the run "
                f"stopped, its last checkpoint ({self._latest_name()}) is intact"
            ) from None
        finally:
            bar.close()
        summary = self.run.finish(self.summary())
        return summary

    def _run_visit(self, bar) -> None:
        cfg = self.cfg
        visit = self.schedule[self.pos.visit]
        env = self._env_for(visit)
        if self.pos.step == 0:
            self._start_visit(visit)
        elif self._env_rng_state is not None and self.cfg.layout_mode == "random":
            # resuming mid-visit at an episode boundary: the next reset draws the layout the
            # uninterrupted run drew (fixed mode draws nothing after the first reset)
            env.mw.np_random.bit_generator.state = self._env_rng_state
        self._env_rng_state = None
        obs, _ = env.reset()
        ep_return, ep_success, ep_len = 0.0, False, 0
        checkpoint_due = False
        tid = np.array([visit.index])
        t_last, s_last = time.perf_counter(), self.pos.global_step
        self._start_clock()
        while self.pos.step < cfg.steps_per_task:
            if self.pos.step < cfg.warmup_steps:
                action = self.rng.uniform(-1.0, 1.0, ACTION_DIM).astype(np.float32)
            else:
                action = self.act(obs[None], tid, deterministic=False)[0]
                if not np.isfinite(action).all():
                    self._flush_stats()  # names the loss that went bad, if one did
                    raise NonFiniteError(
                        f"non-finite policy action at env step {self.pos.global_step + 1:,} "
                        f"(task {visit.task!r}); the run stopped, its last checkpoint "
                        f"({self._latest_name()}) is intact"
                    )
            next_obs, reward, terminated, truncated, info = env.step(action)
            self.buffer.add(obs, action, reward, next_obs, terminated, visit.index)
            obs = next_obs
            ep_return += reward
            ep_success |= info["success"]
            ep_len += 1
            self.pos.step += 1
            self.pos.global_step += 1
            last_step = self.pos.step == cfg.steps_per_task
            learning = self.pos.step > cfg.warmup_steps
            checkpoint_due |= self._after_env_step(visit, learning, last_step)
            g = self.pos.global_step
            if terminated or truncated or last_step:
                self.run.log_episode(g, visit, ep_return, ep_success, ep_len)
                ep_return, ep_success, ep_len = 0.0, False, 0
                if last_step:
                    break
                if checkpoint_due or self.stop.asked:
                    self._boundary_checkpoint(env.mw.np_random.bit_generator.state)
                    checkpoint_due = False
                obs, _ = env.reset()
            if g % 100 == 0:
                t_last, s_last = self._show_progress(bar, visit, t_last, s_last)
                self._note_stop()
        env.close()
        self._end_visit(bar, visit)
        self._stop_clock()

    def _note_stop(self) -> None:
        self.stop.note(self.run.log, self._latest_name())

    def _boundary_checkpoint(self, env_rng_state: Any) -> None:
        """A checkpoint at an episode boundary, where the envs' layout generators
        (``env_rng_state``) are their only state; then the stop a signal asked for, if any."""
        self._env_rng_state = env_rng_state
        path = self.checkpoint()
        self._env_rng_state = None
        self._stop_if_asked(path)

    def _stop_if_asked(self, checkpoint: Path) -> None:
        """Stop after ``checkpoint`` if a signal asked for it."""
        if self.stop.asked:
            self._note_stop()
            stop = TrainingStopped(self.stop.signum, self.pos.global_step, checkpoint)
            self.run.log(str(stop))
            self.run.close()
            raise stop

    def _start_clock(self) -> None:
        self.clock.start()

    def _stop_clock(self) -> None:
        self.clock.stop()

    @property
    def train_seconds(self) -> float:
        """Training wall time so far (:class:`~legion.train.clock.RunClock`)."""
        return self.clock.training_seconds()

    @property
    def eval_seconds(self) -> float:
        return self.clock.eval_seconds

    def _start_visit(self, visit: TaskVisit) -> None:
        """A visit begins: the method's switches and ``on_task_start``."""
        if self.method.reset_optimizer:
            self.sac.reset_optimizer()
        if self.method.reset_buffer:
            self.buffer.clear()
        self.method.on_task_start(visit)
        self.run.log(
            f"task {self.pos.visit + 1}/{len(self.schedule)}: {visit.task} "
            f"(loop {visit.loop + 1}) from step {self.pos.global_step:,}"
        )

    def _after_env_step(self, visit: TaskVisit, learning: bool, last_step: bool) -> bool:
        """Everything that follows one env step (already counted in ``pos``): its updates
        (when ``learning``), statistics and evaluation (always at the ``last_step`` of a
        visit). Returns True when a checkpoint falls due at this step."""
        cfg = self.cfg
        if learning and len(self.buffer) >= cfg.sac.batch_size:
            self.update_debt += cfg.updates_per_step
            while self.update_debt >= 1.0:
                self._update()
                self.update_debt -= 1.0
        g = self.pos.global_step
        if g % cfg.log_every == 0:
            self._flush_stats()
        if g % cfg.eval_every == 0 or last_step:
            self._evaluate_now(visit, end_of_task=last_step)
        return bool(cfg.checkpoint_every) and g % cfg.checkpoint_every == 0

    def _show_progress(self, bar, visit: TaskVisit, t_last: float, s_last: int) -> tuple:
        g = self.pos.global_step
        now = time.perf_counter()
        rate = (g - s_last) / max(now - t_last, 1e-9)
        bar.update(g - bar.n)
        bar.set_postfix_str(self.run.postfix(visit, rate, self.evals), refresh=False)
        return now, g

    def _end_visit(self, bar, visit: TaskVisit) -> None:
        """A visit ends: ``on_task_end``, then the next visit's position and a checkpoint."""
        bar.update(self.pos.global_step - bar.n)
        if self.diagnostics is not None:
            self.diagnostics.measure(visit)
        self.method.on_task_end(visit)
        self.pos.visit += 1
        self.pos.step = 0
        more = self.pos.visit < len(self.schedule)
        if self.cfg.checkpoint_every or (more and self.stop.asked):
            path = self.checkpoint()
            if more:
                self._stop_if_asked(path)

    def _evaluate_now(self, visit: TaskVisit, end_of_task: bool) -> None:
        self.stretches[-1] = sample_load(self.stretches[-1], machine_load())
        res = self.evaluate()
        train = None if self.train_evaluator is None else self.evaluate(self.train_evaluator)
        record = {
            "step": self.pos.global_step,
            "visit": self.pos.visit,
            "loop": visit.loop,
            "position": visit.position,
            "trained_task": visit.task,
            "step_in_task": self.pos.step,
            "end_of_task": end_of_task,
            "success": res.success_rate,
            "return": {t: float(r) for t, r in zip(res.tasks, res.returns.mean(axis=1))},
            "seconds": res.seconds,
        }
        if train is not None:
            record["train_layout_success"] = train.success_rate
        self.evals.append(record)
        self.run.log_eval(record)

    # ------------------------------------------------------------------ results

    def success_matrices(self) -> list[np.ndarray]:
        """One matrix per loop: row = evaluated task, column = after training on the
        column's task (the end-of-visit evaluation), as in the paper's Table 1."""
        n = len(self.tasks)
        out = []
        for loop in range(self.stream.loops):
            m = np.full((n, len(self.stream.tasks)), np.nan)
            for rec in self.evals:
                if rec["end_of_task"] and rec["loop"] == loop:
                    for i, t in enumerate(self.tasks):
                        m[i, rec["position"]] = rec["success"][t]
            out.append(m)
        return out

    def summary(self) -> dict[str, Any]:
        return {
            "global_step": self.pos.global_step,
            "updates": self.n_updates,
            "train_seconds": self.train_seconds,
            "eval_seconds": self.eval_seconds,
            "cpu_seconds": self.clock.process_seconds(),
            "tasks": list(self.tasks),
            "stream": self.stream.to_dict(),
            "matrices": [m.tolist() for m in self.success_matrices()],
            "evals": self.evals,
            "data_ratio": self.buffer.data_ratio_table().rows(),
            "data_ratio_header": self.buffer.data_ratio_table().header(),
            "protocol": self.protocol(),
            "provenance": self.provenance(),
        }

    def provenance(self) -> dict[str, Any]:
        """The code, clock definition and stretches of the run up to now."""
        stretches = self.stretches[:-1] + [close_stretch(self.stretches[-1], self.pos.global_step)]
        return {
            **git_state(),
            "train_clock_version": TRAIN_CLOCK_VERSION,
            "stretches": stretches,
        }

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> Path:
        self._check_finite_before_checkpoint()
        stats, stat_steps = self.stats.state()
        tensors = {
            "sac": self.sac.state_dict(),
            "method": self.method.state_dict(),
            "torch_rng": torch.get_rng_state(),
            **self._device_rng_state(),
            "stats": stats,
        }
        if self.diagnostics is not None:
            tensors["diagnostics"] = self.diagnostics.state_dict()
        state = {
            "position": dataclasses.asdict(self.pos),
            "rng": self.rng.bit_generator.state,
            "env_rng": self._env_rng_state,
            "evals": self.evals,
            "update_debt": self.update_debt,
            "n_updates": self.n_updates,
            "stat_steps": stat_steps,
            "train_seconds": self.clock.training_seconds(),
            "eval_seconds": self.eval_seconds,
            "cpu_seconds": self.clock.process_seconds(),
            "run": self.run.state(),
            "stretches": self.provenance()["stretches"],
        }
        path = self.writer.save(self.pos.global_step, tensors, state, self.buffer.save)
        self.run.log(f"checkpoint {path.name}")
        return path

    def _device_rng_state(self) -> dict[str, torch.Tensor]:
        """The CUDA generator of the run's device (sampling on a GPU draws from it), so that a
        CUDA run resumes exactly too; nothing on the CPU."""
        if self.device.type != "cuda":
            return {}
        return {"cuda_rng": torch.cuda.get_rng_state(self.device)}

    def _check_finite_before_checkpoint(self) -> None:
        if not self.stats.finite():
            self._flush_stats()  # raises with the step and tensor named

    def _restore(self) -> None:
        path = latest_checkpoint(self.run.path)
        if path is None:
            raise LegionError(
                f"{self.run.path} has no checkpoint to resume from (it stopped before its first "
                "checkpoint); start a new run"
            )
        tensors, state, replay_file = load_checkpoint(path)
        self.sac.load_state_dict(tensors["sac"])
        self.method.load_state_dict(tensors["method"])
        torch.set_rng_state(tensors["torch_rng"])
        if "cuda_rng" in tensors and self.device.type == "cuda":
            torch.cuda.set_rng_state(tensors["cuda_rng"], self.device)
        self.buffer.load(replay_file)
        self.rng.bit_generator.state = state["rng"]
        self.pos = Position(**state["position"])
        self._env_rng_state = state["env_rng"]
        self.evals = state["evals"]
        self.update_debt = state["update_debt"]
        self.n_updates = state["n_updates"]
        self.stats.load(tensors["stats"], state["stat_steps"])
        if self.diagnostics is not None and "diagnostics" in tensors:
            self.diagnostics.load_state_dict(tensors["diagnostics"], self.pos.global_step)
        self.clock.train_seconds = state["train_seconds"]
        self.clock.eval_seconds = state["eval_seconds"]
        self.clock.cpu_seconds = state.get("cpu_seconds")  # None: counted before it existed
        # runs checkpointed before stretches were recorded start their record here
        self.stretches = [dict(x) for x in state.get("stretches", [])]
        self.run.resume(state["run"], self.pos.global_step)
        self.run.log(f"resumed from {path.name} at step {self.pos.global_step:,}")


def evaluator_options(cfg: TrainConfig, catalogue) -> dict[str, Any]:
    """What every evaluator of a run shares: observation layout, seeds, episode length."""
    return dict(
        obs_layout=cfg.obs_layout,
        seed=cfg.seed,
        noise_seed=cfg.eval_seed,
        max_episode_steps=cfg.episode_steps,
        catalogue=catalogue,
    )


def make_evaluators(
    cfg: TrainConfig, tasks: tuple[str, ...], catalogue
) -> tuple[dict[str, np.ndarray] | None, Evaluator, Evaluator | None]:
    """The run's evaluation: ``(held-out layouts, evaluator, training-layout evaluator)``.

    ``eval_protocol=heldout``: one episode on each of ``eval_layouts`` held-out layouts per
    task (:mod:`legion.tasks.layouts`), and in ``fixed`` layout mode one episode on the
    training layout beside it (``train_layout_success``: memorisation shows as a gap).
    ``eval_protocol=training``: ``eval_episodes`` episodes of the training layout(s), no
    held-out layouts.
    """
    common = evaluator_options(cfg, catalogue)
    if cfg.eval_protocol == "training":
        ev = Evaluator(tasks, episodes=cfg.eval_episodes, layout_mode=cfg.layout_mode, **common)
        return None, ev, None
    layouts = layout_table(tasks, cfg.eval_layouts, eval_seed=cfg.eval_seed, catalogue=catalogue)
    ev = Evaluator(tasks, layouts=layouts, layout_mode="random", **common)
    train = None
    if cfg.layout_mode == "fixed":
        train = Evaluator(tasks, episodes=1, layout_mode="fixed", **common)
    return layouts, ev, train


def eval_protocol(cfg: TrainConfig, evaluator: Evaluator, z_mode: str | None) -> dict[str, Any]:
    """The evaluation protocol as recorded: where episodes play, how many, with which
    actions and z mode."""
    heldout = cfg.eval_protocol == "heldout"
    return {
        "protocol": cfg.eval_protocol,
        "layout_mode": cfg.layout_mode,
        "eval_layouts": cfg.eval_layouts if heldout else None,
        "eval_seed": cfg.eval_seed if heldout else None,
        "episodes_per_task": evaluator.episodes,
        "episodes_per_layout": 1 if heldout else None,
        "actions": "deterministic",
        "z_mode": z_mode,
        "train_layout_success": heldout and cfg.layout_mode == "fixed",
    }


def agents_for_mode(mode: str) -> list[str]:
    """Names of the registered agents that run in ``mode`` (lifelong or multitask)."""
    from legion.agents import METHODS

    return sorted(n for n, cls in METHODS.items() if mode in getattr(cls, "modes", ()))


def make_learner(cfg: TrainConfig, run_dir: str | Path, *, resume: bool = False) -> Learner:
    """The learner of the run's mode: :class:`Learner` (lifelong) or
    :class:`legion.train.multitask.MultitaskLearner`."""
    if cfg.mode == "multitask":
        from legion.train.multitask import MultitaskLearner

        return MultitaskLearner(cfg, run_dir, resume=resume)
    return Learner(cfg, run_dir, resume=resume)


def train(cfg: TrainConfig, out: str | Path) -> dict[str, Any]:
    """Train a new run into ``out``."""
    return make_learner(cfg, out).train()


def resume(out: str | Path, cfg: TrainConfig) -> dict[str, Any]:
    """Continue the run in ``out`` from its latest checkpoint."""
    return make_learner(cfg, out, resume=True).train()
