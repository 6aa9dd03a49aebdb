"""The forgetting diagnostics and the probe over seeds (``legion.reproduce.mechanisms``):
ages from the visits, means within a seed before the interval over seeds, the probe's own
against other latents, and the tables and figure of ``main`` built from gathered records."""

import json

import pytest

from legion.reproduce.build import build, load_entries
from legion.reproduce.experiments import Entry, get_experiment
from legion.reproduce.mechanisms import mechanism_table, per_seed, probe_table, with_age

STREAM = ("a", "b", "c")


def diag_rows(success_of_age, value_error_of_age=lambda age: 0.0, stream=STREAM):
    """A run's diagnostics.csv rows: at the end of visit v, every task seen so far."""
    rows = []
    for v, trained in enumerate(stream):
        for task in dict.fromkeys(stream[: v + 1]):
            last = max(u for u in range(v + 1) if stream[u] == task)
            age = v - last
            rows.append(
                {
                    "step": float((v + 1) * 100),
                    "visit": float(v),
                    "loop": 0.0,
                    "trained_task": trained,
                    "task": task,
                    "success": success_of_age(age),
                    "realised_return": -200.0,
                    "value_error": value_error_of_age(age),
                    "action_drift": 0.1 * age,
                    "cos_actor": "" if age == 0 else -0.1,
                    "cos_critic": "" if age == 0 else 0.2,
                }
            )
    return rows


def test_age_counts_the_task_ends_since_the_task_was_last_trained():
    rows = with_age(diag_rows(lambda age: 1.0))
    assert [(r["visit"], r["task"], r["age"]) for r in rows] == [
        (0, "a", 0),
        (1, "a", 1),
        (1, "b", 0),
        (2, "a", 2),
        (2, "b", 1),
        (2, "c", 0),
    ]
    # the stream twice: a task seen again is young again
    twice = with_age(diag_rows(lambda age: 1.0, stream=("a", "b", "a", "b")))
    assert [r["age"] for r in twice if r["visit"] == 3] == [1, 0]


def test_per_seed_means_come_before_the_interval_over_seeds():
    e0 = Entry({"seed": "0"}, {}, {"diagnostics": diag_rows(lambda age: 1.0 - 0.5 * age)})
    e1 = Entry({"seed": "1"}, {}, {"diagnostics": diag_rows(lambda age: 1.0 - 0.25 * age)})
    assert per_seed([e0, e1], 1, "success") == [0.5, 0.75]
    assert per_seed([e0, e1], 2, "success") == [0.0, 0.5]
    assert per_seed([e0, e1], 0, "cos_critic") == []  # blank cells (the task itself) are NA
    table = mechanism_table({"finetune": [e0, e1]})
    rows = {r[1]: r for r in table.rows}
    assert list(rows) == ["0", "1", "2"]
    assert rows["2"][2] == "2" and rows["2"][3].startswith("0.25 [")
    assert rows["0"][-1] == "NA" and rows["1"][-1] == "0.20"  # the same in both seeds
    assert mechanism_table({"x": [Entry({"seed": "0"}, {})]}) is None
    # the value error also as a share of the size of the task's return at its own end
    over = Entry({"seed": "0"}, {}, {"diagnostics": diag_rows(lambda a: 1.0, lambda a: 10.0 * a)})
    assert per_seed([over], 2, "relative_value_error") == [0.1]
    rows = diag_rows(lambda a: 1.0, lambda a: 10.0 * a)
    for r in rows:  # a forgotten task's own return falls; the scale stays its return at its end
        r["realised_return"] = -200.0 if r["trained_task"] == r["task"] else -1.0
    assert per_seed(
        [Entry({"seed": "0"}, {}, {"diagnostics": rows})], 2, "relative_value_error"
    ) == [0.1]


def probe_rows(own, other):
    rows = []
    for v, trained in enumerate(STREAM):
        seen = STREAM[: v + 1]
        for latent in seen:
            for task in seen:
                rows.append(
                    {
                        "step": float((v + 1) * 100),
                        "loop": 0.0,
                        "position": float(v),
                        "trained_task": trained,
                        "latent_task": latent,
                        "eval_task": task,
                        "success": own if latent == task else other,
                    }
                )
    return rows


def test_the_probe_pairs_own_and_other_latents_within_each_seed():
    uses_z = [Entry({"seed": str(s)}, {}, {"probe": probe_rows(0.9, 0.1)}) for s in (0, 1, 2)]
    ignores = [Entry({"seed": str(s)}, {}, {"probe": probe_rows(0.6, 0.6)}) for s in (0, 1, 2)]
    table = probe_table({"legion": uses_z, "blind": ignores})
    rows = {r[0]: r for r in table.rows}
    assert rows["legion"][1:3] == ["3", "0.90"] and rows["legion"][3].startswith("0.10")
    assert rows["legion"][4] == "0.80" and rows["blind"][4] == "0.00"
    assert rows["legion"][5] == "outside" and rows["blind"][5] == "inside the noise"
    assert probe_table({"finetune": [Entry({"seed": "0"}, {})]}) is None


def test_main_gathers_the_records_and_builds_the_mechanism_tables_and_figure(tmp_path):
    """From a gathered folder with TRIAL.diagnostics.csv and TRIAL.probe.csv beside the
    summaries (committed held-out summaries as stand-ins)."""
    import csv
    from pathlib import Path

    committed = Path(__file__).resolve().parents[1] / "results" / "quick-heldout"
    out = tmp_path / "results"
    out.mkdir()
    trials = []
    for agent in ("legion", "finetune"):
        for seed in (0, 1, 2):
            name = f"agent-{agent}_seed-{seed}"
            (out / f"{name}.json").write_text((committed / f"{agent}-seed{seed}.json").read_text())
            records = {"diagnostics": diag_rows(lambda age: 1.0 - 0.3 * age)}
            if agent == "legion":
                records["probe"] = probe_rows(0.8, 0.4)
            for kind, rows in records.items():
                with open(out / f"{name}.{kind}.csv", "w", newline="") as f:
                    w = csv.DictWriter(f, fieldnames=list(rows[0]))
                    w.writeheader()
                    w.writerows(rows)
            trials.append(
                {
                    "trial": name,
                    "settings": {"agent": agent, "seed": str(seed)},
                    "summary": f"{name}.json",
                    "records": {kind: f"{name}.{kind}.csv" for kind in records},
                }
            )
    (out / "index.json").write_text(json.dumps({"sweep": "main-cpu", "trials": trials}))
    entries = load_entries(out)
    assert {k for e in entries for k in e.extras} == {"diagnostics", "probe"}
    assert entries[0].extras["diagnostics"][0]["success"] == pytest.approx(1.0)
    exp = get_experiment("main")
    titles = [t.title for t in exp.tables(entries)]
    assert "Why old tasks are lost: the diagnostics by age" in titles
    assert "How much the policy uses z: the probe" in titles
    written = build(exp, "cpu", out, tmp_path / "docs", "legion reproduce main --build-only")
    assert (tmp_path / "docs" / "figures" / "mechanisms.png").stat().st_size > 10_000
    text = Path(written["markdown"]).read_text()
    assert "figures/mechanisms.png" in text
