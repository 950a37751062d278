"""Two ways to fit more iterations on a CPU, measured side by side: torch.compile, and larger batches.

Times the three training steps (skill extraction, skill enhancement, policy) on random data of the real
shapes at the quick start's size (scripts/bench_bf16.py builds them), in one process, alternating the two
variants round by round so that a busy machine slows both alike:

  --compare compile  eager vs `torch.compile(step)` (inductor, the default mode; the compile time is printed
                     apart and not counted in the per-iteration figures)
  --compare batch    the quick start's batches vs twice as large (twice the tasks at the same batch per task),
                     as seconds per *sample*: a step of the double batch against two steps of the single one
                     (whether the learning is the same at half the steps is not measured here)

  --compare sac-matmul  collect_sac.SAC's update at batch 256 under `torch.set_float32_matmul_precision`
                     `highest` vs `medium` (updates per second), and whether 20 updates from one start give
                     bit-identical actors (docs/data.md, "SAC speed")

Run:  python scripts/bench_speed.py --compare compile [--rounds 5] [--steps 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from scripts.bench_bf16 import SIZES, build  # noqa: E402


def rounds(fns: dict, n_rounds: int, n_steps: int) -> dict:
    """Median seconds per call of each function, the functions taking turns round by round."""
    times = {k: [] for k in fns}
    for _ in range(n_rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(n_steps):
                fn()
            times[k].append((time.perf_counter() - t0) / n_steps)
    return {k: float(np.median(v)) for k, v in times.items()}


def compare_compile(a) -> None:
    print("| stage | eager s/iter | compiled s/iter | speed-up | compile time (s) |\n|---|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    _, _, steps = build(SIZES["quick start (2 x 128)"], gen)
    amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=False)  # fp32: this project's CPU default here
    for stage, fn in steps.items():
        eager = lambda fn=fn: fn(amp)
        compiled_fn = torch.compile(fn)
        t0 = time.perf_counter()
        compiled_fn(amp), compiled_fn(amp)  # compiles (and recompiles once shapes settle)
        t_compile = time.perf_counter() - t0
        compiled = lambda f=compiled_fn: f(amp)
        eager()
        med = rounds({"eager": eager, "compiled": compiled}, a.rounds, a.steps)
        e, c = med["eager"], med["compiled"]
        print(f"| {stage} | {e:.4f} | {c:.4f} | {e / c:.2f}x | {t_compile:.0f} |", flush=True)


def compare_batch(a) -> None:
    print("| stage | batch x1: s per 2 steps | batch x2: s per step | samples/s gain |\n|---|---|---|---|")
    amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=False)
    # bench_bf16.build batches 16 windows / 8 sequences per task: twice the tasks doubles every batch
    steps = {mult: build(SIZES["quick start (2 x 128)"], torch.Generator().manual_seed(0), n_tasks=10 * mult)[2]
             for mult in (1, 2)}  # fmt: skip
    for stage in steps[1]:
        one, two = steps[1][stage], steps[2][stage]
        one(amp), two(amp)
        med = rounds({"x1": lambda f=one: (f(amp), f(amp)), "x2": lambda f=two: f(amp)}, a.rounds, a.steps)
        print(f"| {stage} | {med['x1']:.4f} | {med['x2']:.4f} | {med['x1'] / med['x2']:.2f}x |", flush=True)


def compare_sac_matmul(a) -> None:
    import collect_sac as cs

    def agent_and_batch(seed: int):
        torch.manual_seed(seed)
        g = torch.Generator().manual_seed(seed)
        batch = (torch.randn(256, 39, generator=g), torch.rand(256, 4, generator=g) * 2 - 1,
                 torch.randn(256, generator=g), torch.zeros(256), torch.randn(256, 39, generator=g))  # fmt: skip
        return cs.SAC(cs.Args(), torch.device("cpu")), batch

    actors = {}
    for prec in ("highest", "medium"):  # the same start and batches: do the two precisions differ at all?
        torch.set_float32_matmul_precision(prec)
        agent, batch = agent_and_batch(0)
        for step in range(20):
            agent.update(*batch, step)
        actors[prec] = torch.cat([w.detach().flatten() for w in agent.actor.parameters()])
    agent, batch = agent_and_batch(1)
    counter = iter(range(10**9))

    def update_under(prec):
        torch.set_float32_matmul_precision(prec)
        agent.update(*batch, next(counter))

    med = rounds({p: lambda p=p: update_under(p) for p in ("highest", "medium")}, a.rounds, a.steps)
    diff = (actors["highest"] - actors["medium"]).abs().max().item()
    print("| highest updates/s | medium updates/s | medium / highest | max abs actor difference after 20 updates |")
    print(f"|---|---|---|---|\n| {1 / med['highest']:.1f} | {1 / med['medium']:.1f} | "
          f"{med['highest'] / med['medium']:.2f}x | {diff:.3g} |")  # fmt: skip


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--compare", choices=("compile", "batch", "sac-matmul"), default="compile")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} thread(s), fp32, the quick start's size (2 x 128)")
    {"compile": compare_compile, "batch": compare_batch, "sac-matmul": compare_sac_matmul}[a.compare](a)


if __name__ == "__main__":
    main()
