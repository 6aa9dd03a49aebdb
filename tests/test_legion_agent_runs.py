"""LEGION on real Meta-World at smoke size: the knowledge space separates the tasks, the run
folder holds the knowledge record, a revisit loop adds no component, every ablation switch
runs, and a run killed with SIGKILL resumes bit for bit."""

import json
import subprocess
import sys

import numpy as np
import pytest

from legion.knowledge import DPMM
from legion.train.config import resolve_config
from legion.train.lifelong import Learner
from runtools import kill_after_checkpoint, legion, read_csv, slow_but

QUIET = ["threads=1", "progress=false", "tensorboard=false"]

#: Tiny runs: two tasks of 400 steps, a fit after 200 steps of each task.
TINY = QUIET + [
    "steps_per_task=400",
    "warmup_steps=100",
    "eval_every=400",
    "eval_layouts=1",
    "checkpoint_every=0",
    "log_every=100",
    "sac.hidden=32",
    "sac.batch_size=32",
    "legion.encoder_hidden=32",
    "legion.decoder_hidden=32",
    "legion.first_fit_step=200",
    "legion.refit_every=200",
    "legion.refit_samples=300",
]


def refit(run, step):
    return json.loads((run / "knowledge" / f"refit-{step:09d}.json").read_text())


@pytest.fixture(scope="module")
def loop_run(tmp_path_factory):
    """The smoke stream (reach, drawer-close; 1,500 steps each) looped twice."""
    out = tmp_path_factory.mktemp("legion") / "loop"
    cfg = resolve_config("smoke", QUIET + ["agent=legion", "loops=2", "eval_every=1500"])
    learner = Learner(cfg, out)
    summary = learner.train()
    return out, learner, summary


def test_knowledge_space_separates_the_two_tasks(loop_run):
    out, learner, _ = loop_run
    for step in (3000, 6000):  # end of loop 1, end of loop 2
        rec = refit(out, step)
        assert set(rec["tasks"]) == {"reach", "drawer-close"}
        for task, t in rec["tasks"].items():
            assert t["purity"] >= 0.9, (step, task, t)
        assert rec["purity"] >= 0.9
        assert rec["distinct_components"], rec["tasks"]
        # the components each task dominates are disjoint
        reach, drawer = (set(rec["tasks"][t]["components"]) for t in ("reach", "drawer-close"))
        assert reach and drawer and not reach & drawer


def test_run_folder_holds_the_knowledge_record(loop_run):
    out, learner, _ = loop_run
    folder = out / "knowledge"
    refits = sorted(folder.glob("refit-*.json"))
    # a fit at steps 500, 1000, 1500 of each of the four visits
    steps = [int(p.stem.split("-")[1]) for p in refits]
    assert steps == [v * 1500 + s for v in range(4) for s in (500, 1000, 1500)]
    history = read_csv(folder / "history.csv")
    assert [int(r[0]) for r in history[1:]] == steps
    rec = refit(out, 6000)
    assert rec["format"] == "legion.knowledge-record/1"
    assert rec["n_components"] == len(rec["components"]) >= 2
    assert sum(c["weight"] for c in rec["components"]) == pytest.approx(1.0)
    assert rec["off"] == [] and rec["parts"]["knowledge_space"]
    with np.load(folder / rec["files"]["latents"], allow_pickle=False) as lat:
        z, task, comp = lat["z"], lat["task"], lat["component"]
        assert z.shape == (len(task), 10) and z.dtype == np.float32
        assert list(lat["tasks"]) == ["reach", "drawer-close"]
        assert set(np.unique(task)) == {0, 1}
        assert np.bincount(task).max() <= 150  # one trajectory's worth per task (Fig. 3)
    model = DPMM.load(folder / rec["files"]["model"])
    np.testing.assert_array_equal(model.predict(z.astype(np.float64)), comp)
    assert model.n_components == rec["n_components"]
    # the model in the record is the one the agent ended with
    np.testing.assert_array_equal(model.means_, learner.method.dpmm.means_)


def test_revisit_loop_reuses_the_tasks_components(loop_run):
    out, learner, _ = loop_run
    loops = json.loads((out / "knowledge" / "loops.json").read_text())["loops"]
    assert [entry["loop"] for entry in loops] == [0, 1]
    first, second = loops
    assert second["n_components"] <= first["n_components"], loops
    # the first refit of each revisit measures how many of the task's new latents the
    # knowledge space of loop 1 assigns to the components that task held
    for step, task in ((3500, "reach"), (5000, "drawer-close")):
        recall = refit(out, step)["recall_before_refit"]
        assert set(recall) == {"reach", "drawer-close"} and 0.0 <= recall[task] <= 1.0
    log = (out / "log.txt").read_text()
    assert "knowledge space after loop 2: K = " in log


def test_z_modes_are_compared_at_every_task_end(loop_run):
    out, _, _ = loop_run
    rows = read_csv(out / "z_modes.csv")
    assert rows[0] == [
        "step",
        "loop",
        "position",
        "trained_task",
        "z_mode",
        "eval_task",
        "success",
    ]
    by_step = {}
    for r in rows[1:]:
        by_step.setdefault(int(r[0]), set()).add(r[4])
    assert sorted(by_step) == [1500, 3000, 4500, 6000]
    assert all(modes == {"sample", "mean", "recall"} for modes in by_step.values())
    summary = json.loads((out / "z_modes.json").read_text())
    assert summary["best"] in ("sample", "mean", "recall")
    assert set(summary["modes"]) == {"sample", "mean", "recall"}


def test_upstream_losses_are_logged_and_fall(loop_run):
    out, _, _ = loop_run
    rows = read_csv(out / "upstream.csv")
    assert rows[0] == ["step", "task", "loss", "dyn", "embed", "kl", "z_std", "mu_norm", "updates"]
    values = np.array([[float(v) for v in r[2:8]] for r in rows[1:]])
    assert np.isfinite(values).all()
    first_task = [i for i, r in enumerate(rows[1:]) if r[1] == "reach" and int(r[0]) <= 1500]
    assert values[first_task[-1], 0] < 0.1 * values[first_task[0], 0]


def test_method_and_parts_are_recorded(loop_run):
    out, _, _ = loop_run
    method = json.loads((out / "config.json").read_text())["method"]
    assert method["name"] == "legion" and method["off"] == []
    assert method["detach_z"] is True and method["z_dim"] == 10


def test_knowledge_show_prints_the_latest_refit(loop_run):
    out, _, _ = loop_run
    cmd = [sys.executable, "-m", "legion.cli", "knowledge", "show", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, check=True)
    text = p.stdout
    assert "components after refit 12 at step 6,000" in text
    assert "reach" in text and "drawer-close" in text
    assert "after loop 1 (step 3,000): K = " in text and "after loop 2" in text
    p = subprocess.run(cmd + ["--format", "json"], capture_output=True, text=True, check=True)
    rec = json.loads(p.stdout)
    assert rec["step"] == 6000 and all("born" in c for c in rec["components"])


def test_knowledge_show_on_a_run_without_record(tmp_path):
    cmd = [sys.executable, "-m", "legion.cli", "knowledge", "show", str(tmp_path)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 2 and "has no knowledge record" in p.stderr


# ---------------------------------------------------------------------------- ablations

ABLATIONS = {
    "knowledge_space=false": ["knowledge_space"],
    "language=false": ["side_input", "language_decoder"],
    "observation=false": ["observation_input"],
    "language_decoder=false": ["language_decoder"],
    "dynamics_decoder=false": ["dynamics_decoder"],
    "assignment=hard": ["soft_assignment"],
    "task_input=onehot": ["language_embedding"],
}


@pytest.mark.parametrize("switch", slow_but(list(ABLATIONS), "knowledge_space=false"))
def test_every_ablation_runs_and_records_what_was_off(tmp_path, switch):
    out = tmp_path / "run"
    cfg = resolve_config("smoke", TINY + [f"legion.{switch}"])
    summary = Learner(cfg, out).train()
    assert summary["global_step"] == 800
    assert (out / "summary.json").is_file() and (out / "upstream.csv").is_file()
    method = json.loads((out / "config.json").read_text())["method"]
    assert method["off"] == ABLATIONS[switch]
    refits = sorted((out / "knowledge").glob("refit-*.json"))
    if switch == "knowledge_space=false":
        assert refits == []
        modes = {r[4] for r in read_csv(out / "z_modes.csv")[1:]}
        assert modes == {"sample", "mean"}  # no component to recall
    else:
        assert len(refits) == 4
        assert json.loads(refits[-1].read_text())["off"] == ABLATIONS[switch]


def test_options_run_together(tmp_path):
    """SAC gradients into the encoder, one memo batch per refit, running statistics, an own
    upstream batch, mean z in training and recall in evaluation."""
    out = tmp_path / "run"
    options = [
        "legion.detach_z=false",
        "legion.memo=refit",
        "legion.obs_norm=running",
        "legion.upstream_batch_size=48",
        "legion.z_mode=mean",
        "legion.eval_z_mode=recall",
    ]
    learner = Learner(resolve_config("smoke", TINY + options), out)
    learner.train()
    assert learner.method.dpmm.batches == ["buffer"]
    assert float(learner.method.model.norm.count) > 0
    method = json.loads((out / "config.json").read_text())["method"]
    assert method["detach_z"] is False and method["eval_z_mode"] == "recall"


# ---------------------------------------------------------------------------- resume

RESUME_RUN = QUIET + [
    "steps_per_task=600",
    "warmup_steps=150",
    "eval_every=300",
    "eval_layouts=1",
    "checkpoint_every=300",
    "log_every=150",
    "sac.hidden=32",
    "sac.batch_size=32",
    "legion.encoder_hidden=32",
    "legion.decoder_hidden=32",
    "legion.first_fit_step=250",
    "legion.refit_every=200",
]


def train_args(out):
    return ["train", "--preset", "smoke", "--agent", "legion", "--out", str(out), *RESUME_RUN]


def run_files(run):
    """Everything a run wrote that must not depend on an interruption."""
    files = {
        name: read_csv(run / name)
        for name in ("eval.csv", "episodes.csv", "upstream.csv", "z_modes.csv")
    }
    files["train.csv"] = [r[:-1] for r in read_csv(run / "train.csv")]  # minus steps/s
    files["history"] = read_csv(run / "knowledge" / "history.csv")
    for path in sorted((run / "knowledge").glob("refit-*.json")):
        rec = json.loads(path.read_text())
        rec.pop("seconds")
        files[path.name] = rec
    for path in sorted((run / "knowledge").glob("latents-*.npz")):
        with np.load(path, allow_pickle=False) as d:
            files[path.name] = {k: d[k].tolist() for k in d.files}
    files["loops"] = json.loads((run / "knowledge" / "loops.json").read_text())
    return files


# the loop's SIGKILL resume stays in test_train; LEGION's in the recipe and cloning tests
@pytest.mark.slow
def test_resume_after_sigkill_continues_bit_for_bit(tmp_path):
    ref = tmp_path / "ref"
    legion(*train_args(ref))
    out = tmp_path / "run"
    # past the first task's refits and into the second task
    kill_after_checkpoint(train_args(out), out, "step-000000000600")
    assert not (out / "summary.json").exists()
    legion("train", "--resume", str(out))
    mine, theirs = run_files(out), run_files(ref)
    assert mine.keys() == theirs.keys()
    for name in theirs:
        assert mine[name] == theirs[name], name
    log = (out / "log.txt").read_text()
    assert "resumed from step-" in log
