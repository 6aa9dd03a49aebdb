"""Sweeps: the grid, skip and resume rules, and real engines — a local pool, Ray (a local
instance, retries that resume a crashed trial) and submitit (its local executor; the
preemption path that checkpoints a trial and requeues it)."""

import contextlib
import json
import signal
import threading
import time
from pathlib import Path

import pytest
import yaml

from legion.cli import main
from legion.errors import LegionError
from legion.sweep.backends import LocalBackend, RayBackend, SlurmBackend, TrialJob
from legion.sweep.run import load_index, run_sweep, sweep_status
from legion.sweep.spec import load_spec, parse_only, parse_spec, select
from legion.sweep.trials import trial_status
from runtools import assert_same_curves

SMALL = [
    "stream=reach",
    "steps_per_task=200",
    "warmup_steps=100",
    "episode_steps=50",
    "eval_every=200",
    "eval_layouts=1",
    "checkpoint_every=50",
    "log_every=50",
    "tensorboard=false",
    "sac.hidden=16",
    "sac.batch_size=16",
]


def spec_of(grid, **extra):
    return parse_spec({"name": "t", "preset": "smoke", "grid": grid, "overrides": SMALL, **extra})


def quiet(*_):
    pass


def test_the_grid_is_every_combination_named_by_its_cell(tmp_path):
    spec = spec_of({"agent": ["finetune", "legion"], "seed": [0, 1], "sac.lr": [3e-4]})
    names = [t.name for t in spec.trials(tmp_path)]
    assert names == [
        "agent-finetune_seed-0_sac.lr-0.0003",
        "agent-finetune_seed-1_sac.lr-0.0003",
        "agent-legion_seed-0_sac.lr-0.0003",
        "agent-legion_seed-1_sac.lr-0.0003",
    ]
    t = spec.trials(tmp_path)[2]
    assert t.overrides() == ["agent=legion", "seed=0", "sac.lr=0.0003"]
    assert t.out == tmp_path / "trials" / t.name


@pytest.mark.parametrize(
    "data, message",
    [
        ({"grid": {"agent": ["nope"]}}, "cell agent-nope: unknown agent 'nope'"),
        ({"grid": {"seed": []}}, "grid key 'seed' has no values"),
        ({"grids": {}}, "unknown keys"),
        ({"overrides": ["seed"]}, "key=value"),
        ({"resources": {"threads": 0}}, "resources.threads"),
    ],
)
def test_bad_specs_name_the_problem(data, message):
    with pytest.raises(LegionError, match=message):
        parse_spec({"preset": "smoke", **data}, "spec.yaml")


def test_resources_above_the_machine_fail_before_the_folder_is_touched(tmp_path):
    from legion.sweep.backends import machine_cores

    cores = machine_cores()
    too_many = spec_of({"seed": [0]}, resources={"threads": cores + 1})
    for backend in (LocalBackend(), RayBackend(), SlurmBackend(tmp_path / "s", cluster="local")):
        with pytest.raises(LegionError, match=rf"resources.threads={cores + 1}: .*\({cores}\)"):
            run_sweep(too_many, tmp_path / "sweep", backend, log=quiet)
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(LegionError, match="resources.gpus=1: .*this machine has \\(0\\)"):
            run_sweep(
                spec_of({"seed": [0]}, resources={"gpus": 1}), tmp_path / "sweep", LocalBackend()
            )
    assert not (tmp_path / "sweep").exists()
    LocalBackend().check(spec_of({"seed": [0]}, resources={"threads": cores}))  # fits


def test_a_spec_file_and_its_errors(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"preset": "smoke", "grid": {"seed": [0, 1]}}))
    assert load_spec(path).name == "s"
    with pytest.raises(LegionError, match="not found"):
        load_spec(tmp_path / "missing.yaml")


def test_named_grid_values_name_the_trials_and_pass_the_values(tmp_path):
    long = "reach,drawer-close,door-close"
    spec = spec_of({"stream": {"three": long, "one": "reach"}, "seed": [0]})
    trials = spec.trials(tmp_path)
    assert [t.name for t in trials] == ["stream-three_seed-0", "stream-one_seed-0"]
    assert trials[0].overrides() == [f"stream={long}", "seed=0"]
    assert select(trials, parse_only(["stream=three"])) == trials[:1]
    assert select(trials, {"stream": {long}}) == trials[:1]  # by value too
    again = parse_spec(yaml.safe_load(yaml.safe_dump(spec.to_dict(), sort_keys=False)))
    assert again.to_dict() == spec.to_dict() and again.trials(tmp_path) == trials


def test_only_selects_trials_by_their_settings_and_names_what_does_not_exist(tmp_path):
    spec = spec_of({"agent": ["finetune", "legion"], "seed": [0, 1, 2]})
    trials = spec.trials(tmp_path)
    only = parse_only(["agent=legion", "seed=0,2", "seed=1"])
    assert only == {"agent": {"legion"}, "seed": {"0", "1", "2"}}
    assert [t.name for t in select(trials, parse_only(["agent=legion", "seed=0,2"]))] == [
        "agent-legion_seed-0",
        "agent-legion_seed-2",
    ]
    assert select(trials, {}) == trials
    with pytest.raises(LegionError, match="not a setting of this sweep; settings: "):
        select(trials, parse_only(["agnt=legion"]))
    with pytest.raises(LegionError, match="seed=7: no trial has it; seed takes 0, 1, 2"):
        select(trials, parse_only(["seed=7"]))
    with pytest.raises(LegionError, match="expected KEY=VALUE"):
        parse_only(["seed"])


def test_a_sweep_run_in_parts_fills_one_folder_and_gathers_every_finished_trial(tmp_path):
    observed = [*SMALL, "diagnostics=true", "diagnostic_episodes=1", "diagnostic_states=8"]
    grid = {"agent": ["finetune"], "seed": [0, 1]}
    spec = parse_spec({"name": "t", "preset": "smoke", "grid": grid, "overrides": observed})
    root = tmp_path / "sweep"
    first = run_sweep(spec, root, LocalBackend(jobs=1, poll_s=0.2), log=quiet, only={"seed": {"1"}})
    assert list(first["codes"]) == ["agent-finetune_seed-1"]
    index = load_index(root)
    states = {e["trial"]: e["state"] for e in index["trials"]}
    assert states == {"agent-finetune_seed-0": "pending", "agent-finetune_seed-1": "done"}
    # the run's diagnostics are gathered beside its summary
    records = index["trials"][1]["records"]
    assert records == {"diagnostics": "agent-finetune_seed-1.diagnostics.csv"}
    gathered = (root / "results" / records["diagnostics"]).read_text()
    assert gathered == (root / "trials" / "agent-finetune_seed-1" / "diagnostics.csv").read_text()
    rest = run_sweep(spec, root, LocalBackend(jobs=1, poll_s=0.2), log=quiet)
    assert list(rest["codes"]) == ["agent-finetune_seed-0"]  # the finished one is skipped
    assert [e["state"] for e in load_index(root)["trials"]] == ["done", "done"]


@pytest.mark.slow
def test_local_sweep_skips_what_is_done_and_resumes_what_crashed(tmp_path, monkeypatch):
    spec = spec_of({"agent": ["finetune"], "seed": [0, 1]})
    reference = tmp_path / "reference"
    run_sweep(spec, reference, LocalBackend(jobs=2, poll_s=0.2), log=quiet)
    root = tmp_path / "sweep"
    # the first attempt of every trial dies while writing its 4th checkpoint (step 200)
    monkeypatch.setenv("LEGION_CRASH_IN_CHECKPOINT", "4")
    out = run_sweep(spec, root, LocalBackend(jobs=2, poll_s=0.2), log=quiet)
    assert set(out["codes"].values()) == {-9}
    states = [trial_status(t).state for t in spec.trials(root)]
    assert states == ["failed", "failed"]
    monkeypatch.delenv("LEGION_CRASH_IN_CHECKPOINT")
    events = []
    run_sweep(spec, root, LocalBackend(jobs=2, poll_s=0.2), log=events.append)
    assert all(trial_status(t).state == "done" for t in spec.trials(root))
    for trial in spec.trials(root):
        assert_same_curves(trial.out, reference / "trials" / trial.name)
        assert "resumed from step-000000000150" in (trial.out / "log.txt").read_text()
    index = load_index(root)
    assert [e["state"] for e in index["trials"]] == ["done", "done"]
    assert all((root / "results" / e["summary"]).is_file() for e in index["trials"])
    again = []
    run_sweep(spec, root, LocalBackend(jobs=2, poll_s=0.2), log=again.append)
    assert not any(" start " in line for line in again), "finished trials are skipped"


@pytest.mark.slow  # the cluster test below runs a sweep on Ray in the default suite
def test_a_sweep_on_a_local_ray_instance_runs_and_gathers(tmp_path):
    spec = spec_of({"seed": [0, 1]})
    out = run_sweep(spec, tmp_path / "ray", RayBackend(retries=0), log=quiet)
    assert set(out["codes"].values()) == {0}
    index = load_index(tmp_path / "ray")
    assert [e["state"] for e in index["trials"]] == ["done", "done"]


def _pid_running(trial_out) -> int | None:
    """The pid of the ``legion train`` process of the trial writing to ``trial_out``."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"train" in argv and str(trial_out).encode() in argv:
            return int(proc.name)
    return None


def _parent_of(pid: int) -> int:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return int(stat.rsplit(")", 1)[1].split()[1])


@pytest.fixture
def ray_cluster():
    """A Ray cluster started as a user starts one (``ray start --head`` on 127.0.0.1), and
    stopped at the end; yields its address."""
    import os
    import shutil
    import socket
    import subprocess
    import sys

    ray_cli = shutil.which("ray", path=str(Path(sys.executable).parent)) or shutil.which("ray")
    if ray_cli is None:
        pytest.skip("no `ray` command (pip install ray)")
    env = {**os.environ, "RAY_worker_niceness": "0"}
    for _attempt in range(3):  # a loaded machine can be slow to free the last instance's ports
        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        start = [ray_cli, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}"]
        start += ["--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats"]
        done = subprocess.run(start, env=env, capture_output=True, text=True, timeout=180)
        if done.returncode == 0:
            break
        subprocess.run([ray_cli, "stop"], capture_output=True, timeout=120)
        time.sleep(5)
    else:
        pytest.fail(f"`{' '.join(start)}` failed 3 times; last output:\n{done.stdout}{done.stderr}")
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)


def test_a_ray_cluster_sweep_survives_a_killed_worker_and_is_not_rerun(tmp_path, ray_cluster):
    """2 agents x 2 seeds on a cluster of `ray start`: the Ray worker running one trial is
    SIGKILLed mid-run (after its first checkpoint); Ray retries the task, the trial resumes
    from its checkpoint and ends with the curves of an uninterrupted run; a second run of the
    finished sweep starts nothing."""
    import os

    longer = [*SMALL, "steps_per_task=600", "checkpoint_every=200", "eval_every=300"]
    spec = parse_spec(
        {
            "name": "t",
            "preset": "smoke",
            "grid": {"agent": ["finetune", "legion"], "seed": [0, 1]},
            "overrides": longer,
            "resources": {"threads": 1},
        }
    )
    (victim,) = [t for t in spec.trials(tmp_path / "ray") if t.name == "agent-finetune_seed-0"]
    reference = tmp_path / "reference"
    alone = parse_only(["agent=finetune", "seed=0"])
    run_sweep(spec, reference, LocalBackend(jobs=1, poll_s=0.2), log=quiet, only=alone)
    outcome, errors = {}, []

    def sweep():
        try:
            backend = RayBackend(address=ray_cluster, retries=3)
            outcome.update(run_sweep(spec, tmp_path / "ray", backend, log=quiet))
        except Exception as err:  # surfaced below
            errors.append(err)

    worker = threading.Thread(target=sweep)
    worker.start()
    latest = victim.out / "checkpoints" / "LATEST"
    deadline = time.monotonic() + 300
    while not latest.is_file() and worker.is_alive() and time.monotonic() < deadline:
        time.sleep(0.02)
    pid = _pid_running(victim.out)
    assert pid is not None and not (victim.out / "summary.json").exists(), "caught mid-run"
    os.kill(pid, signal.SIGSTOP)  # it cannot finish before its worker is killed
    os.kill(_parent_of(pid), signal.SIGKILL)  # the Ray worker; the trial dies with it
    worker.join(600)
    assert not worker.is_alive() and not errors, errors
    assert set(outcome["codes"].values()) == {0} and len(outcome["codes"]) == 4
    assert [e["state"] for e in load_index(tmp_path / "ray")["trials"]] == ["done"] * 4
    assert "resumed from step-" in (victim.out / "log.txt").read_text()
    assert_same_curves(victim.out, reference / "trials" / victim.name)
    again = run_sweep(spec, tmp_path / "ray", RayBackend(address=ray_cluster), log=quiet)
    assert again["codes"] == {}, "a finished sweep starts nothing"
    wide = spec_of({"seed": [0]}, resources={"threads": 3})  # the cluster's node has 2 CPUs
    with pytest.raises(LegionError, match="any node of the Ray cluster at 127.0.0.1"):
        RayBackend(address=ray_cluster).check(wide)


def test_a_local_ray_instance_runs_its_trials_at_normal_priority():
    """Ray's default worker niceness (15) would starve a trial beside other work."""
    import os

    import ray

    backend = RayBackend()
    backend.connect()
    try:
        niceness = ray.get(ray.remote(lambda: os.nice(0)).remote())
    finally:
        ray.shutdown()
    assert niceness == os.nice(0)


@pytest.mark.slow
def test_ray_retries_resume_a_trial_that_keeps_crashing(tmp_path, monkeypatch):
    """Each attempt dies at its own 2nd checkpoint; every retry resumes from the last one,
    so the trial advances 50 steps per attempt and ends with the uninterrupted curves."""
    spec = spec_of({"agent": ["finetune"], "seed": [0]}, resources={"threads": 1})
    reference = tmp_path / "reference"
    run_sweep(spec, reference, LocalBackend(jobs=1, poll_s=0.2), log=quiet)
    monkeypatch.setenv("LEGION_CRASH_IN_CHECKPOINT", "2")
    root = tmp_path / "ray"
    lines = []
    out = run_sweep(spec, root, RayBackend(retries=8), log=lines.append)
    (trial,) = spec.trials(root)
    assert out["codes"] == {trial.name: 0}
    assert trial_status(trial).state == "done"
    assert_same_curves(trial.out, reference / "trials" / trial.name)
    attempts = (trial.out.parent / f"{trial.name}.log").read_text().count("resumed from")
    assert attempts >= 3


def slurm_missing() -> str | None:
    """Why there is no Slurm cluster to submit to here (None: `sinfo` answers)."""
    import shutil
    import subprocess

    if shutil.which("sbatch") is None or shutil.which("sinfo") is None:
        return "no Slurm here (apt-get install slurm-wlm; .ci/slurm-up starts a one-node cluster)"
    probe = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    if probe.returncode != 0 or not {"idle", "mixed"} & set(probe.stdout.split()):
        why = probe.stderr.strip()[:200] or f"node states: {probe.stdout.split()}"
        return f"no idle Slurm node ({why}); run .ci/slurm-up as root"
    return None


@contextlib.contextmanager
def deadline(seconds: int, what: str):
    """Fail (instead of waiting forever) when the block takes longer than ``seconds``: a job
    a broken cluster leaves pending would otherwise hold the suite until CI's own limit."""

    def expire(signum, frame):
        raise TimeoutError(f"{what} took over {seconds} s (squeue: jobs still pending?)")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


# in the default suite where a cluster answers (CI's .ci/run starts one with .ci/slurm-up):
# about 30 s for four Slurm jobs of a smoke sweep
@pytest.mark.skipif(slurm_missing() is not None, reason=str(slurm_missing()))
def test_a_sweep_on_a_real_slurm_cluster_runs_gathers_and_is_not_resubmitted(tmp_path):
    spec = spec_of({"agent": ["finetune", "legion"], "seed": [0, 1]})
    root = tmp_path / "slurm-sweep"
    backend = SlurmBackend(root / "slurm", timeout_min=10, poll_s=1.0)
    with deadline(600, "the Slurm sweep"):
        out = run_sweep(spec, root, backend, log=quiet)
    assert set(out["codes"].values()) == {0} and len(out["codes"]) == 4
    index = load_index(root)
    assert [e["state"] for e in index["trials"]] == ["done"] * 4
    assert all((root / "results" / e["summary"]).is_file() for e in index["trials"])
    assert list((root / "slurm").glob("*_log.out")), "submitit's job logs of the array"
    again = run_sweep(spec, root, SlurmBackend(root / "slurm", poll_s=1.0), log=quiet)
    assert again["codes"] == {}, "a finished sweep submits nothing"


@pytest.mark.slow  # about 30 s; a Ray sweep stays in the default suite
def test_submitit_runs_the_array_and_a_preempted_trial_resumes(tmp_path):
    spec = spec_of({"agent": ["finetune"], "seed": [0]})
    reference = tmp_path / "reference"
    run_sweep(spec, reference, SlurmBackend(reference / "slurm", cluster="local"), log=quiet)
    (ref_trial,) = spec.trials(reference)
    assert trial_status(ref_trial).state == "done"
    assert list((reference / "slurm").glob("*_log.out")), "submitit's own job logs"

    # preemption: the job's checkpoint() passes SIGTERM to the trial, which checkpoints
    root = tmp_path / "preempted"
    (trial,) = spec.trials(root)
    job = TrialJob(spec)
    errors = []
    worker = threading.Thread(target=lambda: _call(job, trial, errors))
    worker.start()
    latest = trial.out / "checkpoints" / "LATEST"
    deadline = time.time() + 120
    while not latest.exists() and time.time() < deadline:
        time.sleep(0.05)
    requeued = job.checkpoint(trial)
    worker.join(60)
    assert errors and "exit" in str(errors[0]), "the stopped attempt reports its signal exit"
    assert trial_status(trial).state == "resumable"
    assert requeued.function(*requeued.args) == 0  # the requeued job resumes it
    assert_same_curves(trial.out, ref_trial.out)


def _call(job, trial, errors):
    try:
        job(trial)
    except Exception as err:
        errors.append(err)


def test_cli_status_and_a_folder_of_another_spec(tmp_path, capsys):
    spec_file = tmp_path / "s.yaml"
    spec_file.write_text(
        yaml.safe_dump({"preset": "smoke", "grid": {"seed": [0]}, "overrides": SMALL})
    )
    root = tmp_path / "sweep"
    assert main(["sweep", str(spec_file), "--out", str(root), "--dry-run"]) == 0
    assert "legion train --preset smoke" in capsys.readouterr().out
    assert main(["sweep", str(spec_file), "--out", str(root), "--jobs", "1"]) == 0
    capsys.readouterr()
    assert main(["sweep", "status", str(root)]) == 0
    out = capsys.readouterr().out
    assert "seed-0" in out and "done" in out and "200/200" in out
    assert json.loads((root / "sweep.json").read_text())["backend"] == "local"
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"preset": "smoke", "grid": {"seed": [1]}, "overrides": SMALL}))
    assert main(["sweep", str(other), "--out", str(root)]) == 2
    assert "another spec" in capsys.readouterr().err
    assert "seed-0" in sweep_status(root)


def test_the_example_specs_load_and_every_cell_resolves():
    from pathlib import Path

    specs = sorted((Path(__file__).parent.parent / "examples" / "sweeps").glob("*.yaml"))
    assert specs
    for path in specs:
        spec = load_spec(path)
        assert spec.trials(Path("x"))


def test_the_live_table_shows_running_trials(tmp_path):
    spec = spec_of({"seed": [0]})
    lines = []
    run_sweep(spec, tmp_path / "s", LocalBackend(jobs=1, poll_s=0.2), lines.append, every_s=0.5)
    tables = [x for x in lines if x.startswith("trial ")]
    assert any("running" in t for t in tables), "a table while the trial ran"
    assert "done" in tables[-1]


def test_on_a_terminal_the_table_stays_below_the_events_and_is_redrawn_in_place():
    import io

    from legion.sweep.live import LiveLog

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    term = Terminal()
    live = LiveLog(term)
    live.table("trial  state\na      queued\n1 queued")
    live.line("start a")
    live.table("trial  state\na      running\n1 running")
    out = term.getvalue()
    up = "\x1b[3F\x1b[J"  # the three lines of the table, erased before each redraw
    assert out == (
        "trial  state\na      queued\n1 queued\n"
        + up
        + "start a\ntrial  state\na      queued\n1 queued\n"
        + up
        + "trial  state\na      running\n1 running\n"
    )
    pipe = io.StringIO()
    plain = LiveLog(pipe)
    plain.table("t")
    plain.line("e")
    plain.table("t2")
    assert pipe.getvalue() == "t\ne\nt2\n"  # no escape codes into a file


def test_gather_copies_each_record_a_finished_run_wrote_beside_its_summary(tmp_path):
    """CSV records and LEGION's knowledge record (knowledge/loops.json) are gathered as
    TRIAL.KIND.EXT and named in the index; an unfinished trial's are not."""
    from legion.sweep.run import gather

    spec = parse_spec({"name": "t", "preset": "smoke", "grid": {"seed": [0, 1]}})
    trials = spec.trials(tmp_path)
    done = trials[0].out
    (done / "knowledge").mkdir(parents=True)
    (done / "summary.json").write_text(json.dumps({"global_step": 3000}))
    (done / "probe.csv").write_text("step,success\n3000,1.0\n")
    (done / "knowledge" / "loops.json").write_text(json.dumps({"loops": [{"loop": 0}]}))
    (trials[1].out / "knowledge").mkdir(parents=True)
    (trials[1].out / "knowledge" / "loops.json").write_text("{}")  # not finished
    index = gather(spec, tmp_path, trials)
    first, second = index["trials"]
    assert first["records"] == {
        "probe": f"{first['trial']}.probe.csv",
        "knowledge": f"{first['trial']}.knowledge.json",
    }
    assert "records" not in second and second["summary"] is None
    copied = json.loads((tmp_path / "results" / first["records"]["knowledge"]).read_text())
    assert copied == {"loops": [{"loop": 0}]}


def test_a_grid_grown_by_seeds_or_variants_reopens_its_folder_and_keeps_its_trials(tmp_path):
    from legion.sweep.run import prepare

    root = tmp_path / "sweep"
    small = spec_of({"seed": [0, 1]})
    prepare(small, root, "local", log=quiet)
    (root / "trials" / "seed-0").mkdir(parents=True)
    lines = []
    grown = spec_of({"seed": [0, 1, 2, 3]})
    assert [t.name for t in prepare(grown, root, "local", log=lines.append)][-1] == "seed-3"
    assert lines == [
        f"{root / 'spec.yaml'}: the grid grows by 2 trial(s); its trials so far are kept"
    ]
    assert yaml.safe_load((root / "spec.yaml").read_text())["grid"]["seed"] == [0, 1, 2, 3]
    assert (root / "trials" / "seed-0").is_dir()
    with_variant = spec_of({"seed": [0]}, variants={"a": ["sac.lr=0.001"]})
    assert not with_variant.extends(grown)  # its cells are named and set otherwise
    for other in (
        spec_of({"seed": [1, 2]}),  # seed 0's folder would be left out
        parse_spec({"preset": "smoke", "grid": {"seed": [0, 1, 2, 3, 4]}, "overrides": []}),
    ):
        with pytest.raises(LegionError, match="another spec"):
            prepare(other, root, "local", log=quiet)
