"""Learner throughput: SAC updates/s, end-to-end env steps/s, and Stable-Baselines3's SAC.

Prints, for the given network sizes and batch sizes, in one run on one machine:

* the machine's measured matrix-multiply peak (fp32 and bf16, 2048² GEMM);
* updates/s of LEGION's SAC update, fp32 and bf16 autocast, its FLOPs and the fraction of the
  measured peak it reaches (``bf16``: with the weight copies made once per update,
  ``sac.bf16_weight_copies``; ``bf16-casts``: with autocast's own casts only);
* end-to-end env steps/s of the lifelong training loop at one update per env step, and the
  share of the loop's time spent outside the update (acting, environment, replay, bookkeeping);
* the same loop in Stable-Baselines3 (``pip install stable-baselines3==2.9.2``; skipped with a
  note when it is not installed) with the same network sizes and batch size;
* with ``--compiles default reduce-overhead``, the same for the update through
  :func:`torch.compile` (``sac.compile``; ``reduce-overhead`` captures CUDA graphs), timed
  after the compilation;
* with ``--recipes``, instead: each learner recipe (``legion.train.recipes``) at the CPU
  (``quick``) and the paper's sizes, updates/s and end-to-end env steps/s (at the recipe's own
  updates per env step), side by side with ``plain`` in the same run.

    python benchmarks/learner_throughput.py [--hidden 300 --layers 4] [--batches 128 512]
        [--device cuda] [--gathers host device] [--compiles off default reduce-overhead]
    python benchmarks/learner_throughput.py --recipes plain layernorm simba crossq utd2-resets
    python benchmarks/learner_throughput.py --updates-only --precisions fp32 bf16 bf16-casts
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
import time
import warnings

import torch

from legion.agents.sac import COMPILE_MODES, SAC, SACConfig
from legion.replay import TorchBatch


def sync(device: str) -> None:
    """Wait for the device's queued work (a no-op on the CPU), so that timings are real."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def gemm_peak(dtype: torch.dtype, device: str = "cpu", n: int = 2048, repeats: int = 10) -> float:
    """The fastest of ``repeats`` n×n matrix products, in GFLOP/s (after three warm ones)."""
    a = torch.randn(n, n).to(device=device, dtype=dtype)
    b = torch.randn(n, n).to(device=device, dtype=dtype)
    for _ in range(3):
        a @ b
    sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        sync(device)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times) / 1e9


#: Updates before timing starts: a compiled update compiles on the first and captures its
#: CUDA graphs on the next ones.
WARM_UPDATES = 5


def updates_per_s(cfg: SACConfig, seconds: float, device: str = "cpu") -> float:
    torch.manual_seed(0)
    sac = SAC(12, 4, 0, 10, cfg, device=device)
    b = cfg.batch_size
    g = torch.Generator().manual_seed(0)
    fields = dict(
        obs=torch.randn(b, 12, generator=g),
        action=torch.rand(b, 4, generator=g) * 2 - 1,
        reward=torch.rand(b, generator=g) * 10,
        next_obs=torch.randn(b, 12, generator=g),
        terminal=torch.zeros(b, dtype=torch.bool),
        task=torch.randint(0, 10, (b,), generator=g, dtype=torch.int32),
    )
    batch = TorchBatch(**{k: v.to(device) for k, v in fields.items()})
    for _ in range(WARM_UPDATES):  # compiled: compiles, then records its CUDA graphs
        sac.update(batch)
    sync(device)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        sac.update(batch)
        n += 1
    sync(device)
    return n / (time.perf_counter() - t0)


def legion_env_steps_per_s(
    cfg: SACConfig, steps: int, device: str = "cpu", extra: tuple[str, ...] = ()
) -> tuple[float, float | None]:
    """The loop's env steps per second, and the share of its time spent outside the update.

    The share is ``1 - (time inside the updates) / (wall time)`` over the same timed steps:
    acting, the environment, replay writes and the loop's bookkeeping. On a GPU the update
    returns before its kernels finish, so the share is reported only on the CPU.
    """
    from legion.train.config import resolve_config
    from legion.train.lifelong import Learner

    warm = max(cfg.batch_size, 200)
    over = [
        "agent=sac",
        "stream=reach",
        f"steps_per_task={warm + steps}",
        f"warmup_steps={warm}",
        f"eval_every={10 * (warm + steps)}",
        "eval_layouts=1",
        "checkpoint_every=0",
        f"log_every={steps}",
        "progress=false",
        "tensorboard=false",
        f"sac.hidden={cfg.hidden}",
        f"sac.layers={cfg.layers}",
        f"sac.style={cfg.style}",
        f"sac.batch_size={cfg.batch_size}",
        f"sac.bf16={cfg.bf16}",
        f"sac.bf16_weight_copies={cfg.bf16_weight_copies}",
        f"sac.compile={cfg.compile}",
        f"device={device}",
        *extra,
    ]
    with tempfile.TemporaryDirectory() as d:
        learner = Learner(resolve_config("smoke", over), f"{d}/run")
        learner.run.log = lambda message: None  # quiet
        t = {"updates": 0, "inside": 0.0}
        orig = learner._update

        def timed_update():
            t["updates"] += 1
            if t["updates"] == WARM_UPDATES + 1:
                t["start"] = time.perf_counter()
                t["step0"] = learner.pos.global_step
            t0 = time.perf_counter()
            orig()
            t["end"] = time.perf_counter()
            if t["updates"] > WARM_UPDATES:
                t["inside"] += t["end"] - t0
            t["step1"] = learner.pos.global_step

        learner._update = timed_update
        learner.train()
    wall = t["end"] - t["start"]
    outside = 1 - t["inside"] / wall if device == "cpu" else None
    return (t["step1"] - t["step0"]) / wall, outside


def sb3_env_steps_per_s(cfg: SACConfig, steps: int) -> float | None:
    try:
        from stable_baselines3 import SAC as SB3SAC
    except ImportError:
        return None
    from legion.tasks import TaskEnv

    env = TaskEnv("reach", obs_layout="paper12", seed=0)
    warm = max(cfg.batch_size, 200)
    model = SB3SAC(
        "MlpPolicy",
        env,
        batch_size=cfg.batch_size,
        learning_starts=warm,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs={"net_arch": [cfg.hidden] * cfg.layers},
        device="cpu",
        seed=0,
        verbose=0,
    )
    model.learn(total_timesteps=warm + 20)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hidden", type=int, default=300)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--style", default="paper")
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 512])
    ap.add_argument("--seconds", type=float, default=8.0, help="per update measurement")
    ap.add_argument("--steps", type=int, default=600, help="env steps per end-to-end run")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument(
        "--gathers",
        nargs="+",
        default=["auto"],
        help="replay.gather values of the end-to-end loop (host, device: legion.replay.device)",
    )
    ap.add_argument(
        "--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16", "bf16-casts"]
    )
    ap.add_argument(
        "--compiles",
        nargs="+",
        default=["off"],
        choices=list(COMPILE_MODES),
        help="sac.compile values (torch.compile modes; reduce-overhead: CUDA graphs)",
    )
    ap.add_argument(
        "--updates-only", action="store_true", help="time the update alone (no loop, no SB3)"
    )
    ap.add_argument("--recipes", nargs="+", help="compare these recipes instead")
    ap.add_argument("--sizes", nargs="+", default=["quick", "paper"], help="with --recipes")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    if args.recipes:
        recipe_table(args)
        return
    threads = torch.get_num_threads()
    dev = args.device
    if dev == "cpu" and args.compiles != ["off"]:
        # compile in this process: a pool of compile workers would share the measured cores
        torch._inductor.config.compile_threads = 1
    configs = {}
    for batch, precision, compile_mode in itertools.product(
        args.batches, args.precisions, args.compiles
    ):
        if compile_mode != "off" and precision == "bf16-casts":
            continue  # a compiled update has no weight copies: the same as bf16
        configs[batch, precision, compile_mode] = SACConfig(
            hidden=args.hidden,
            layers=args.layers,
            style=args.style,
            batch_size=batch,
            bf16=precision != "fp32",
            bf16_weight_copies=precision == "bf16",
            compile=compile_mode,
        )
    # every round measures the GEMM peaks and then each configuration in turn, and each number
    # is the median over rounds: a drift of the machine's speed reaches all of them alike
    peaks: dict[torch.dtype, list[float]] = {torch.float32: [], torch.bfloat16: []}
    rounds: dict[tuple, list[float]] = {key: [] for key in configs}
    for _ in range(args.repeats):
        for dtype, values in peaks.items():
            values.append(gemm_peak(dtype, dev))
        for key, cfg in configs.items():
            rounds[key].append(updates_per_s(cfg, args.seconds, dev))
    p32, p16 = (statistics.median(peaks[d]) for d in (torch.float32, torch.bfloat16))
    where = torch.cuda.get_device_name() if dev.startswith("cuda") else f"threads {threads}"
    span = {d: f"{min(v):.0f}-{max(v):.0f}" for d, v in peaks.items()}
    print(
        f"{where}; measured GEMM peak (median of {args.repeats} rounds): fp32 {p32:.0f} GFLOP/s "
        f"(rounds {span[torch.float32]}), bf16 {p16:.0f} GFLOP/s (rounds {span[torch.bfloat16]})"
    )
    print()
    head = (
        f"{'batch':>6} {'precision':>10} {'compile':>15} {'updates/s':>10} {'GFLOP/upd':>10} "
        f"{'GFLOP/s':>8} {'% peak':>7} {'gather':>7} {'LEGION env-steps/s':>19} "
        f"{'outside update':>15} {'SB3 env-steps/s':>16} {'ratio':>6}"
    )
    print(head)
    for (batch, precision, compile_mode), cfg in configs.items():
        bf16 = cfg.bf16
        ups = statistics.median(rounds[batch, precision, compile_mode])
        flops = SAC(12, 4, 0, 10, cfg).update_flops(batch) / 1e9
        peak = p16 if bf16 else p32
        eager_fp32 = not bf16 and compile_mode == "off"
        with_sb3 = eager_fp32 and dev == "cpu" and not args.updates_only
        sb3 = sb3_env_steps_per_s(cfg, args.steps) if with_sb3 else None
        sb3_txt = f"{sb3:16.1f}" if sb3 else f"{'-':>16}"
        for gather in ["-"] if args.updates_only else args.gathers:
            e2e, outside = None, None
            if not args.updates_only:
                runs = [
                    legion_env_steps_per_s(cfg, args.steps, dev, (f"replay.gather={gather}",))
                    for _ in range(args.repeats)
                ]
                e2e = statistics.median(rate for rate, _ in runs)
                if runs[0][1] is not None:
                    outside = statistics.median(share for _, share in runs)
            ratio = f"{e2e / sb3:6.2f}" if e2e and sb3 else f"{'-':>6}"
            e2e_txt = f"{e2e:>19.1f}" if e2e else f"{'-':>19}"
            out_txt = f"{100 * outside:>14.1f}%" if outside is not None else f"{'-':>15}"
            print(
                f"{batch:>6} {precision:>10} {compile_mode:>15} {ups:>10.1f} {flops:>10.2f} "
                f"{ups * flops:>8.0f} {100 * ups * flops / peak:>6.0f}% {gather:>7} "
                f"{e2e_txt} {out_txt} {sb3_txt} {ratio}"
            )
    print()
    print(f"networks: actor and twin critics {args.layers}x{args.hidden} ({args.style})")
    from legion.train.provenance import cpu_model

    print(f"machine: {cpu_model()}, torch {torch.__version__}")
    print("reproduce: python " + " ".join(sys.argv))


def recipe_table(args: argparse.Namespace) -> None:
    """Each recipe at each preset's network sizes, against ``plain`` in the same run."""
    from legion.train.config import resolve_config
    from legion.train.provenance import cpu_model

    print(f"threads {torch.get_num_threads()}, device {args.device}")
    print(f"{'size':>6} {'recipe':>12} {'updates/s':>10} {'upd/step':>9} {'env-steps/s':>12} "
          f"{'vs plain':>9}")  # fmt: skip
    for size in args.sizes:
        base = None
        for recipe in ["plain"] + [r for r in args.recipes if r != "plain"]:
            cfg = resolve_config(size, [f"recipe={recipe}"])
            ups = statistics.median(
                updates_per_s(cfg.sac, args.seconds, args.device) for _ in range(args.repeats)
            )
            extra = (f"recipe={recipe}", f"updates_per_step={cfg.updates_per_step}")
            e2e = statistics.median(
                legion_env_steps_per_s(cfg.sac, args.steps, args.device, extra)[0]
                for _ in range(args.repeats)
            )
            base = base or e2e
            print(
                f"{size:>6} {recipe:>12} {ups:>10.1f} {cfg.updates_per_step:>9g} {e2e:>12.1f} "
                f"{e2e / base:>9.2f}"
            )
    print()
    print(f"machine: {cpu_model()}, torch {torch.__version__}")
    print("reproduce: python " + " ".join(sys.argv))


if __name__ == "__main__":
    main()
