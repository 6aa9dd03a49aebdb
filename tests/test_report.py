"""`legion report` on real smoke runs: files and sections, numbers from legion.metrics,
rendering in headless Chromium, the comparison of methods, seeds, committed summaries, bad
input."""

import copy
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from legion.errors import LegionError
from legion.metrics import (
    aggregate_seeds,
    average_success,
    forgetting,
    forward_transfer,
    mean_forgetting,
    mean_forward_transfer,
)
from legion.report import ReportOptions, build_report, load_run, make_report
from legion.report.knowledge import select_visits
from legion.report.reference import published_curve
from legion.report.render import render_markdown
from legion.report.runs import RunGroup
from runtools import LEGION, legion

ROOT = Path(__file__).resolve().parents[1]

#: The smoke preset, shortened: two tasks of 600 steps, refits at 300 and 600 steps of
#: each task (so the knowledge record covers both visits), evaluations at the task ends,
#: small networks, one thread, no TensorBoard.
SHORT = [
    "steps_per_task=600",
    "eval_every=600",
    "warmup_steps=150",
    "checkpoint_every=0",
    "tensorboard=false",
    "progress=false",
    "threads=1",
    "sac.hidden=32",
    "sac.batch_size=32",
    "legion.first_fit_step=300",
    "legion.refit_every=300",
    "legion.compare_z_modes=false",
]

SECTIONS = [
    "## Methods compared",
    "### Success matrix (Table 1)",
    "### Success curves",
    "### Average success",
    "### Data ratio (Fig. 4b)",
    "### Knowledge space: t-SNE snapshots",
    "### Knowledge space: components over time",
]


@pytest.fixture(scope="session")
def runs(tmp_path_factory):
    """A LEGION and a fine-tuning smoke run, trained side by side in subprocesses."""
    root = tmp_path_factory.mktemp("report-runs")
    out = {"legion": root / "legion", "finetune": root / "finetune"}
    env = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    procs = {
        agent: subprocess.Popen(
            LEGION + ["train", "--preset", "smoke", "--agent", agent, "--out", str(path)] + SHORT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **env},
        )
        for agent, path in out.items()
    }
    for agent, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{agent}: {err}"
    return out


@pytest.fixture(scope="session")
def report(runs, tmp_path_factory):
    """`legion report` of both runs, through the command line."""
    out = tmp_path_factory.mktemp("report")
    proc = legion(
        "report",
        str(runs["legion"]),
        str(runs["finetune"]),
        "--out",
        str(out),
        env={"OMP_NUM_THREADS": "1"},
    )
    return out, proc


def _md_table(markdown: str, title: str, nth: int = 0) -> list[list[str]]:
    """The rows (header first) of the nth Markdown table titled ``**title**``."""
    blocks = markdown.split(f"**{title}**\n\n")
    assert len(blocks) > nth + 1, f"no table {title!r} #{nth}"
    lines = []
    for line in blocks[nth + 1].splitlines():
        if not line.startswith("|"):
            break
        lines.append(line)
    return [
        [c.strip() for c in line.strip("|").split(" | ")] for line in lines if "---" not in line
    ]


def _summary(run: Path) -> dict:
    return json.loads((run / "summary.json").read_text())


def test_report_writes_html_and_markdown_with_every_section(report):
    out, proc = report
    html = (out / "report.html").read_text()
    markdown = (out / "report.md").read_text()
    assert "report.html" in proc.stdout
    for heading in SECTIONS:
        assert heading in markdown, heading
    # the Markdown twin links its figures as files next to it, every one of them written
    links = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", markdown)
    # the comparison of methods (Fig. 4a); legion: curves, average, ratio, t-SNE, components;
    # finetune: curves, average, ratio
    assert len(links) == 1 + 5 + 3
    for link in links:
        data = (out / link).read_bytes()
        assert data.startswith(b"\x89PNG"), link
    # the HTML is self-contained: every image embedded, nothing fetched from anywhere
    sources = re.findall(r'<img[^>]*src="([^"]*)"', html)
    assert len(sources) == len(links)
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert not re.search(r'(src|href)="(https?:|file:|//)', html)
    for heading in SECTIONS:
        assert heading.lstrip("# ") in html


def test_tsne_shows_progress(report):
    _, proc = report
    assert "t-SNE" in proc.stderr and "projection" in proc.stderr


def test_success_matrix_numbers_come_from_legion_metrics(report, runs):
    out, _ = report
    markdown = (out / "report.md").read_text()
    summary = _summary(runs["legion"])
    matrix = np.array(summary["matrices"][0])
    rows = _md_table(markdown, "Success matrix", nth=0)
    assert rows[0] == ["#", "task", "1", "2", "Forgetting", "Forward transfer"]
    assert [r[1] for r in rows[1:]] == ["reach", "drawer-close", "Average"]
    for i in range(2):
        assert rows[1 + i][2:4] == [f"{v:.2f}" for v in matrix[i]]
    f, ft = forgetting(matrix), forward_transfer(matrix)
    assert rows[1][4] == f"{f[0]:.2f}" and rows[2][4] == "NA"
    assert rows[1][5] == "NA" and rows[2][5] == f"{ft[1]:.2f}"
    average = average_success(matrix)
    assert rows[3][2:] == [f"{average[0]:.2f}", f"{average[1]:.2f}"] + [
        f"{mean_forgetting(matrix):.2f}",
        f"{mean_forward_transfer(matrix):.2f}",
    ]
    # and they agree with what the run itself wrote
    metrics = json.loads((runs["legion"] / "metrics.json").read_text())["loops"][0]
    assert rows[3][4] == f"{metrics['mean_forgetting']:.2f}"


def test_comparison_table_has_one_row_per_method(report, runs):
    out, _ = report
    rows = _md_table((out / "report.md").read_text(), "Methods compared")
    assert rows[0][:5] == [
        "method",
        "stream",
        "seeds",
        "episodes per task",
        "average success P(T) [95% CI]",
    ]
    assert [r[0] for r in rows[1:]] == ["legion", "finetune"]
    header = rows[0]
    for row, agent in zip(rows[1:], ["legion", "finetune"]):
        s = _summary(runs[agent])
        matrix = np.array(s["matrices"][0])
        cell = dict(zip(header, row))
        assert row[1] == "reach → drawer-close" and row[2] == "0"
        # the smoke preset evaluates on two held-out layouts per task
        assert cell["episodes per task"] == "2" == str(s["protocol"]["episodes_per_task"])
        # one seed: no interval, the value itself
        assert cell["average success P(T) [95% CI]"] == f"{average_success(matrix)[-1]:.2f}"
        assert cell["forgetting [95% CI]"] == f"{mean_forgetting(matrix):.2f}"
        assert cell["forward transfer"] == f"{mean_forward_transfer(matrix):.2f}"
        assert cell["wall time (s)"] == f"{s['train_seconds'] + s['eval_seconds']:.0f}"
        assert cell["env steps/s"] == f"{s['global_step'] / s['train_seconds']:.0f}"
        assert s["cpu_seconds"] > 0 and cell["CPU time (s)"] == f"{s['cpu_seconds']:.0f}"


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

#: Appended to a copy of the report: after the load event, writes "complete/total" images.
IMAGE_PROBE = """<pre id="image-probe">pending</pre><script>
window.addEventListener("load", () => {
  const images = Array.from(document.images);
  const ok = images.filter((i) => i.complete && i.naturalWidth > 0 && i.naturalHeight > 0);
  document.getElementById("image-probe").textContent = "images " + ok.length + "/" + images.length;
});
</script>"""


def _run_chromium(binary: str, *args: str) -> subprocess.CompletedProcess:
    with tempfile.TemporaryDirectory() as profile:
        return subprocess.run(
            [binary, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
            capture_output=True,
            text=True,
            timeout=120,
        )


def test_html_renders_in_chromium_with_every_image_loaded(report, tmp_path):
    binary = _chromium()
    if binary is None:
        pytest.skip("chromium not found (Debian: apt-get install chromium; .ci/system-deps)")
    out, _ = report
    html = (out / "report.html").read_text()
    n_images = html.count("<img ")
    probe = tmp_path / "probe.html"
    probe.write_text(html.replace("</body>", IMAGE_PROBE + "</body>"))
    dom = _run_chromium(binary, "--virtual-time-budget=10000", "--dump-dom", probe.as_uri())
    found = re.search(r'id="image-probe">images (\d+)/(\d+)<', dom.stdout)
    assert found, dom.stderr[-2000:]
    # the comparison of methods (1), legion (5) and finetune (3): as in the Markdown twin
    assert int(found.group(1)) == int(found.group(2)) == n_images == 9
    # a screenshot of the report itself, which must show something
    shot = tmp_path / "report.png"
    proc = _run_chromium(
        binary, f"--screenshot={shot}", "--window-size=1200,3000", (out / "report.html").as_uri()
    )
    assert shot.is_file(), proc.stderr[-2000:]
    from matplotlib.image import imread

    pixels = imread(shot)[..., :3]
    assert pixels.shape[:2] == (3000, 1200)
    assert pixels.std() > 0.05, "screenshot is blank"
    ink = (pixels.min(axis=-1) < 0.9).mean()
    assert 0.02 < ink < 0.9, f"share of non-white pixels {ink:.3f}"
    # the figures are drawn: some pixels carry the plots' colours, not only grey text
    colourful = (pixels.max(axis=-1) - pixels.min(axis=-1) > 0.3).mean()
    assert colourful > 0.005


def _with_seed(summary: dict, seed: int, matrix: list[list[float]]) -> dict:
    other = copy.deepcopy(summary)
    other["config"]["config"]["seed"] = seed
    other["matrices"] = [matrix]
    return other


def test_seeds_of_one_setting_are_aggregated(runs, tmp_path):
    summary = _summary(runs["legion"])
    a = [[1.0, 0.5], [0.0, 1.0]]
    b = [[0.5, 0.5], [0.5, 0.0]]
    for seed, m in [(3, a), (4, b)]:
        (tmp_path / f"seed{seed}.json").write_text(json.dumps(_with_seed(summary, seed, m)))
    report = make_report(
        [load_run(tmp_path / "seed4.json"), load_run(tmp_path / "seed3.json")],
        ReportOptions(tsne_snapshots=0, progress=False),
    )
    markdown = render_markdown(report)
    assert "Methods compared" not in markdown  # one group
    rows = _md_table(markdown, "Success matrix")
    stack = np.array([a, b])
    mean = stack.mean(axis=0)
    assert rows[1][2:4] == [f"{v:.2f}" for v in mean[0]]
    assert rows[2][2:4] == [f"{v:.2f}" for v in mean[1]]
    f = aggregate_seeds(forgetting(stack))
    assert rows[1][4] == f"{f.mean[0]:.2f} ± {f.std[0]:.2f}" == "0.25 ± 0.35"
    ft = aggregate_seeds(forward_transfer(stack))
    assert rows[2][5] == f"{ft.mean[1]:.2f} ± {ft.std[1]:.2f}"
    assert "seeds 3, 4" in markdown
    # the same seed twice is a mix-up
    with pytest.raises(LegionError, match="same seed 3"):
        make_report([load_run(tmp_path / "seed3.json"), load_run(tmp_path / "seed3.json")])


def test_committed_summary_and_run_folder_in_one_report(runs, tmp_path):
    committed = ROOT / "results" / "quick-button-press" / "finetune-seed0.json"
    paths = build_report(
        [committed, runs["finetune"]], tmp_path, ReportOptions(tsne_snapshots=0, progress=False)
    )
    markdown = paths["markdown"].read_text()
    rows = _md_table(markdown, "Methods compared")
    # two fine-tuning groups (different streams), told apart by their settings
    assert [r[0].split(" (")[0] for r in rows[1:]] == ["finetune", "finetune"]
    assert rows[1][0].startswith("finetune (stream=reach,drawer-close,button-press")
    assert rows[1][6] == "1.00"  # forgetting: the committed run forgot both tasks it learned
    quick = _md_table(markdown, "Success matrix", nth=0)
    assert [r[1] for r in quick[1:]] == ["reach", "drawer-close", "button-press", "Average"]
    assert [r[5] for r in quick[1:]] == ["1.00", "1.00", "NA", "1.00"]  # forgetting


def test_select_visits_follows_fig3():
    assert select_visits(10, 5) == [1, 3, 5, 7, 9]  # after 2, 4, 6, 8 and 10 tasks
    assert select_visits(2, 5) == [0, 1]
    assert select_visits(6, 1) == [5]
    assert select_visits(0, 5) == []


def test_published_curve_is_shipped_with_its_provenance():
    curve = published_curve()
    assert curve.steps.shape == (1000,) and curve.steps[0] == 0 and curve.steps[-1] == 10_000_000
    assert np.all(np.diff(curve.steps) > 0)
    assert ((curve.mean >= 0) & (curve.mean <= 1)).all()
    assert curve.mean[-1] == pytest.approx(0.8333, abs=1e-4)
    provenance = (ROOT / "src/legion/report/data/PROVENANCE.md").read_text()
    assert "1423f2f869a4ab7be969467b1efc18f2c7deec0a" in provenance


def test_help_does_not_load_plotting_or_tsne():
    code = (
        "import sys, legion.cli; legion.cli.build_parser(); "
        "print(any(m.split('.')[0] in ('matplotlib', 'sklearn') for m in sys.modules))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.stdout.strip() == "False", proc.stderr


# --- bad input ------------------------------------------------------------------------


def _error(*paths: str) -> str:
    proc = legion("report", *paths, "--out", tempfile.mkdtemp(), check=False)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    return proc.stderr


def test_empty_folder_and_not_a_run_folder(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert f"{empty}: the folder is empty, not a run folder" in _error(str(empty))
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("hello")
    assert f"{other}: not a run folder (no config.json)" in _error(str(other))
    assert "no such run folder or summary file" in _error(str(tmp_path / "missing"))


def test_unfinished_run_folder(runs, tmp_path):
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    shutil.copy(runs["finetune"] / "config.json", unfinished / "config.json")
    assert "has not finished (no summary.json)" in _error(str(unfinished))


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda s: s.pop("evals"), "evals"),
        (lambda s: s["config"]["config"].pop("agent"), "config.config.agent"),
        (lambda s: s["stream"].pop("steps_per_task"), "stream.steps_per_task"),
        (lambda s: s["data_ratio"].pop("rows"), "data_ratio.rows"),
        (lambda s: s["evals"][1]["success"].pop("reach"), "evals[1].success"),
        (lambda s: s["config"]["config"].update(seed="zero"), "config.config.seed"),
    ],
)
def test_summary_missing_a_field_names_file_and_field(runs, tmp_path, edit, field):
    summary = _summary(runs["finetune"])
    edit(summary)
    path = tmp_path / "broken.json"
    path.write_text(json.dumps(summary))
    message = _error(str(path))
    assert str(path) in message and f"'{field}'" in message, message


def test_summary_that_is_not_json(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    assert f"{path}: not valid JSON" in _error(str(path))


def _two_loop_summary(summary: dict) -> dict:
    """The LEGION run's summary turned into a two-loop stream with chosen curves: task
    visits of 600 steps, evaluated at 300 and 600 steps of each visit."""
    out = copy.deepcopy(summary)
    out["stream"]["loops"] = 2
    curves = {  # success of (reach, drawer-close) at the evaluations of visits 1..4
        0: [(0.2, 0.0), (0.6, 0.0)],
        1: [(0.4, 0.2), (0.2, 0.4)],
        2: [(0.8, 0.2), (1.0, 0.2)],
        3: [(0.6, 0.8), (0.6, 1.0)],
    }
    tasks = out["stream"]["tasks"]
    out["evals"] = [
        {
            "step": 600 * visit + 300 * (k + 1),
            "visit": visit,
            "loop": visit // 2,
            "position": visit % 2,
            "trained_task": tasks[visit % 2],
            "step_in_task": 300 * (k + 1),
            "end_of_task": k == 1,
            "success": dict(zip(tasks, values)),
        }
        for visit, points in curves.items()
        for k, values in enumerate(points)
    ]
    out["matrices"] = [
        [[curves[2 * loop + j][1][i] for j in range(2)] for i in range(2)] for loop in range(2)
    ]
    return out


def test_fewshot_improvement_table_matches_eq4(runs, tmp_path):
    from legion.train.results import compute_metrics

    summary = _two_loop_summary(_summary(runs["legion"]))
    path = tmp_path / "two-loops.json"
    path.write_text(json.dumps(summary))
    markdown = render_markdown(make_report([load_run(path)], ReportOptions(tsne_snapshots=0)))
    rows = _md_table(markdown, "Few-shot improvement (Extended Data Table 2)")
    assert rows[0] == ["task", "loop 1 → 2 (%)"]
    # each visit's curve starts from the last evaluation before the visit (0 for the very
    # first one), then its own evaluations at 300 and 600 steps; trapezoidal areas by hand
    reach_1 = 300 * (0.0 + 0.2) / 2 + 300 * (0.2 + 0.6) / 2
    reach_2 = 300 * (0.2 + 0.8) / 2 + 300 * (0.8 + 1.0) / 2
    drawer_1 = 300 * (0.0 + 0.2) / 2 + 300 * (0.2 + 0.4) / 2  # starts at 0.0 (step 600)
    drawer_2 = 300 * (0.2 + 0.8) / 2 + 300 * (0.8 + 1.0) / 2
    f_reach = 100 * (reach_2 - reach_1) / 600
    f_drawer = 100 * (drawer_2 - drawer_1) / 600
    assert rows[1] == ["reach", f"{f_reach:.2f}"]
    assert rows[2] == ["drawer-close", f"{f_drawer:.2f}"]
    assert rows[3] == ["Average", f"{(f_reach + f_drawer) / 2:.2f}"]
    # the same numbers as the training code's own metrics.json computation
    own = compute_metrics(summary)["fewshot_improvement"]
    assert f"{100 * own['reach']['1->2']:.2f}" == rows[1][1]
    assert f"{100 * own['drawer-close']['1->2']:.2f}" == rows[2][1]


@pytest.mark.parametrize("damage", ["refit-field", "latents-array"])
def test_broken_knowledge_record_names_file_and_field(runs, tmp_path, damage):
    run = tmp_path / "run"
    shutil.copytree(runs["legion"], run, ignore=shutil.ignore_patterns("checkpoints"))
    refits = sorted((run / "knowledge").glob("refit-*.json"))
    if damage == "refit-field":
        data = json.loads(refits[-1].read_text())
        del data["loop"]
        refits[-1].write_text(json.dumps(data))
        expected = f"{refits[-1]}: missing field 'loop'"
    else:
        latents = run / "knowledge" / json.loads(refits[-1].read_text())["files"]["latents"]
        with np.load(latents) as data:
            arrays = {k: data[k] for k in data.files if k != "z"}
        np.savez(latents, **arrays)
        expected = f"{latents}: missing array 'z'"
    with pytest.raises(LegionError) as err:
        make_report([load_run(run)], ReportOptions(tsne_snapshots=1, progress=False))
    assert expected in str(err.value)


def test_multitask_summary_has_a_one_column_matrix_and_joins_the_comparison(runs, tmp_path):
    lifelong = _summary(runs["finetune"])
    multi = copy.deepcopy(lifelong)
    multi["mode"] = "multitask"
    multi["config"]["config"]["mode"] = "multitask"
    multi["matrix_columns"] = ["all-tasks"]
    multi["matrices"] = [[[0.5], [1.0]]]
    path = tmp_path / "multitask.json"
    path.write_text(json.dumps(multi))
    report = make_report(
        [load_run(path), load_run(runs["finetune"])], ReportOptions(tsne_snapshots=0)
    )
    markdown = render_markdown(report)
    matrix = _md_table(markdown, "Success matrix")
    assert matrix[0] == ["#", "task", "1"]  # no forgetting / forward transfer columns
    assert [r[2] for r in matrix[1:]] == ["0.50", "1.00", "0.75"]
    rows = _md_table(markdown, "Methods compared")
    assert rows[1][0].startswith("finetune (mode=multitask")
    cell = dict(zip(rows[0], rows[1]))
    assert cell["average success P(T) [95% CI]"] == "0.75"
    assert cell["forgetting [95% CI]"] == cell["forward transfer"] == "NA"
    # a multi-task warm-up is warmup_steps rounds of one step per task
    from legion.report.plots import first_update_step

    warmup = lifelong["config"]["config"]["warmup_steps"]
    assert first_update_step(load_run(runs["finetune"])) == warmup
    assert first_update_step(load_run(path)) == warmup * len(lifelong["tasks"])


def test_grouping_counts_only_the_runs_own_method_settings(runs, tmp_path):
    from legion.report import group_runs

    base = _summary(runs["finetune"])

    def variant(name: str, seed: int, agent: str, coef: float, threads: int = 1) -> Path:
        s = copy.deepcopy(base)
        cfg = s["config"]["config"]
        cfg.update(agent=agent, seed=seed, threads=threads)
        cfg.setdefault("method", {})["ewc"] = {"coef": coef}
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(s))
        return path

    finetune = [variant("ft0", 0, "finetune", 1.0), variant("ft1", 1, "finetune", 9.0, 2)]
    ewc = [variant("ewc-a", 0, "ewc", 1.0), variant("ewc-b", 0, "ewc", 9.0)]
    groups = group_runs([load_run(p) for p in finetune + ewc])
    # another method's hyperparameters and the thread count do not split fine-tuning seeds
    assert [(g.label, g.seeds) for g in groups] == [
        ("finetune", [0, 1]),
        ("ewc (method.ewc.coef=1.0)", [0]),
        ("ewc (method.ewc.coef=9.0)", [0]),
    ]


def test_named_groups_keep_their_setting_and_the_reference_is_found_by_its_name(runs, tmp_path):
    """``ReportOptions.names`` (a recipe's cells) names the groups in every table, and the
    reference is the group of that name, not the first group of that method."""
    base = _summary(runs["legion"])
    paths = {}
    for name, weight in (("legion+clone", 1.0), ("legion", 0.0)):  # the variant first
        for seed in (0, 1):
            s = _with_seed(base, seed, [[1.0, 0.5], [0.0, 1.0]] if weight else [[1.0, 0.0]] * 2)
            s["config"]["config"].setdefault("legion", {})["clone_weight"] = weight
            path = tmp_path / f"{name}-{seed}.json"
            path.write_text(json.dumps(s))
            paths[str(path)] = name
    options = ReportOptions(tsne_snapshots=0, progress=False, reference="legion", names=paths)
    markdown = render_markdown(make_report([load_run(p) for p in paths], options))
    methods = [r[0] for r in _md_table(markdown, "Methods compared")[1:]]
    assert methods == ["legion+clone", "legion"]
    assert "**Paired comparisons against legion**" in markdown
    assert "| legion − legion+clone | 0, 1 |" in markdown
    assert "## legion+clone" in markdown and "Setting: legion.clone_weight=1.0." in markdown


def test_continual_world_columns_and_runs_recorded_before_a_config_key_existed(tmp_path):
    """Committed `quick` summaries: seed 0 was written before the config had a `mode` key,
    seed 1 records its default; they are one group, and the Continual World columns are
    legion.metrics' end-of-window numbers of each seed."""
    from legion.metrics import cw_forgetting, cw_performance

    paths = [ROOT / "results" / "quick" / f"finetune-seed{s}.json" for s in (0, 1)]
    raw = [json.loads(p.read_text()) for p in paths]
    assert "mode" not in raw[0]["config"]["config"] and "mode" in raw[1]["config"]["config"]
    other = ROOT / "results" / "quick-button-press" / "finetune-seed0.json"
    markdown = render_markdown(
        make_report([load_run(p) for p in [*paths, other]], ReportOptions(progress=False))
    )
    rows = _md_table(markdown, "Methods compared")
    (row,) = [r for r in rows[1:] if "handle-press" in r[1]]
    assert row[2] == "0, 1"
    perf, forgot = [], []
    for p in paths:
        run = load_run(p)
        perf.append(cw_performance(run.eval_success, 5))
        forgot.append(cw_forgetting(run.eval_steps, run.eval_success, run.steps_per_task, 5).mean())
    header = rows[0]
    for column, values in [("performance (CW)", perf), ("forgetting (CW)", forgot)]:
        s = aggregate_seeds(np.array(values), n_bootstrap=1000)
        assert row[header.index(f"{column} [95% CI]")] == (
            f"{float(s.mean):.2f} [{float(s.ci_low):.2f}, {float(s.ci_high):.2f}]"
        )


def test_random_stream_seeds_are_told_apart_by_their_order(runs, tmp_path):
    """A `random` stream's seeds have one setting but different task orders: their matrices
    are not stacked entry by entry, and each group's label names its order."""
    summary = _summary(runs["finetune"])
    paths = []
    for seed, order in [(1, ["reach", "drawer-close"]), (2, ["drawer-close", "reach"])]:
        data = _with_seed(summary, seed, [[1.0, 0.0], [0.0, 1.0]])
        data["config"]["config"]["stream"] = "random"
        data["stream"]["tasks"] = order
        data["tasks"] = order
        path = tmp_path / f"random{seed}.json"
        path.write_text(json.dumps(data))
        paths.append(path)
    markdown = render_markdown(
        make_report([load_run(p) for p in paths], ReportOptions(tsne_snapshots=0, progress=False))
    )
    labels = [r[0] for r in _md_table(markdown, "Methods compared")[1:]]
    assert labels == ["finetune (order=reach,drawer-close)", "finetune (order=drawer-close,reach)"]


def test_window_means_matrix_averages_every_evaluation_of_each_window():
    """The committed LEGION `quick` seeds: entry (i, j) of the window-means matrix is the
    mean over seeds of task i's success at every evaluation made while task j trained, and
    its forgetting column is eq. (2) on those entries; a multi-task run gets no such table."""
    paths = [ROOT / "results" / "quick" / f"legion-seed{s}.json" for s in (0, 1, 2)]
    multitask = ROOT / "results" / "quick" / "mt-mtsac-seed0.json"
    markdown = render_markdown(
        make_report([load_run(p) for p in [*paths, multitask]], ReportOptions(progress=False))
    )
    assert markdown.count("**Success matrix, window means**") == 1
    rows = _md_table(markdown, "Success matrix, window means")
    per_seed = []
    for path in paths:
        summary = json.loads(path.read_text())
        tasks, delta = summary["stream"]["tasks"], summary["stream"]["steps_per_task"]
        matrix = np.zeros((len(tasks), len(tasks)))
        for j in range(len(tasks)):
            window = [e for e in summary["evals"] if j * delta < e["step"] <= (j + 1) * delta]
            assert len(window) == 8  # every 5,000 steps of a 40,000-step task
            for i, task in enumerate(tasks):
                matrix[i, j] = np.mean([e["success"][task] for e in window])
        per_seed.append(matrix)
    per_seed = np.array(per_seed)
    mean = per_seed.mean(axis=0)
    for i in range(3):
        assert rows[1 + i][2:5] == [f"{v:.2f}" for v in mean[i]]
    drops = per_seed[:, 0, 0] - per_seed[:, 0, 2]  # reach: during its own window − at the end
    assert rows[1][5] == f"{drops.mean():.2f} ± {drops.std(ddof=1):.2f}"
    assert "averaged over the last 8 evaluations" in markdown.split("window means**")[1]


def test_a_report_of_two_protocols_warns_and_keeps_them_apart(runs, tmp_path):
    """A committed `quick` summary (training-layout evaluation, written before protocols and
    clock versions were recorded) beside a held-out smoke run: the report says both, on
    stderr and at its top, and does not average them."""
    legacy = ROOT / "results" / "quick" / "finetune-seed0.json"
    assert "protocol" not in json.loads(legacy.read_text())
    proc = legion(
        "report",
        str(legacy),
        str(runs["finetune"]),
        "--out",
        str(tmp_path),
        "--tsne-snapshots",
        "0",
        "--no-progress",
    )
    assert "different protocols" in proc.stderr and "training clock" in proc.stderr
    markdown = (tmp_path / "report.md").read_text()
    top = markdown.split("## Methods compared")[0]
    assert "protocol=training" in top and "protocol=heldout" in top
    assert "episodes_per_task=10" in top and "episodes_per_task=2" in top
    # the run list closes the report
    assert markdown.rindex("## Runs") > markdown.rindex("## ") - 1
    assert "evaluated on 10 episodes of the training layout(s)" in markdown
    assert "evaluated on 2 held-out layouts (eval_seed 0)" in markdown


def test_paired_comparisons_of_the_committed_quick_seeds():
    """LEGION against fine-tuning on the committed `quick` seeds 0–2: Δ P(T) is the mean of the
    per-seed differences, with the paired-bootstrap interval of legion.metrics."""
    from legion.metrics import paired_difference

    paths = [
        ROOT / "results" / "quick" / f"{agent}-seed{s}.json"
        for agent in ("legion", "finetune")
        for s in (0, 1, 2)
    ]
    markdown = render_markdown(
        make_report([load_run(p) for p in paths], ReportOptions(tsne_snapshots=0, progress=False))
    )
    rows = _md_table(markdown, "Paired comparisons against legion")
    assert rows[1][:2] == ["legion − finetune", "0, 1, 2"]
    final = {
        agent: [
            float(np.mean(np.array(json.loads(p.read_text())["matrices"][0])[:, -1]))
            for p in paths
            if p.name.startswith(agent)
        ]
        for agent in ("legion", "finetune")
    }
    d = paired_difference(final["legion"], final["finetune"])
    assert rows[1][2] == f"{d.value:.2f} [{d.ci_low:.2f}, {d.ci_high:.2f}]"
    assert rows[1][5] == ("inside the noise" if d.inside_noise else rows[1][5])


def test_a_run_line_names_the_machine_load_its_stretches_sampled():
    """Weighted by samples across stretches, with the peak and the CPU count; runs recorded
    without a load say nothing about it."""
    from legion.report.build import _load_text

    stretches = [
        {"cpus": 2, "load_samples": 3, "load_mean": 2.0, "load_max": 2.5},
        {"cpus": 2, "load_samples": 1, "load_mean": 4.0, "load_max": 4.0},
    ]
    assert _load_text(stretches) == ", machine load 2.5 (max 4.0) on 2 CPUs"
    assert _load_text([{"cpu_model": "AMD EPYC"}]) == ""


@pytest.mark.parametrize(
    ("agent", "label", "slug"),
    [
        ("legion", "", "legion"),
        ("legion", "legion+heads", "legion-heads"),
        ("legion", "legion (legion.clone=true, +2 more)", "legion-legion-clone-true-2-more"),
        ("perfect-memory", "", "perfect-memory"),
        ("sac", "x" * 60, "x" * 40),
    ],
)
def test_figure_files_are_named_by_the_groups_label(agent, label, slug):
    assert RunGroup(agent=agent, runs=[], label=label).slug == slug


def test_an_interval_is_shown_only_where_it_differs_from_its_value_at_the_digits_shown():
    from legion.report.tables import fmt_ci

    assert fmt_ci(aggregate_seeds([0.5])) == "0.50"  # one seed
    assert fmt_ci(aggregate_seeds([0.4575, 0.4577, 0.4576])) == "0.46"  # narrower than 0.01
    assert fmt_ci(aggregate_seeds([1.0, 1.0, 1.0])) == "1.00"
    wide = fmt_ci(aggregate_seeds([0.2, 0.5, 0.8]))
    assert wide.startswith("0.50 [") and wide.endswith("]")
    assert fmt_ci(aggregate_seeds([float("nan")])) == "NA"


def test_final_task_success_lines_up_runs_of_one_stream_in_other_orders():
    """P(reference > method) compares task with task: a run of the reverse order gives its
    final success in the reference's task order, not its own."""
    from types import SimpleNamespace

    from legion.report.tables import _final_task_success

    forward = SimpleNamespace(
        tasks=("a", "b", "c"), matrices=[np.array([[1, 0.9], [0, 0.5], [0, 0.1]])]
    )
    reverse = SimpleNamespace(
        tasks=("c", "b", "a"), matrices=[np.array([[1, 0.7], [0, 0.6], [0, 0.2]])]
    )
    np.testing.assert_allclose(_final_task_success(reverse), [0.7, 0.6, 0.2])
    np.testing.assert_allclose(_final_task_success(reverse, forward.tasks), [0.2, 0.6, 0.7])
    assert np.isnan(_final_task_success(forward, ("a", "z"))[1])
