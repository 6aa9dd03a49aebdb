"""Report statistics: rliable's per-resample metrics against LEGION's equal ones.

A report's comparison tables bootstrap P(X > Y) and the IQM thousands of times (rliable's
stratified bootstrap, ``legion.metrics.statistics``). rliable computes P(X > Y) task by task
through ``scipy.stats.mannwhitneyu`` and the IQM through ``scipy.stats.trim_mean``; LEGION
passes rliable's bootstrap its own functions of the same values
(:func:`~legion.metrics.statistics.improvement_probability`,
:func:`~legion.metrics.statistics.interquartile_mean`). This times both, alternating, on a
committed experiment's scores and on that experiment's whole report build, checks that both
give the same numbers, and prints a table and the command that reproduces it.

    python benchmarks/report_statistics.py [--experiment main] [--repeats 2]
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from legion.metrics import statistics as stats
from legion.reproduce.build import build, collect
from legion.reproduce.experiments import get_experiment

REPO = Path(__file__).resolve().parents[1]


@contextlib.contextmanager
def metrics_of(which: str) -> Iterator[None]:
    """Inside the block, the bootstrap calls rliable's metrics (``"rliable"``) or LEGION's
    (``"legion"``)."""
    from rliable import metrics

    saved = stats.improvement_probability, stats.interquartile_mean
    if which == "rliable":
        stats.improvement_probability = metrics.probability_of_improvement
        stats.interquartile_mean = metrics.aggregate_iqm
    try:
        yield
    finally:
        stats.improvement_probability, stats.interquartile_mean = saved


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def cpu_model() -> str:
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="main", help="a committed cpu-scale experiment")
    ap.add_argument("--repeats", type=int, default=2, help="alternating rounds of each")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    results = REPO / "results" / "reproduce" / f"{args.experiment}-cpu"
    exp = get_experiment(args.experiment)
    entries = collect(exp, "cpu", results)
    finals: dict[str, list[list[float]]] = {}
    for e in entries:
        finals.setdefault(e.agent, []).append(list(e.summary["metrics"]["final_success"].values()))
    methods = sorted(finals, key=lambda k: -len(finals[k]))[:2]
    x, y = (np.asarray(finals[m], dtype=float) for m in methods)

    cases: dict[str, Callable[[], object]] = {
        f"P(X>Y) {x.shape[0]}x{x.shape[1]} vs {y.shape[0]}x{y.shape[1]}, "
        f"{stats.DEFAULT_REPS:,} resamples": lambda: stats.probability_of_improvement(x, y),
        f"mean and IQM {x.shape[0]}x{x.shape[1]}, {stats.DEFAULT_REPS:,} resamples": lambda: (
            stats.interval_estimates({"x": x})
        ),
    }
    with tempfile.TemporaryDirectory() as tmp:
        cases[f"legion reproduce {args.experiment} --build-only"] = lambda: Path(
            build(exp, "cpu", results, Path(tmp), "bench")["tables"]
        ).read_bytes()
        rows = []
        for name, fn in cases.items():
            times: dict[str, list[float]] = {"rliable": [], "legion": []}
            outs: dict[str, object] = {}
            for _ in range(args.repeats):
                for which in ("rliable", "legion"):
                    with metrics_of(which):
                        t, outs[which] = timed(fn)
                    times[which].append(t)
            r, ours = statistics.median(times["rliable"]), statistics.median(times["legion"])
            same = "yes" if outs["rliable"] == outs["legion"] else "NO"
            rows.append([name, f"{r:.3f}", f"{ours:.3f}", f"{r / ours:.1f}", same])

    load = os.getloadavg()[0]
    header = ["case", "rliable s", "legion s", "speed-up", "same result"]
    print(f"{header[0]:<52}{header[1]:>11}{header[2]:>10}{header[3]:>10}{header[4]:>13}")
    for row in rows:
        print(f"{row[0]:<52}{row[1]:>11}{row[2]:>10}{row[3]:>10}{row[4]:>13}")
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    facts = (
        f"{cpu_model()}, {os.cpu_count()} CPUs, 1-minute load {load:.2f}, "
        f"medians of {args.repeats} alternating rounds, {when}"
    )
    print(f"\n{facts}\nreproduce: python {' '.join(sys.argv)}")


if __name__ == "__main__":
    main()
