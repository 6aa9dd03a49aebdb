"""Where a sweep's trials run: a local process pool, Ray, or Slurm through submitit.

All three take the same trials and the same rules (:mod:`legion.sweep.trials`: skip what is
finished, resume what has a checkpoint), so a sweep moves between a laptop and a cluster
without change:

* :class:`LocalBackend` — ``jobs`` trials at a time on this machine (the fallback);
* :class:`RayBackend` — each trial a Ray task reserving ``threads`` CPUs (and ``gpus``), on a
  local Ray instance started on loopback and sized to the machine, or on an existing cluster
  (``address``); a trial whose worker dies, or that fails, is retried (``retries``) and so
  resumes from its checkpoint;
* :class:`SlurmBackend` — a Slurm job array through submitit; each job gets a signal before
  its time limit or preemption (``signal_delay_s``), passes SIGTERM to its trial, which writes
  a checkpoint at the end of its episode, and is requeued to resume from it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol

from legion.errors import LegionError
from legion.sweep.spec import SweepSpec, Trial
from legion.sweep.trials import finished, run_trial, start_trial, write_exit

#: ``on_event(trial, event, detail)``: event is "start", "done" or "failed"; backends also
#: call ``on_event(None, "tick", "")`` every few seconds while trials run (the live table).
Events = Callable[[Trial | None, str, str], None]


class Backend(Protocol):
    name: str

    def check(self, spec: SweepSpec) -> None:
        """Raise :class:`LegionError` if one trial's resources cannot be met where the trials
        run (called before the sweep folder is touched)."""
        ...

    def run(self, spec: SweepSpec, trials: list[Trial], on_event: Events) -> dict[str, int]:
        """Run every trial; returns each trial's last exit status by name."""
        ...


def machine_cores() -> int:
    """The cores this process may use."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return cores or 1


def _cuda_devices() -> int:
    """The CUDA devices this process sees (imports torch: called only when a spec asks for
    GPUs)."""
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def check_fits(spec: SweepSpec, cores: int, gpus: int | None, where: str) -> None:
    """One trial's ``resources`` against the largest place a trial can run (``gpus=None``:
    not known there)."""
    if spec.threads > cores:
        raise LegionError(
            f"resources.threads={spec.threads}: a trial needs more CPUs than {where} has "
            f"({cores}); lower resources.threads"
        )
    if spec.gpus > 0 and gpus is not None and spec.gpus > gpus:
        raise LegionError(
            f"resources.gpus={spec.gpus:g}: a trial needs more GPUs than {where} has ({gpus}); "
            "set resources.gpus to 0 for CPU trials"
        )


def check_this_machine(spec: SweepSpec) -> None:
    check_fits(spec, machine_cores(), _cuda_devices() if spec.gpus > 0 else 0, "this machine")


class LocalBackend:
    """``jobs`` trial processes at a time (default: cores // threads)."""

    name = "local"

    def __init__(self, jobs: int | None = None, poll_s: float = 1.0) -> None:
        self.jobs, self.poll_s = jobs, poll_s

    def check(self, spec: SweepSpec) -> None:
        check_this_machine(spec)

    def run(self, spec: SweepSpec, trials: list[Trial], on_event: Events) -> dict[str, int]:
        jobs = self.jobs or max(1, (os.cpu_count() or 1) // spec.threads)
        pending = [t for t in trials if not finished(t)]
        running: dict[str, tuple[Trial, subprocess.Popen]] = {}
        codes: dict[str, int] = {}
        try:
            while pending or running:
                while pending and len(running) < jobs:
                    trial = pending.pop(0)
                    running[trial.name] = (trial, start_trial(spec, trial))
                    on_event(trial, "start", "")
                time.sleep(self.poll_s)
                on_event(None, "tick", "")
                for name, (trial, proc) in list(running.items()):
                    code = proc.poll()
                    if code is None:
                        continue
                    del running[name]
                    codes[name] = code
                    write_exit(trial, code)
                    on_event(trial, "done" if code == 0 else "failed", f"exit {code}")
        finally:
            for _, proc in running.values():  # stopped: each trial checkpoints and stops
                proc.send_signal(signal.SIGTERM)
            for _, proc in running.values():
                proc.wait()
        return codes


class TrialFailed(RuntimeError):
    pass


def _ray_trial(spec: SweepSpec, trial: Trial) -> int:
    code = run_trial(spec, trial)
    if code != 0:
        raise TrialFailed(f"{trial.name}: exit {code}")  # Ray retries, resuming it
    return code


class RayBackend:
    """Trials as Ray tasks; ``address=None`` starts a local instance on 127.0.0.1."""

    name = "ray"

    def __init__(self, address: str | None = None, retries: int = 2) -> None:
        self.address, self.retries = address, retries

    def connect(self) -> None:
        """Join the cluster at :attr:`address`, or start a local instance on 127.0.0.1 sized
        to this machine. Ray starts its workers at niceness 15 by default, so that a trial
        beside any other work on the machine would get only a small share of a core; the
        local instance runs them at 0, like the local backend's trials. A cluster's own
        ``ray start`` takes ``RAY_worker_niceness=0`` in its environment for the same
        (docs/sweeps.md)."""
        import ray

        if self.address is None:
            ray.init(
                address="local",
                num_cpus=os.cpu_count(),
                include_dashboard=False,
                log_to_driver=False,
                _node_ip_address="127.0.0.1",
                _system_config={"worker_niceness": 0},
            )
        else:
            ray.init(address=self.address, log_to_driver=False)

    def check(self, spec: SweepSpec) -> None:
        """A local instance is this machine; on a cluster, a trial must fit on one node."""
        if self.address is None:
            check_this_machine(spec)
            return
        import ray

        started = not ray.is_initialized()
        if started:
            self.connect()
        try:
            nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
        finally:
            if started:
                ray.shutdown()
        cores = int(max((n.get("CPU", 0) for n in nodes), default=0))
        gpus = int(max((n.get("GPU", 0) for n in nodes), default=0))
        check_fits(spec, cores, gpus, f"any node of the Ray cluster at {self.address}")

    def run(self, spec: SweepSpec, trials: list[Trial], on_event: Events) -> dict[str, int]:
        try:
            import ray
        except ImportError:
            raise LegionError("the ray backend needs ray (pip install ray==2.61.0)") from None
        started = not ray.is_initialized()
        if started:
            self.connect()
        try:
            task = ray.remote(_ray_trial).options(
                num_cpus=spec.threads,
                num_gpus=spec.gpus,
                max_retries=self.retries,
                retry_exceptions=True,
            )
            refs: dict[Any, Trial] = {}
            codes: dict[str, int] = {}
            for trial in trials:
                if finished(trial):
                    continue
                refs[task.remote(spec, trial)] = trial
                on_event(trial, "start", "")
            waiting = list(refs)
            while waiting:
                done, waiting = ray.wait(waiting, num_returns=1, timeout=5.0)
                on_event(None, "tick", "")
                if not done:
                    continue
                trial = refs[done[0]]
                try:
                    codes[trial.name] = ray.get(done[0])
                    on_event(trial, "done", "exit 0")
                except Exception as err:  # retries exhausted
                    codes[trial.name] = 1
                    on_event(trial, "failed", str(err).splitlines()[-1][:200])
            return codes
        finally:
            if started:
                ray.shutdown()


class TrialJob:
    """A trial as a submitit job that survives preemption: on the signal submitit gets
    before a time limit or preemption, :meth:`checkpoint` passes SIGTERM to the trial (it
    writes a checkpoint at the end of its episode and exits) and requeues the job, which then
    resumes the trial."""

    def __init__(self, spec: SweepSpec) -> None:
        self.spec = spec
        self._proc: subprocess.Popen | None = None

    def __call__(self, trial: Trial) -> int:
        if finished(trial):
            return 0
        self._proc = start_trial(self.spec, trial)
        code = self._proc.wait()
        self._proc = None
        write_exit(trial, code)
        if code != 0:
            raise TrialFailed(f"{trial.name}: exit {code}")
        return code

    def checkpoint(self, trial: Trial) -> Any:
        import submitit

        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait()
        return submitit.helpers.DelayedSubmission(TrialJob(self.spec), trial)

    def __getstate__(self) -> dict[str, Any]:
        return {"spec": self.spec, "_proc": None}


class SlurmBackend:
    """A submitit job array (``cluster=None``: Slurm where ``sbatch`` exists; ``"local"``:
    submitit's local executor, same code path on one machine)."""

    name = "slurm"

    def __init__(
        self,
        folder: Path,
        *,
        cluster: str | None = None,
        timeout_min: int = 24 * 60,
        partition: str | None = None,
        parallelism: int = 64,
        signal_delay_s: int = 120,
        poll_s: float = 5.0,
    ) -> None:
        self.folder, self.cluster = Path(folder), cluster
        self.timeout_min, self.partition = timeout_min, partition
        self.parallelism, self.signal_delay_s, self.poll_s = parallelism, signal_delay_s, poll_s

    def check(self, spec: SweepSpec) -> None:
        """submitit's local executor is this machine; on Slurm, a trial must fit on one node
        (``sinfo``'s CPUs per node; GPUs are left to Slurm's own check)."""
        import shutil

        if self.cluster == "local" or shutil.which("sbatch") is None:
            check_this_machine(spec)
            return
        probe = subprocess.run(["sinfo", "-h", "-o", "%c"], capture_output=True, text=True)
        counts = [int(c.rstrip("+")) for c in probe.stdout.split() if c.rstrip("+").isdigit()]
        if probe.returncode == 0 and counts:
            check_fits(spec, max(counts), None, "any node of the Slurm cluster")

    def run(self, spec: SweepSpec, trials: list[Trial], on_event: Events) -> dict[str, int]:
        try:
            import submitit
        except ImportError:
            raise LegionError("the slurm backend needs submitit (pip install submitit)") from None
        todo = [t for t in trials if not finished(t)]
        if not todo:
            return {}
        executor = submitit.AutoExecutor(folder=self.folder, cluster=self.cluster)
        params: dict[str, Any] = dict(
            timeout_min=self.timeout_min,
            cpus_per_task=spec.threads,
            name=f"legion-{spec.name}",
        )
        if executor.cluster == "slurm":
            params.update(
                slurm_array_parallelism=self.parallelism,
                slurm_signal_delay_s=self.signal_delay_s,
                gpus_per_node=int(spec.gpus) if spec.gpus >= 1 else 0,
            )
            if self.partition:
                params["slurm_partition"] = self.partition
        executor.update_parameters(**params)
        jobs = executor.map_array(TrialJob(spec), todo)
        for trial, job in zip(todo, jobs):
            on_event(trial, "start", f"job {job.job_id}")
        codes: dict[str, int] = {}
        for trial, job in zip(todo, jobs):
            while not job.done():
                time.sleep(self.poll_s)
                on_event(None, "tick", "")
            try:
                codes[trial.name] = job.result()
                on_event(trial, "done", "exit 0")
            except Exception as err:
                codes[trial.name] = 1
                on_event(trial, "failed", str(err).splitlines()[-1][:200])
        return codes


BACKENDS = ("local", "ray", "slurm")
