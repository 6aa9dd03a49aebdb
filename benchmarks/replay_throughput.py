"""Replay buffer throughput and memory.

    .venv/bin/python benchmarks/replay_throughput.py            # full run (about a minute)
    .venv/bin/python benchmarks/replay_throughput.py --quick    # smaller, for a smoke test

Prints, as Markdown tables:

1. the resident memory of a 10M-transition buffer of the paper's 12-d observations
   (perfect memory, the authors' default), allocated and then filled with ``add_batch``;
2. for each policy holding 1M transitions of 10 tasks: ``add()`` per second (one
   transition per call, as in the training loop), ``add_batch(512)`` transitions per
   second, ``sample(512)`` per second (also into a preallocated batch) and
   ``sample_uniform(3000)`` per second, plus a save/load of the 1M buffer.
"""

from __future__ import annotations

import argparse
import gc
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from legion.replay import Batch, bytes_per_transition, load_buffer, make_buffer

OBS_DIM = 12  # the paper's observation
N_TASKS = 10


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("VmRSS not found")


def chunk(rng: np.random.Generator, n: int):
    obs = rng.standard_normal((n, OBS_DIM), dtype=np.float32)
    action = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    reward = rng.standard_normal(n, dtype=np.float32)
    next_obs = obs + 0.01
    terminal = np.zeros(n, np.bool_)
    return obs, action, reward, next_obs, terminal


def fill(buffer, total: int, rng: np.random.Generator, piece: int = 100_000) -> float:
    """Add ``total`` transitions, ``N_TASKS`` equal tasks in stream order; return seconds."""
    per_task = total // N_TASKS
    start = time.perf_counter()
    for task in range(N_TASKS):
        left = per_task
        while left:
            n = min(piece, left)
            buffer.add_batch(*chunk(rng, n), task)
            left -= n
    return time.perf_counter() - start


def memory_section(total: int) -> None:
    gc.collect()
    before = rss_bytes()
    buf = make_buffer("perfect-memory", OBS_DIM, total)
    allocated = rss_bytes()
    seconds = fill(buf, total, np.random.default_rng(0))
    filled = rss_bytes()
    print(f"### Memory: perfect-memory, {total:,} transitions, obs_dim {OBS_DIM}, action 4\n")
    print("| | value |")
    print("|---|---|")
    print(f"| bytes per transition (computed) | {bytes_per_transition(OBS_DIM, 4)} |")
    print(f"| storage when full (computed) | {buf.nbytes / 2**30:.2f} GiB |")
    print(f"| RSS delta after allocation | {(allocated - before) / 2**20:.1f} MiB |")
    print(f"| RSS delta after filling | {(filled - before) / 2**30:.2f} GiB |")
    print(f"| fill time (add_batch, 100k per call) | {seconds:.1f} s |")
    print()
    del buf
    gc.collect()


def rate(fn, n: int) -> float:
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - start)


def throughput_section(stored: int, n_add: int, n_sample: int) -> None:
    rng = np.random.default_rng(1)
    obs, action, reward, next_obs, terminal = chunk(rng, n_add)
    many = chunk(rng, 512)
    policies = [
        ("perfect-memory", {}),
        ("fifo", {}),
        ("fifo", {"capacity_tasks": 3}),
        ("reservoir", {}),
        ("balanced", {}),
    ]
    print(f"### Throughput: {stored:,} stored transitions of {N_TASKS} tasks, obs_dim {OBS_DIM}\n")
    print(
        "| policy | fill (add_batch) s | add() /s | add_batch(512) transitions/s "
        "| sample(512) /s | sample(512, out=) /s | sample_uniform(3000) /s |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, extra in policies:
        capacity = stored + (n_add + 512 * 20 if name == "perfect-memory" else 0)
        if "capacity_tasks" in extra:
            capacity = stored  # 3 tasks of stored/10 each fit easily
        buf = make_buffer(name, OBS_DIM, capacity, seed=0, **extra)
        fill_s = fill(buf, stored, np.random.default_rng(2))
        # New data of the newest task: the usual case in a lifelong stream.
        i = iter(range(n_add))

        def add_one(buf=buf, i=i):
            k = next(i)
            buf.add(obs[k], action[k], reward[k], next_obs[k], terminal[k], N_TASKS - 1)

        add_rate = rate(add_one, n_add)
        batch_rate = 512 * rate(lambda buf=buf: buf.add_batch(*many, N_TASKS - 1), 20)
        sample_rate = rate(lambda buf=buf: buf.sample(512), n_sample)
        out = Batch.allocate(512, OBS_DIM)
        out_rate = rate(lambda buf=buf, out=out: buf.sample(512, out=out), n_sample)
        uni_rate = rate(lambda buf=buf: buf.sample_uniform(3000), max(1, n_sample // 10))
        label = name + (f" (capacity_tasks={extra['capacity_tasks']})" if extra else "")
        print(
            f"| {label} | {fill_s:.2f} | {add_rate:,.0f} | {batch_rate:,.0f} "
            f"| {sample_rate:,.0f} | {out_rate:,.0f} | {uni_rate:,.0f} |"
        )
        if name == "reservoir":
            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / "replay.npz"
                t0 = time.perf_counter()
                buf.save(path)
                t1 = time.perf_counter()
                load_buffer(path)
                t2 = time.perf_counter()
                size = path.stat().st_size
            saved = (size / 2**20, t1 - t0, t2 - t1)
        del buf
        gc.collect()
    print()
    print(
        f"save/load of the reservoir buffer: {saved[0]:.0f} MiB file, "
        f"save {saved[1]:.2f} s, load {saved[2]:.2f} s"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller sizes (smoke test)")
    args = parser.parse_args()
    big, stored, n_add, n_sample = (10_000_000, 1_000_000, 20_000, 2_000)
    if args.quick:
        big, stored, n_add, n_sample = (200_000, 100_000, 2_000, 200)
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}\n")
    memory_section(big)
    throughput_section(stored, n_add, n_sample)


if __name__ == "__main__":
    main()
