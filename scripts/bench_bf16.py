"""fp32 vs bf16-autocast seconds per training iteration of each stage, measured side by side.

Times the three training steps (skill extraction, skill enhancement, policy) on random data of
the real shapes, at the quick start's size (2 x 128) and the paper's (6 x 256, MT10 batches), in
one process, alternating fp32 and bf16 rounds so that a busy machine slows both alike.

With --learn DATA_DIR it instead trains the quick start's skill model on that data for --learn-steps
extraction steps twice from the same initialisation and batches, once in fp32 and once under bf16
autocast, and prints the action MSE on a fixed set of windows as training goes (learning not worse).

Run:  python scripts/bench_bf16.py [--rounds 3] [--steps 5] [--threads 2]
      python scripts/bench_bf16.py --learn data --learn-steps 600 --threads 1
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import asdict
from types import SimpleNamespace

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402
import torch  # noqa: E402

import extract_skills as es  # noqa: E402
import goskill_env as genv  # noqa: E402
import goskill_run as gr  # noqa: E402
import goskill_utils as gu  # noqa: E402
import train_policy as tp  # noqa: E402

SIZES = {  # name: (layers, width, heads, encoder hidden, policy context K, prompt K*)
    "quick start (2 x 128)": (2, 128, 4, 128, 10, 5),
    "paper (6 x 256)": (6, 256, 8, 256, 20, 10),
}
N_TASKS = 10  # MT10: extraction batch 10 x 16 windows, policy batch 10 x 8 sequences

# the skill-model layout these measurements were made with (docs/results.md): the gradient codebook, separate
# embeddings, no input LayerNorm, PyTorch's init (SkillModelConfig's defaults are the official layout now)
LAYOUT = dict(codebook="grad", decoder_embedding="separate", decoder_input_ln=False, init="torch")


def build(size, gen, n_tasks: int = N_TASKS):
    layers, width, heads, hidden, K, K_star = size
    rng = np.random.default_rng(0)
    tasks = [f"t{i}" for i in range(n_tasks)]
    raw = {
        t: {
            "observations": rng.normal(size=(4, gu.EPISODE_LEN + 1, gu.OBS_DIM)).astype(np.float32),
            "actions": rng.uniform(-1, 1, (4, gu.EPISODE_LEN, gu.ACT_DIM)).astype(np.float32),
            "rewards": rng.uniform(0, 10, (4, gu.EPISODE_LEN)).astype(np.float32),
        }
        for t in tasks
    }
    mean, std, act_std = gu.pooled_stats(raw)
    model = es.SkillModel(
        es.SkillModelConfig(n_layers=layers, n_heads=heads, d_model=width, encoder_hidden=hidden, **LAYOUT)
    )
    model.set_normalization(mean, std, act_std)
    data = es.EpisodeData(raw, tasks, mean, std, "cpu")
    args = SimpleNamespace(  # every stage-2 and stage-3 default, then the sizes measured here
        **{
            **asdict(es.Args()),
            **asdict(tp.Args()),
            **dict(
                lr=3e-4,
                weight_decay=1e-4,
                warmup_steps=10,
                grad_clip=1.0,
                vq_alpha=0.25,
                no_resampling=False,
                batch_per_task=8,
                focal_gamma=2.0,
                policy="go-skill",
                n_layers=layers,
                n_heads=heads,
                d_model=width,
                dropout=0.1,
                context_len=K,
                prompt_len=K_star,
            ),
        }
    )
    starts = torch.arange(0, gu.EPISODE_LEN - 10 + 1)
    labels, _ = es.label_skills(model, data.obs, data.act, starts, normalized=True)
    index = es.build_skill_index(labels, starts)
    seqs = {t: tp.build_sequences("go-skill", raw[t], model, mean, std, 1000.0, 10) for t in tasks}
    table = tp.token_table_of(model)
    sampler = tp.SequenceSampler(seqs, tp.make_prompts(seqs, K_star, 5, table), K, True, "cpu", table)
    policy = tp.build_policy(args, model, gu.OBS_DIM, 50, n_tasks)
    opt_s, _ = gr.make_optimizer(model, args)
    opt_p, sched_p = gr.make_optimizer(policy, args)
    dec_params = [p for n, p in model.named_parameters() if not n.startswith(("goal_encoder.", "vq."))]
    opt_d = torch.optim.AdamW(dec_params, lr=3e-4)

    def extraction(amp):
        o, a = data.windows(*data.sample_per_task(16, 10, gen), 10)
        with amp:
            pred, _, vq_loss, _ = model(o, a, 0.25)
            loss = es.action_mse(pred, a).mean() + vq_loss
        opt_s.zero_grad()
        loss.backward()
        opt_s.step()

    steps = {
        "extraction": extraction,
        "enhancement": lambda amp: es.enhancement_step(
            model, opt_d, dec_params, data, index, n_tasks * 16, args, gen, amp
        ),
        "policy": lambda amp: tp.policy_step(policy, opt_p, sched_p, sampler, args, gen, amp),
    }
    return model, policy, steps


def learning_curves(data_dir: str, n_steps: int) -> None:
    """Extraction in fp32 and in bf16 from the same init and batches: held-out action MSE every n_steps / 6."""
    tasks = genv.resolve_tasks("mt10")
    raw = gu.load_datasets(data_dir, tasks)
    mean, std, act_std = gu.pooled_stats(raw)
    data = es.EpisodeData(raw, tasks, mean, std, "cpu")
    eval_windows = data.windows(*data.sample_per_task(64, 10, torch.Generator().manual_seed(123)), 10)
    args = SimpleNamespace(lr=3e-4, weight_decay=1e-4, warmup_steps=200, grad_clip=1.0)
    curves = {}
    for mode in ("fp32", "bf16"):
        torch.manual_seed(1)
        model = es.SkillModel(es.SkillModelConfig(n_layers=2, n_heads=4, d_model=128, encoder_hidden=128, **LAYOUT))
        model.set_normalization(mean, std, act_std)
        opt, sched = gr.make_optimizer(model, args)
        gen = torch.Generator().manual_seed(1)
        amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16")
        curves[mode], t0 = [], time.perf_counter()
        for step in range(n_steps + 1):
            if step % max(1, n_steps // 6) == 0 or step == n_steps:
                model.eval()
                with torch.no_grad():  # continuous goals (no codebook yet): the decoder's fit, in fp32
                    o, a = eval_windows
                    curves[mode].append((step, float(es.action_mse(model(o, a, 0.25, quantize=False)[0], a).mean())))
                model.train()
            if step == n_steps:
                break
            o, a = data.windows(*data.sample_per_task(16, 10, gen), 10)
            with amp:
                pred = model(o, a, 0.25, quantize=False)[0]
                loss = es.action_mse(pred, a).mean()
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
        print(f"{mode}: {n_steps} steps in {time.perf_counter() - t0:.0f}s", flush=True)
    print("| step | fp32 held-out action MSE | bf16 held-out action MSE |\n|---|---|---|")
    for (step, f), (_, b) in zip(curves["fp32"], curves["bf16"]):
        print(f"| {step} | {f:.4f} | {b:.4f} |")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--learn", default=None, help="data folder: compare fp32 and bf16 learning curves instead")
    p.add_argument("--learn-steps", type=int, default=600)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.learn:
        return learning_curves(a.learn, a.learn_steps)
    print(f"native bf16 on this CPU: {gu.native_bf16(torch.device('cpu'))}; {a.threads} threads")
    print("| size | stage | fp32 s/iter | bf16 s/iter | speed-up |\n|---|---|---|---|---|")
    for name, size in SIZES.items():
        gen = torch.Generator().manual_seed(0)
        model, policy, steps = build(size, gen)
        for stage, fn in steps.items():
            times = {"fp32": [], "bf16": []}
            for mode in ("fp32", "bf16"):  # warm-up
                fn(torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16"))
            for _ in range(a.rounds):
                for mode in ("fp32", "bf16"):
                    amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=mode == "bf16")
                    t0 = time.perf_counter()
                    for _ in range(a.steps):
                        fn(amp)
                    times[mode].append((time.perf_counter() - t0) / a.steps)
            f, b = np.median(times["fp32"]), np.median(times["bf16"])
            print(f"| {name} | {stage} | {f:.3f} | {b:.3f} | {f / b:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
