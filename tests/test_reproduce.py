"""``legion reproduce``: every recipe's sweep resolves at both scales, each table builder
against small fixture summaries (built from committed ones), the verdicts, the plan, and a
report rebuilt byte for byte from the same summaries."""

import copy
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from legion.errors import LegionError
from legion.reproduce.build import build, collect, load_entries, measured_costs, plan
from legion.reproduce.experiments import (
    ABLATIONS,
    CPU_TASKS,
    EXPERIMENTS,
    SCALES,
    Entry,
    components_added,
    components_reused,
    continuity,
    get_experiment,
    improvement,
    order_of,
)
from legion.sweep.spec import parse_spec, select
from legion.train.config import resolve_config, training_settings
from runtools import LEGION, legion

COMMITTED = Path(__file__).resolve().parents[1] / "results" / "quick-heldout"


def committed(agent: str, seed: int) -> dict:
    return json.loads((COMMITTED / f"{agent}-seed{seed}.json").read_text())


def gathered(tmp_path: Path, entries: list[tuple[dict, dict]], name: str = "results") -> Path:
    """A results folder as a sweep gathers it: index.json and one summary per trial."""
    out = tmp_path / name
    out.mkdir()
    trials = []
    for i, (settings, summary) in enumerate(entries):
        name = f"trial{i}"
        (out / f"{name}.json").write_text(json.dumps(summary))
        trials.append(
            {"trial": name, "settings": settings, "state": "done", "summary": f"{name}.json"}
        )
    (out / "index.json").write_text(json.dumps({"sweep": "x", "trials": trials}))
    return out


def heldout_entries():
    return [
        ({"agent": a, "seed": str(s)}, committed(a, s))
        for a in ("legion", "finetune")
        for s in (0, 1, 2)
    ]


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_recipe_is_a_valid_sweep_at_both_scales(name, scale):
    spec = get_experiment(name).spec(scale)
    again = parse_spec(spec.to_dict(), f"{name}-{scale}")  # every cell resolves to a config
    assert again.to_dict() == spec.to_dict()
    assert len(spec.trials(Path("."))) >= 3
    seeds = {dict(t.settings).get("seed") for t in spec.trials(Path("."))}
    assert len(seeds) >= 3


def test_the_ablation_recipe_is_a_variants_axis_beside_mains_legion():
    exp = get_experiment("ablations")
    spec = exp.spec("cpu")
    trials = spec.trials(Path("runs"))
    # the full method is main's LEGION: the ablations' own sweep runs the others
    assert list(ABLATIONS)[0] == "full" and len(trials) == (len(ABLATIONS) - 1) * 3
    assert len(exp.full_spec("cpu").trials(Path("runs"))) == len(ABLATIONS) * 3
    first = trials[0]
    assert first.name == "variant-no-knowledge-space_seed-0"
    assert first.overrides() == ["legion.knowledge_space=false", "seed=0"]
    ((lender, only),) = exp.borrowed("cpu")
    assert lender.experiment == "main" and lender.cells == {"legion": {"variant": "full"}}
    assert only == {"agent": {"legion"}, "seed": {"0", "1", "2"}}
    assert exp.borrowed("cpu", {"variant": {"hard-assignment"}}) == []
    assert exp.own_only({"variant": {"full"}}) is None
    assert exp.own_only({"variant": {"full", "no-language"}}) == {"variant": {"no-language"}}
    hard = [t for t in trials if dict(t.settings)["variant"] == "hard-assignment"][0]
    assert hard.overrides() == ["legion.assignment=hard", "seed=0"]
    with pytest.raises(LegionError, match="variants' axis"):
        parse_spec({"name": "x", "preset": "smoke", "grid": {"variant": [1]}})
    with pytest.raises(LegionError, match="variants must map"):
        parse_spec({"name": "x", "preset": "smoke", "grid": {"seed": [0]}, "variants": {"a": "b"}})


@pytest.mark.parametrize("scale", SCALES)
@pytest.mark.parametrize("name", [n for n, e in EXPERIMENTS.items() if e.borrows])
def test_a_borrowed_cell_trains_exactly_as_the_borrower_would_have_run_it(name, scale):
    """The cells an experiment leaves out of its own sweep are exactly those it borrows, and
    each has the training configuration of the lender's trial of the same seed (up to what a
    run only observes)."""
    exp = get_experiment(name)
    own = {t.name for t in exp.spec(scale).trials(Path("."))}
    full = exp.full_spec(scale)
    left_out = [t for t in full.trials(Path(".")) if t.name not in own]
    lent = {}
    for b, only in exp.borrowed(scale):
        lender = get_experiment(b.experiment).spec(scale)
        for cell in select(lender.trials(Path(".")), only):
            settings = dict(cell.settings)
            mine = {**b.cells[settings[b.key]], "seed": settings["seed"]}
            lent[tuple(sorted(mine.items()))] = resolve_config(
                lender.preset, lender.overrides + cell.overrides()
            )
    assert len(lent) == len(left_out) > 0
    for trial in left_out:
        shown = dict(trial.settings) | dict(trial.labels)
        key = tuple(sorted(shown.items()))
        assert key in lent, trial.name
        mine = resolve_config(full.preset, full.overrides + trial.overrides())
        assert training_settings(mine) == training_settings(lent[key]), trial.name
    # what a run only observes does differ, so the comparison is not vacuous
    plain, observed = (resolve_config("cpu", o) for o in ([], ["diagnostics=true"]))
    assert training_settings(plain) == training_settings(observed) and plain != observed
    assert training_settings(plain) != training_settings(resolve_config("cpu", ["seed=9"]))


def test_borrowed_trials_are_read_from_the_lenders_results_as_the_borrowers_variants(tmp_path):
    gathered(tmp_path, heldout_entries(), "main-cpu")
    clones = []
    for s in (0, 1):  # legion's own summaries as the variant's stand-ins, relabelled
        summary = committed("legion", s)
        summary["config"]["config"]["legion"]["clone_weight"] = 1.0
        clones.append(({"variant": "legion+clone", "seed": str(s)}, summary))
    own = gathered(tmp_path, clones, "remedies-cpu")
    exp = get_experiment("remedies")
    entries = collect(exp, "cpu", own)
    names = [(e.settings["variant"], e.seed) for e in entries]
    assert names == [
        *[(a, s) for a in ("legion", "finetune") for s in (0, 1, 2)],
        ("legion+clone", 0),
        ("legion+clone", 1),
    ]
    assert [e.settings.get("from") for e in entries] == ["main"] * 6 + [None] * 2
    method, goal, paired, *ablation = exp.tables(entries)
    assert [r[0] for r in method.rows] == ["legion", "finetune", "legion+clone"]
    assert goal.title == "The goal: LEGION's best variant"
    by_name = {r[0]: r for r in paired.rows}
    # the stand-in is legion's own summaries: paired on the two shared seeds, exactly zero
    assert by_name["legion+clone"][1] == "2" and by_name["legion+clone"][3] == "too few pairs"
    written = build(exp, "cpu", own, tmp_path / "docs", "legion reproduce remedies --build-only")
    assert "main's trials of the same seeds" in Path(written["markdown"]).read_text()
    # the borrowed cells alone (the borrower's own sweep not gathered yet)
    alone = collect(exp, "cpu", tmp_path / "nothing-cpu")
    assert [e.settings["variant"] for e in alone] == [n for n, _ in names[:6]]
    # and the borrower alone: the report says what is missing
    solo = tmp_path / "solo"
    shutil.copytree(own, solo / "remedies-cpu")
    written = build(exp, "cpu", solo / "remedies-cpu", solo / "docs", "x")
    assert "Not gathered yet" in Path(written["markdown"]).read_text()


def test_main_tables_are_the_means_and_paired_differences_of_the_summaries(tmp_path):
    entries = load_entries(gathered(tmp_path, heldout_entries()))
    exp = get_experiment("main")
    table, paired, *_ = exp.tables(entries)  # then the learning tables
    rows = {r[0]: r for r in table.rows}
    mean = np.mean([committed("legion", s)["metrics"]["final_average_success"] for s in range(3)])
    assert rows["legion"][1] == "3" and rows["legion"][2].startswith(f"{mean:.2f} [")
    assert paired.rows[0][0] == "finetune" and paired.rows[0][1] == "3"
    (head, forget) = exp.headline(entries, "cpu")
    assert head.paper == "0.84" and head.verdict.startswith("not comparable")
    assert forget.quantity == "LEGION forgetting" and head.ours.endswith(", 3 seeds")


def test_multitask_tables_give_each_task_and_pair_every_method_with_mtsac(tmp_path):
    """multitask's tables: final success over the tasks and per task, with intervals, and the
    per-seed difference of each method from MT-SAC on the seeds both ran."""
    quick = Path(__file__).resolve().parents[1] / "results" / "quick"
    summaries = {
        (a, s): json.loads((quick / f"mt-{a}-seed{s}.json").read_text())
        for a in ("mtsac", "legion")
        for s in (0, 1, 2)
    }
    # LEGION's seed 1 made worse on its last task, so that the columns and the sign show
    tasks = list(summaries["mtsac", 0]["metrics"]["final_success"])
    worse = summaries["legion", 1]["metrics"]
    worse["final_success"][tasks[-1]] = 0.25
    worse["final_average_success"] = float(np.mean(list(worse["final_success"].values())))
    rows = [({"agent": a, "seed": str(s)}, summary) for (a, s), summary in summaries.items()]
    exp = get_experiment("multitask")
    entries = collect(exp, "cpu", gathered(tmp_path, rows[:5]))  # legion: seeds 0 and 1
    every, vs_mtsac = exp.tables(entries)
    assert every.header == ["method", "seeds", "final success", *tasks]
    by_name = {r[0]: r for r in every.rows}
    assert by_name["mtsac"][1] == "3" and by_name["legion"][1] == "2"
    for agent, seeds in (("mtsac", (0, 1, 2)), ("legion", (0, 1))):
        for i, task in enumerate(tasks):
            mean = np.mean([summaries[agent, s]["metrics"]["final_success"][task] for s in seeds])
            assert by_name[agent][3 + i].startswith(f"{mean:.2f}"), (agent, task)
    assert by_name["legion"][-1].startswith(f"{(1.0 + 0.25) / 2:.2f} [")
    assert vs_mtsac.title == "Paired against mtsac" and [r[0] for r in vs_mtsac.rows] == ["legion"]
    diff = np.mean(
        [
            summaries["legion", s]["metrics"]["final_average_success"]
            - summaries["mtsac", s]["metrics"]["final_average_success"]
            for s in (0, 1)
        ]
    )
    assert diff < 0 and vs_mtsac.rows[0][1] == "2"
    assert vs_mtsac.rows[0][2].startswith(f"{diff:.2f} [")
    # MT-SAC alone: no pair to show
    alone = collect(exp, "cpu", gathered(tmp_path, rows[:3], "alone"))
    assert [t.title for t in exp.tables(alone)] == ["All tasks at once"]


def test_main_shows_multitask_mtsac_beside_the_lifelong_methods_as_their_reference(tmp_path):
    """main reads multitask's MT-SAC trials (not its multi-task LEGION) on main's seeds as a
    reference row with a paired table against it; nothing of multitask is main's to run."""
    quick = Path(__file__).resolve().parents[1] / "results" / "quick"
    mt = [
        ({"agent": a, "seed": str(s)}, json.loads((quick / f"mt-mtsac-seed{s}.json").read_text()))
        for a in ("mtsac", "legion")
        for s in (0, 1, 2)
    ]
    gathered(tmp_path, mt, "multitask-cpu")
    own = gathered(tmp_path, heldout_entries(), "main-cpu")
    exp = get_experiment("main")
    entries = collect(exp, "cpu", own)
    assert [(e.agent, e.seed, e.settings.get("from")) for e in entries][-3:] == [
        ("mtsac", s, "multitask") for s in (0, 1, 2)
    ]
    method, vs_legion, vs_mtsac, *_ = exp.tables(entries)
    rows = {r[0]: r for r in method.rows}
    mean = np.mean([summary["metrics"]["final_average_success"] for _, summary in mt[:3]])
    assert rows["mtsac"][2].startswith(f"{mean:.2f} [") and rows["mtsac"][3] == "NA"
    assert "all tasks at once" in method.note and "mtsac" in [r[0] for r in vs_legion.rows]
    assert vs_mtsac.title.startswith("Paired against mtsac")
    assert [r[0] for r in vs_mtsac.rows] == ["legion", "finetune"]
    legion = [e.final for e in entries if e.agent == "legion"]
    diff = np.mean(legion) - mean
    assert vs_mtsac.rows[0][1] == "3" and vs_mtsac.rows[0][2].startswith(f"{diff:.2f} [")
    assert "mtsac" not in {r.experiment for r in exp.borrows} and exp.reads("multitask")
    assert "multitask" not in {p.name for p, _ in exp.parts("cpu")}
    text = Path(build(exp, "cpu", own, tmp_path / "docs", "x")["markdown"]).read_text()
    assert "multitask's trials of mtsac on the same seeds" in text
    assert "Not gathered yet" not in text
    # without multitask's gathered summaries: the lifelong methods alone, and the report says so
    shutil.rmtree(tmp_path / "multitask-cpu")
    assert {e.agent for e in collect(exp, "cpu", own)} == {"legion", "finetune"}
    text = Path(build(exp, "cpu", own, tmp_path / "docs2", "x")["markdown"]).read_text()
    assert "Not gathered yet" in text and "multitask-cpu" in text


def test_the_verdict_at_the_paper_scale_asks_whether_the_paper_lies_in_the_interval():
    base = committed("legion", 0)
    entries = []
    for seed, value in enumerate((0.80, 0.84, 0.88)):
        s = copy.deepcopy(base)
        s["metrics"]["final_average_success"] = value
        entries.append(Entry({"agent": "legion", "seed": str(seed)}, s))
    exp = get_experiment("main")
    assert exp.headline(entries, "paper")[0].verdict == "reproduced"
    low = [
        Entry(
            e.settings,
            {**e.summary, "metrics": {**e.summary["metrics"], "final_average_success": 0.1}},
        )
        for e in entries
    ]
    assert exp.headline(low, "paper")[0].verdict == "not reproduced"


def test_the_remedies_goal_table_judges_each_criterion_of_the_best_variant():
    def entry(variant: str, seed: int, final: float, forgetting: float) -> Entry:
        metrics = {"final_average_success": final, "loops": [{"mean_forgetting": forgetting}]}
        config = {"config": {"seed": seed, "agent": variant.split("+")[0]}}
        return Entry(
            {"variant": variant, "seed": str(seed)}, {"metrics": metrics, "config": config}
        )

    seeds = range(5)
    entries = [
        *(entry("legion", s, 0.70, 0.10) for s in seeds),
        *(entry("legion+clone", s, 0.85 + 0.01 * s, 0.02) for s in seeds),  # the best
        *(entry("packnet", s, 0.70 + 0.01 * s, 0.0) for s in seeds),  # 0.15 below, every seed
        *(entry("perfect-memory", s, [0.95, 0.60, 0.95, 0.60, 0.95][s], 0.1) for s in seeds),
        *(entry("finetune", s, 0.25, 0.40) for s in seeds),
    ]
    # a variant with a higher P(T) on one seed does not become the best
    entries.append(entry("legion+heads", 0, 0.99, 0.0))
    # during the screen (variants on seeds 0-2, the paper's LEGION borrowed on 0-4) the
    # variants are compared on seeds 0-2: the best screened one, not the 5-seed LEGION
    screen = [e for e in entries if not (e.settings["variant"] == "legion+clone" and e.seed > 2)]
    screen += [entry("legion+balanced", s, 0.80, 0.0) for s in range(3)]
    screened = next(t for t in get_experiment("remedies").tables(screen) if "goal" in t.title)
    assert screened.rows[0][0] == "P(T) of legion+clone" and "(seeds 0-2)" in screened.note
    goal = next(t for t in get_experiment("remedies").tables(entries) if "goal" in t.title)
    rows = {r[0]: r for r in goal.rows}
    assert "legion+clone is the LEGION variant with the highest mean P(T)" in goal.note
    assert rows["P(T) of legion+clone"][1:] == ["≥ 0.80", "0.87 [0.86, 0.88], 5 seeds", "met"]
    assert rows["forgetting of legion+clone"][3] == "met"
    assert rows["legion+clone − packnet, paired"][2] == "0.15, 5 seeds"  # the same in every seed
    assert rows["legion+clone − packnet, paired"][3] == "met"
    # above perfect memory on average (+0.06), not in every seed: 0 is in the interval
    pm = rows["legion+clone − perfect-memory, paired"]
    assert pm[2].startswith("0.06 [") and pm[3] == "not met (0 is in the interval)"
    assert rows["fine-tuning's forgetting"][3] == "not met (by 0.10)"
    assert "provisional" not in goal.note
    fewer = [e for e in entries if not (e.settings["variant"] == "packnet" and e.seed == 4)]
    goal = next(t for t in get_experiment("remedies").tables(fewer) if "goal" in t.title)
    assert "as few as 4, so they are provisional" in goal.note
    # each remedy of the best variant off in turn: here cloning alone, which leaves LEGION
    (off,) = [t for t in get_experiment("remedies").tables(entries) if "remedies off" in t.title]
    assert off.rows == [
        ["legion.clone_weight=1.0", "legion", "5", "0.17 [0.16, 0.18]", "-0.08", "outside"]
    ]
    # a best variant of two remedies: each one off, and both (the paper's LEGION)
    two = [
        *(entry("legion+clone+critic", s, 0.95, 0.0) for s in seeds),
        *(e for e in entries if e.settings["variant"] != "packnet"),
    ]
    (off,) = [t for t in get_experiment("remedies").tables(two) if "remedies off" in t.title]
    assert [r[:2] for r in off.rows] == [
        ["legion.clone_critic_weight=1.0, legion.clone_weight=1.0", "legion"],
        ["legion.clone_critic_weight=1.0", "legion+clone"],
    ]


def test_orders_are_named_from_the_stream():
    s = committed("legion", 0)
    for tasks, name in (
        (list(CPU_TASKS), "easy-to-hard"),
        (list(CPU_TASKS[::-1]), "reverse"),
        ([CPU_TASKS[1], CPU_TASKS[0], CPU_TASKS[2]], "random"),
    ):
        e = Entry({}, {**s, "stream": {**s["stream"], "tasks": tasks, "name": "custom"}})
        assert order_of(e, CPU_TASKS) == name
    e = Entry({}, {**s, "stream": {**s["stream"], "name": "reverse"}})
    assert order_of(e, CPU_TASKS) == "reverse"
    base = {**s, "stream": {**s["stream"], "tasks": list(CPU_TASKS), "name": "custom"}}
    rows = get_experiment("orders").headline(
        [Entry({"agent": "legion", "seed": str(i)}, base) for i in range(3)], "cpu"
    )
    assert [(r.quantity, r.paper) for r in rows] == [("LEGION P(T), easy-to-hard", "0.82")]


def test_orders_tables_pair_each_order_with_easy_to_hard_on_the_same_seeds():
    base = committed("legion", 0)

    def run(agent, tasks, seed, final, forget):
        s = copy.deepcopy(base)
        s["stream"] = {**s["stream"], "tasks": list(tasks), "name": "custom"}
        s["metrics"]["final_average_success"] = final
        s["metrics"]["final_success"] = {t: final for t in tasks}
        # each task's success at its own end: 1.0 for the first task of the stream, then
        # 0.1 less at every later place (the matrix in the stream's order, as a run writes it)
        n = len(tasks)
        success = [[1.0 - 0.1 * i if i == j else 0.0 for j in range(n)] for i in range(n)]
        s["metrics"]["loops"][-1].update(
            tasks=list(tasks), success=success, mean_forgetting=forget, mean_forward_transfer=0.1
        )
        return Entry({"agent": agent, "seed": str(seed)}, s)

    easy, reverse = list(CPU_TASKS), list(CPU_TASKS[::-1])
    entries = [
        *(run("legion", easy, s, 0.8 + 0.05 * s, 0.0) for s in range(3)),
        *(run("legion", reverse, s, 0.6 + 0.05 * s, 0.1) for s in range(3)),
        *(run("finetune", easy, s, 0.3, 0.7) for s in range(3)),
        *(run("finetune", reverse, s, 0.4, 0.6) for s in range(3)),
    ]
    final, per_task, pairs, learned, learned_pairs = get_experiment("orders").tables(entries)
    rows = {r[0]: r for r in final.rows}
    assert rows["legion, easy-to-hard"][5] == "0.82" and rows["legion, reverse"][5] == "0.57"
    assert rows["finetune, easy-to-hard"][5] == "-"  # the paper's orders are LEGION's
    assert rows["legion, reverse"][2].startswith("0.65 [") and rows["legion, reverse"][
        3
    ].startswith("0.10")
    assert per_task.header == ["method, order", "seeds", *CPU_TASKS]  # in the stream's order
    # fine-tuning's rows first (main's order of methods), then LEGION's: easy-to-hard, reverse
    assert [r[0] for r in per_task.rows] == [
        "finetune, easy-to-hard",
        "finetune, reverse",
        "legion, easy-to-hard",
        "legion, reverse",
    ]
    assert per_task.rows[3][2].startswith("0.65 [")
    # reverse is 0.20 below easy-to-hard on every seed: paired, the interval is that point;
    # fine-tuning's reverse is paired with fine-tuning's easy-to-hard (no paper value)
    # and LEGION's change with the order minus fine-tuning's: -0.20 - 0.10
    assert pairs.rows == [
        ["finetune, reverse", "3", "0.10", "-0.10", "-", "outside"],
        ["legion, reverse", "3", "-0.20", "0.10", "-0.25", "outside"],
        ["legion − finetune, reverse", "3", "-0.30", "-", "-", "outside"],
    ]
    heads = {r.quantity: r for r in get_experiment("orders").headline(entries, "cpu")}
    paired_row = heads["LEGION P(T), reverse − easy-to-hard (paired)"]
    assert (paired_row.paper, paired_row.ours) == ("-0.25", "-0.20, 3 seeds")
    paper = {r.quantity: r for r in get_experiment("orders").headline(entries, "paper")}
    assert paper["LEGION P(T), reverse − easy-to-hard (paired)"].verdict == "not reproduced"
    # a run without its forgetting: P(T) still pairs, forgetting over the seeds that have it
    gap = copy.deepcopy(entries[3].summary)
    gap["metrics"]["loops"][-1]["mean_forgetting"] = None
    holed = [*entries[:3], Entry(entries[3].settings, gap), *entries[4:]]
    _, _, pairs, *_ = get_experiment("orders").tables(holed)
    assert pairs.rows[1] == ["legion, reverse", "3", "-0.20", "0.10", "-0.25", "outside"]
    # each task at its own end, every method and order, each paired with its own easy-to-hard
    assert [r[0] for r in learned.rows] == [r[0] for r in per_task.rows]
    assert learned.header[3:] == list(CPU_TASKS)  # the reference's (easy-to-hard) order
    assert learned.rows[3][3:] == ["0.70", "0.80", "0.90", "1.00"]  # reverse: reach last
    # per task by name: reach 0.70 - 1.00, drawer-close 0.80 - 0.90, ... coffee-button +0.30
    assert [r[:2] for r in learned_pairs.rows] == [
        ["finetune, reverse", "3"],
        ["legion, reverse", "3"],
    ]
    assert learned_pairs.rows[1][3:7] == ["-0.30", "-0.10", "0.10", "0.30"]
    # without the easy-to-hard order there is nothing to pair against
    alone = get_experiment("orders").tables(entries[3:6] + entries[9:])
    assert [t.title for t in alone] == [
        "Final average success by order",
        "Each task's success at the end of the stream, by order",
        "Learning each task: success at the end of its own training",
    ]


def test_learning_each_task_reads_the_diagonal_and_pairs_it_with_fine_tuning():
    from legion.reproduce.experiments import own_end

    def run(agent, seed, diagonal):
        s = copy.deepcopy(committed("legion", 0))
        loop = s["metrics"]["loops"][-1]
        n = len(loop["tasks"])
        loop["success"] = [[diagonal[i] if i == j else 0.0 for j in range(n)] for i in range(n)]
        return Entry({"agent": agent, "seed": str(seed)}, s)

    tasks = committed("legion", 0)["metrics"]["loops"][-1]["tasks"]
    entries = [run("finetune", s, [0.9, 1.0, 0.8]) for s in range(3)]
    entries += [run("legion", s, [0.6 + 0.1 * s, 1.0, 0.8]) for s in range(3)]
    assert own_end(entries[3]) == dict(zip(tasks, [0.6, 1.0, 0.8]))
    tables = {t.title: t for t in get_experiment("main").tables(entries)}
    learned = tables["Learning each task: success at the end of its own training"]
    assert learned.header == ["method", "seeds", "mean", *tasks]
    assert learned.rows[0][2:] == ["0.90", "0.90", "1.00", "0.80"]
    (legion,) = tables["Learning each task, paired against finetune"].rows
    # the first task 0.3, 0.2, 0.1 below fine-tuning's: -0.20 on it, -0.07 on the mean
    assert legion[:2] == ["legion", "3"] and legion[2].startswith("-0.07 [")
    assert legion[3].startswith("-0.20 [") and legion[4:6] == ["0.00", "0.00"]
    assert legion[-1] == "outside"


def test_a_paired_comparison_of_fewer_than_three_pairs_gives_no_verdict():
    from legion.metrics.statistics import paired_difference
    from legion.report.tables import fmt_noise

    d = paired_difference([0.9, 0.8], [0.5, 0.4])
    assert fmt_noise(d, 2) == "too few pairs"
    assert fmt_noise(paired_difference([0.9, 0.8, 0.7], [0.5, 0.4, 0.3]), 3) == "outside"
    assert fmt_noise(paired_difference([0.9, 0.3, 0.5], [0.5, 0.4, 0.6]), 3) == "inside the noise"
    s = committed("legion", 0)
    entries = [Entry({"agent": "legion", "seed": str(i)}, s) for i in range(3)] + [
        Entry({"agent": "finetune", "seed": "0"}, s)
    ]
    table = next(t for t in get_experiment("main").tables(entries) if "Paired" in t.title)
    assert table.rows == [["finetune", "1", "0.00", "too few pairs"]]


def test_fewshot_improvement_is_the_mean_over_tasks_in_percent():
    s = copy.deepcopy(committed("legion", 0))
    s["metrics"]["fewshot_improvement"] = {
        "reach": {"1->2": 0.2, "1->3": 0.3},
        "push": {"1->2": 0.1, "1->3": None},
    }
    e = Entry({"agent": "legion", "seed": "0"}, s)
    assert improvement(e, "1->2") == pytest.approx(15.0)
    assert improvement(e, "1->3") == pytest.approx(30.0)
    table, _ = get_experiment("fewshot").tables([e])
    assert table.header == ["method", "seeds", "1->2", "1->3"]
    rows = get_experiment("fewshot").headline([e], "cpu")
    assert [r.paper for r in rows] == ["11.96", "21.36"]


def test_fewshot_tables_give_each_task_and_pair_legion_with_the_other_methods_by_seed():
    def run(agent, seed, reach, push):
        s = copy.deepcopy(committed("legion", 0))
        s["metrics"]["fewshot_improvement"] = {
            "reach": {"1->2": reach, "1->3": None},
            "push": {"1->2": push, "1->3": None},
        }
        return Entry({"agent": agent, "seed": str(seed)}, s)

    entries = [run("legion", s, 0.2, 0.1) for s in range(3)]
    entries += [run("finetune", s, 0.0, 0.1) for s in range(3)]
    entries.append(run("finetune", 3, 0.5, 0.5))  # a seed LEGION lacks: not paired
    _, per_task, pairs = get_experiment("fewshot").tables(entries)
    assert per_task.header == [
        "task",
        "legion 1->2",
        "legion 1->3",
        "finetune 1->2",
        "finetune 1->3",
    ]
    assert per_task.rows[0][:2] == ["reach", "20.0"] and per_task.rows[1][1] == "10.0"
    assert per_task.rows[0][2] == "NA"  # no third exposure measured
    # LEGION 15 % against fine-tuning's 5 % on every shared seed; 1->3 has no values
    assert pairs.rows == [["finetune", "1->2", "3", "10.0", "outside"]]


def test_loop_twice_reads_each_tasks_component_on_each_loop_from_the_gathered_record(tmp_path):
    """Fig. 3f's measurement: the components at the end of each loop and whether each task's
    latents stay in their component, from the run's knowledge/loops.json as the sweep gathers
    it (TRIAL.knowledge.json)."""

    def loops(first, second, k):
        return {
            "format": "legion.knowledge-record/1",
            "loops": [
                {"loop": i, "n_components": n, "task_components": c}
                for i, (c, n) in enumerate(((first, 3), (second, k)))
            ],
        }

    s = committed("legion", 0)
    kept = loops({"a": 0, "b": 1, "c": 3}, {"a": 0, "b": 1, "c": 3}, 3)
    moved = loops({"a": 0, "b": 1, "c": 3}, {"a": 0, "b": 4, "c": 5}, 5)  # two new ones
    out = gathered(tmp_path, [({"agent": "legion", "seed": str(i)}, s) for i in range(2)])
    index = json.loads((out / "index.json").read_text())
    for i, record in enumerate((kept, moved)):
        (out / f"trial{i}.knowledge.json").write_text(json.dumps(record))
        index["trials"][i]["records"] = {"knowledge": f"trial{i}.knowledge.json"}
    (out / "index.json").write_text(json.dumps(index))
    entries = load_entries(out)
    assert [components_reused(e) for e in entries] == [1.0, pytest.approx(1 / 3)]
    assert [components_added(e) for e in entries] == [0.0, 2.0]
    exp = get_experiment("loop-twice")
    table = exp.tables(entries)[1]
    assert table.header[-4:] == ["a", "b", "c", "tasks in their component"]
    assert table.rows[1][2:] == ["3", "5", "0 → 0", "1 → 4", "3 → 5", "0.33"]
    rows = {r.quantity: r for r in exp.headline(entries, "cpu")}
    assert rows["LEGION tasks in their loop-1 component"].ours.startswith("0.67 [")
    assert rows["LEGION components added by loop 2"].ours.startswith("1.00 [")
    # a run of one loop, or one without the record, has no such measurement
    assert math.isnan(components_reused(Entry({}, s)))
    assert len(exp.tables([Entry({"agent": "legion", "seed": "0"}, s)])) == 1


def test_a_recipe_cut_to_its_budget_says_so_in_its_plan_and_report():
    for name in ("loop-twice", "fewshot"):
        note = get_experiment(name).budget("cpu")
        assert note and note.startswith(("Cut to fit about 6 CPU-hours", "Five tasks"))
        assert get_experiment(name).budget("paper") is None
    for name in ("orders", "main", "ablations"):  # over 6 CPU-hours, and they say why
        assert get_experiment(name).budget("cpu").startswith("Not cut to 6 CPU-hours: ")
    proc = legion("reproduce", "loop-twice", "--scale", "cpu", "--plan")
    assert get_experiment("loop-twice").budget("cpu") in proc.stdout


def test_continuity_compares_a_task_at_its_first_end_with_the_start_of_its_second_visit():
    def rec(loop, task, success):
        return {"end_of_task": True, "loop": loop, "trained_task": task, "success": success}

    evals = [
        rec(0, "a", {"a": 1.0, "b": 0.0}),
        rec(0, "b", {"a": 0.5, "b": 0.8}),  # just before a's second visit: a is at 0.5
        rec(1, "a", {"a": 1.0, "b": 0.6}),  # just before b's second visit: b is at 0.6
        rec(1, "b", {"a": 1.0, "b": 1.0}),
    ]
    e = Entry({}, {"tasks": ["a", "b"], "evals": evals})
    assert continuity(e) == pytest.approx(((0.5 - 1.0) + (0.6 - 0.8)) / 2)
    assert math.isnan(continuity(Entry({}, {"tasks": ["a"], "evals": evals[:2]})))


def test_the_report_is_rebuilt_byte_for_byte_from_the_same_summaries(tmp_path):
    results = gathered(tmp_path, heldout_entries())
    exp = get_experiment("main")
    a = build(exp, "cpu", results, tmp_path / "a", "legion reproduce main --build-only")
    b = build(exp, "cpu", results, tmp_path / "b", "legion reproduce main --build-only")
    for key in ("markdown", "headline"):
        assert Path(a[key]).read_bytes() == Path(b[key]).read_bytes()
    text = Path(a["markdown"]).read_text()
    assert "Against the paper" in text and "Every lifelong method on the stream" in text
    assert json.loads(Path(a["headline"]).read_text())["rows"][0]["paper"] == "0.84"


def test_the_plan_prices_trials_from_committed_summaries():
    costs = measured_costs([str(COMMITTED)])
    assert costs  # the held-out seeds time finetune and legion
    rows, total = plan(get_experiment("loop-twice"), "cpu", [str(COMMITTED)])
    assert len(rows) == 3 and "CPU-hours measured" in total
    assert all(r[3] != "?" for r in rows)
    legion_row = [r for r in rows if r[0].startswith("agent-legion")][0]
    assert legion_row[1] == f"{len(CPU_TASKS) * 50_000 * 2:,}"  # the cpu stream twice
    # a variant that adds work is priced at its plain method's cost and said to be a bound
    rows, total = plan(get_experiment("remedies"), "cpu", [str(COMMITTED)], {"seed": {"0"}})
    by_name = {r[0]: r for r in rows}
    assert by_name["variant-legion-clone_seed-0"][3].startswith("≥ ")
    assert by_name["variant-legion-clone_seed-0"][2] == "≥ " + legion_row[2]
    assert "a lower bound" in total and len(rows) == 9
    # the paper's LEGION and the baselines are main's trials, listed once, under main/
    assert [r[0] for r in rows[:4]] == [
        f"main/agent-{a}_seed-0" for a in ("finetune", "perfect-memory", "packnet", "legion")
    ]
    assert "4 of them trials of another experiment's sweep" in total


def test_runs_timed_only_with_the_diagnostics_price_those_without_as_an_upper_bound():
    """The committed cpu-stream runs measure diagnostics and record CPU time: they price the
    same method without diagnostics (``≤``, an upper bound) and a variant never timed (``≥``
    their CPU time, a lower bound), not a wall time of another load."""
    main = Path(__file__).parents[1] / "results" / "reproduce" / "main-cpu"
    costs = measured_costs([str(main)])
    legion_ms = [f"{c[0] * 1000:.1f} ms" for k, c in costs.items() if k[0] == "legion"]
    assert len(legion_ms) == 1 and all(c[2] for c in costs.values())  # CPU time
    rows, total = plan(get_experiment("orders"), "cpu", [str(main)], {"seed": {"0"}})
    own = {r[0]: r for r in rows if not r[0].startswith("main/")}
    assert own["variant-legion-reverse_seed-0"][2] == "≤ " + legion_ms[0]
    assert "an upper bound" in total
    rows, total = plan(get_experiment("remedies"), "cpu", [str(main)], {"seed": {"0"}})
    by_name = {r[0]: r for r in rows}
    assert by_name["variant-legion-heads_seed-0"][2] == "≥ " + legion_ms[0]
    assert by_name["main/agent-legion_seed-0"][2] == legion_ms[0]


def test_building_a_lender_rebuilds_the_reports_that_borrow_from_it(tmp_path):
    """`legion reproduce main --build-only` also rebuilds remedies' report, built before,
    since it reads main's summaries; an experiment whose report was never built stays so."""
    import subprocess

    repo = Path(__file__).resolve().parents[1]
    for name in ("main-cpu", "remedies-cpu"):
        shutil.copytree(
            repo / "results" / "reproduce" / name, tmp_path / "results" / "reproduce" / name
        )
    stale = tmp_path / "docs" / "results" / "remedies" / "report.md"
    stale.parent.mkdir(parents=True)
    stale.write_text("stale\n")
    proc = subprocess.run(
        [*LEGION, "reproduce", "main", "--scale", "cpu", "--build-only"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert "remedies/report.html (it reads main's trials)" in proc.stdout
    assert stale.read_text() == (repo / "docs" / "results" / "remedies" / "report.md").read_text()
    assert not (tmp_path / "docs" / "results" / "ablations").exists()  # never built


def test_the_command_lists_plans_and_names_unknown_experiments(tmp_path):
    out = legion("reproduce", "--list").stdout
    assert all(name in out for name in EXPERIMENTS)
    bad = legion("reproduce", "mian", check=False)
    assert bad.returncode == 2 and "closest: main" in bad.stderr
    none = legion("reproduce", "main", "--build-only", "--results", str(tmp_path), check=False)
    assert none.returncode == 2 and "no gathered summaries" in none.stderr
    results = gathered(tmp_path, heldout_entries())
    docs = tmp_path / "docs"
    done = legion(
        "reproduce", "main", "--build-only", "--results", str(results), "--docs", str(docs)
    )
    assert "report:" in done.stdout and (docs / "report.html").is_file()
    shutil.rmtree(docs)


def test_the_overview_lists_every_experiment_and_the_built_headlines(tmp_path):
    from legion.reproduce.overview import END, START, overview_rows, update_page

    docs = tmp_path / "docs" / "results"
    rows = overview_rows(docs)
    assert [r[0] for r in rows] == [f"`{n}`" for n in EXPERIMENTS]
    assert all(r[3] == "not run yet" for r in rows)
    build(
        get_experiment("main"),
        "cpu",
        gathered(tmp_path, heldout_entries()),
        docs / "main",
        "legion reproduce main --build-only",
    )
    page = tmp_path / "results.md"
    page.write_text("# Results\n\nThe sections.\n")
    assert update_page(page, docs) and not update_page(page, docs)  # idempotent
    text = page.read_text()
    assert text.startswith("# Results\n\n" + START) and text.endswith(END + "\n\nThe sections.\n")
    main_rows = [r for r in overview_rows(docs) if r[0] == "`main` (cpu)"]
    assert [r[1] for r in main_rows] == ["LEGION P(T)", "LEGION forgetting"]
    assert all(r[4].startswith("not comparable") and r[2] in ("0.84", "0.00") for r in main_rows)
    assert "| `main` (cpu) | LEGION P(T) | 0.84 |" in text
    # an experiment built from trials without a headline quantity (multitask, MT-SAC alone)
    mtsac = [({"agent": "mtsac", "seed": "0"}, committed("finetune", 0))]
    build(
        get_experiment("multitask"), "cpu", gathered(tmp_path, mtsac, "mt"), docs / "multitask", "x"
    )
    assert ["`multitask`", "Multi-task", "LEGION 0.94", "not run yet", "not measured"] in (
        overview_rows(docs)
    )


def test_a_section_block_of_an_experiments_tables_is_filled_from_its_build(tmp_path):
    from legion.reproduce.overview import tables_end, tables_start, update_page

    docs = tmp_path / "docs" / "results"
    page = tmp_path / "results.md"
    start, end = tables_start("main", "cpu"), tables_end("main", "cpu")
    page.write_text(f"# Results\n\n## main\n\nBefore.\n\n{start}\nold\n{end}\n\nAfter.\n")
    with pytest.raises(LegionError, match="legion reproduce main --scale cpu --build-only"):
        update_page(page, docs)  # not built yet: the command that builds it, nothing written
    assert "old" in page.read_text()
    written = build(
        get_experiment("main"),
        "cpu",
        gathered(tmp_path, heldout_entries()),
        docs / "main",
        "legion reproduce main --build-only",
    )
    tables = Path(written["tables"]).read_text()
    assert "**Every method on the stream**" in tables and "**Against the paper**" not in tables
    assert update_page(page, docs) and not update_page(page, docs)  # idempotent
    text = page.read_text()
    assert f"{start}\n\n{tables}\n{end}\n\nAfter.\n" in text and "old" not in text
    assert "## main\n\nBefore.\n\n" + start in text
    page.write_text(text.replace(end, ""))
    with pytest.raises(LegionError, match="no end marker"):
        update_page(page, docs)


def test_the_committed_results_page_opens_with_the_overview_of_the_committed_headlines():
    from legion.reproduce.overview import END, START, overview_table, refresh_tables

    root = Path(__file__).resolve().parents[1]
    page = root / "docs" / "results.md"
    text = page.read_text()
    block = text.split(START, 1)[1].split(END, 1)[0]
    assert block == "\n\n" + overview_table(root / "docs" / "results") + "\n"
    # and every section's block of tables is the committed build's
    assert refresh_tables(page, text, root / "docs" / "results") == text


REPO = Path(__file__).resolve().parents[1]
COMMITTED_RECIPES = sorted(
    p.name for p in (REPO / "results" / "reproduce").glob("*-*") if (p / "index.json").is_file()
)


@pytest.mark.parametrize("folder", COMMITTED_RECIPES)
def test_each_committed_report_is_rebuilt_byte_for_byte_from_the_committed_summaries(
    folder, tmp_path, monkeypatch
):
    """What `legion reproduce NAME --build-only` writes from results/reproduce/NAME-SCALE is
    the committed docs/results/NAME[-paper] (its Markdown and headline), without training."""
    name, scale = folder.rsplit("-", 1)
    exp = get_experiment(name)
    docs = REPO / "docs" / "results" / (name if scale == "cpu" else f"{name}-paper")
    monkeypatch.chdir(REPO)  # the report names its summaries relative to the repository
    command = f"legion reproduce {name} --scale {scale} --build-only"
    written = build(exp, scale, Path("results/reproduce") / folder, tmp_path / "out", command)
    assert Path(written["markdown"]).read_bytes() == (docs / "report.md").read_bytes()
    assert Path(written["headline"]).read_bytes() == (docs / "headline.json").read_bytes()
    assert Path(written["tables"]).read_bytes() == (docs / "tables.md").read_bytes()


def test_gather_builds_from_a_sweep_in_progress_and_runs_nothing(tmp_path):
    """`--gather` copies what has finished in the sweep folder (and its lender's) into the
    results folder and builds from it; an unfinished trial is listed as such, not started."""
    import yaml

    sweeps = tmp_path / "runs"
    for name, trial, source in (
        ("main", "agent-legion_seed-0", "legion-seed0"),
        ("remedies", "variant-legion-clone_seed-0", "legion-seed1"),
    ):
        root = sweeps / f"{name}-cpu"
        spec = get_experiment(name).spec("cpu")
        (root / "trials" / trial).mkdir(parents=True)
        (root / "spec.yaml").write_text(yaml.safe_dump(spec.to_dict(), sort_keys=False))
        summary = json.loads((COMMITTED / f"{source}.json").read_text())
        if name == "remedies":
            summary["config"]["config"]["legion"]["clone_weight"] = 1.0
        (root / "trials" / trial / "summary.json").write_text(json.dumps(summary))
    (sweeps / "main-cpu" / "trials" / "agent-finetune_seed-0").mkdir()  # under way
    results = tmp_path / "results" / "remedies-cpu"
    out = legion(
        "reproduce", "remedies", "--gather", "--out", str(sweeps / "remedies-cpu"),
        "--results", str(results), "--docs", str(tmp_path / "docs"),
    ).stdout  # fmt: skip
    assert (
        "gathered" in out
        and not (sweeps / "main-cpu" / "trials" / "agent-finetune_seed-0" / "config.json").exists()
    )
    index = json.loads((tmp_path / "results" / "main-cpu" / "index.json").read_text())
    states = {t["trial"]: t["state"] for t in index["trials"]}
    assert states["agent-legion_seed-0"] == "done" and states["agent-finetune_seed-0"] != "done"
    assert (results / "variant-legion-clone_seed-0.json").is_file()
    text = (tmp_path / "docs" / "report.md").read_text()
    assert "legion+clone" in text and "main's trials of the same seeds" in text


def test_gathering_a_fresh_sweep_folder_keeps_the_finished_trials_already_gathered(tmp_path):
    """A sweep folder started afresh (its earlier folder lost, or run for some cells only)
    lists the trials it has not finished as pending: gathering it keeps the results
    folder's finished entries of those trials and takes the sweep's finished ones."""
    from legion.atomic import atomic_write_json
    from legion.reproduce.build import copy_results

    def entry(trial, state):
        done = state == "done"
        return {"trial": trial, "settings": {}, "state": state, "step": 9 if done else 0,
                "summary": f"{trial}.json" if done else None}  # fmt: skip

    results, sweep = tmp_path / "results", tmp_path / "sweep"
    results.mkdir()
    sweep.mkdir()
    for trial in ("a", "b"):
        (results / f"{trial}.json").write_text('{"old": 1}')
    (sweep / "c.json").write_text('{"new": 1}')
    old = [entry("a", "done"), entry("b", "done"), entry("c", "pending")]
    atomic_write_json(results / "index.json", {"sweep": "s", "trials": old})
    new = [entry("a", "pending"), entry("b", "resumable"), entry("c", "done")]
    atomic_write_json(sweep / "index.json", {"sweep": "s", "trials": new})
    (results / "b.json").unlink()  # an entry whose summary is gone is not kept

    copy_results(sweep, results)
    index = json.loads((results / "index.json").read_text())
    states = [(t["trial"], t["state"]) for t in index["trials"]]
    assert states == [("a", "done"), ("b", "resumable"), ("c", "done")]
    assert json.loads((results / "c.json").read_text()) == {"new": 1}
    assert json.loads((results / "a.json").read_text()) == {"old": 1}
