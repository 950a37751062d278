"""Semantic mutants: does the test suite catch broken learning?

Each mutant is one small edit to a temporary copy of the repository that keeps the code running but breaks
the method (the decoder ignores its skill, the return-to-go never drops, ...). For each, the tests that
should catch it run on the mutated copy (`pytest -x`, a fresh pytest session, so no fixture built by the
unmutated code is reused); the mutant is killed when a test fails, and the report names that test. A mutant
marked `neutral` is one that does not change behaviour at test scale, kept in the list with the measured
evidence in its note; every other survivor makes this script exit 1.

    python scripts/mutants.py                 # all mutants, one after another (about 3 min)
    python scripts/mutants.py --only decoder-ignores-skill rtg-never-decremented
    python scripts/mutants.py --list

Writes mutants.json (name, status, the killing test, seconds) in --output-dir. Not part of CI (it is long).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SKIP = {".git", ".venv", "data", "bench", "checkpoints", "results", "runs", "__pycache__", ".pytest_cache"}


@dataclass
class Mutant:
    name: str
    file: str
    old: str  # must occur exactly once in `file`
    new: str
    tests: list[str]  # pytest node ids that should catch it
    neutral: str = ""  # non-empty: the bug does not change behaviour at test scale (the evidence)


T_POL, T_SKL, T_LRN = "tests/test_policy_eval.py", "tests/test_skills.py", "tests/test_learning.py"
T_PROT, T_SAC = "tests/test_protocol.py", "tests/test_sac.py"
MUTANTS = [
    # ---- the skill model (extract_skills.py)
    Mutant(
        "decoder-ignores-skill",
        "extract_skills.py",
        "tokens = torch.cat([self.embed_skill(skill)[:, None], steps], 1)",
        "tokens = torch.cat([self.embed_skill(torch.zeros_like(skill))[:, None], steps], 1)",
        [f"{T_LRN}::test_decoder_uses_the_skill"],
    ),
    Mutant(
        "straight-through-passes-no-gradient",
        "extract_skills.py",
        "z_q = z + (e - z).detach()",
        "z_q = e.detach() + 0 * z",
        [f"{T_SKL}::test_vq_straight_through_gradient_reaches_z"],
    ),
    Mutant(
        "commitment-term-dropped",
        "extract_skills.py",
        "+ alpha * (z - e.detach()).pow(2).sum(-1).mean()",
        "+ 0 * alpha * (z - e.detach()).pow(2).sum(-1).mean()",
        [f"{T_SKL}::test_vq_loss_is_eq3_on_hand_example", f"{T_SKL}::test_vq_loss_terms_reach_only_their_side"],
    ),
    Mutant(
        "reached-goal-from-the-wrong-state",
        "extract_skills.py",
        "return self.goal_encoder(obs_n - obs_n[:, :1])",
        "return self.goal_encoder(obs_n - obs_n[:, -1:])",
        [f"{T_SKL}::test_goals_are_against_the_window_start"],
    ),
    Mutant(
        "skill-goal-one-step-short",  # z_{t,H-1} quantised instead of z_{t,H}
        "extract_skills.py",
        "return self.goal_encoder(obs_n[:, -1].float() - obs_n[:, 0].float())",
        "return self.goal_encoder(obs_n[:, -2].float() - obs_n[:, 0].float())",
        [f"{T_SKL}::test_goals_are_against_the_window_start"],
    ),
    Mutant(
        "window-actions-shifted-by-one",
        "goskill_utils.py",
        "return self.obs[ep[:, None], t[:, None] + ar], self.act[ep[:, None], t[:, None] + ar[:-1]]",
        "return self.obs[ep[:, None], t[:, None] + ar], self.act[ep[:, None], (t[:, None] + ar[1:]).clamp_max(499)]",
        [f"{T_SKL}::test_window_sampler_and_labels_agree_with_the_training_step"],
    ),
    Mutant(
        "resampling-draws-windows-uniformly",
        "extract_skills.py",
        "return offsets[c] + (torch.rand(batch, generator=gen, device=counts.device) * counts[c]).long()",
        "return torch.randint(0, int(counts.sum()), (batch,), generator=gen, device=counts.device)",
        [f"{T_SKL}::test_uniform_resampling_balances_imbalanced_classes"],
    ),
    Mutant(
        "enhancement-trains-the-encoder",
        "extract_skills.py",
        "        p.requires_grad_(False)\n    model.vq.update_ema = False",
        "        pass\n    model.vq.update_ema = False",
        [f"{T_SKL}::test_enhancement_keeps_encoder_and_codebook_and_one_skill_set"],
    ),
    Mutant(
        "kmeans-centres-never-used",
        "extract_skills.py",
        "self.set_codes(centres, share * batch)  # EMA counts: goals per batch",
        "pass  # self.set_codes(centres, share * batch)",
        [f"{T_PROT}::test_dead_codes_are_reseeded_with_goal_embeddings"],
    ),
    Mutant(
        "dead-codes-never-reseeded",
        "extract_skills.py",
        "            args.reseed_every > 0\n            and since > 0",
        "            args.reseed_every < 0\n            and since > 0",
        [f"{T_PROT}::test_dead_codes_are_reseeded_with_goal_embeddings"],
    ),
    # ---- the policy (train_policy.py)
    Mutant(
        "returns-so-far-instead-of-to-go",
        "train_policy.py",
        "tail = np.cumsum(rewards[:, ::-1], axis=1, dtype=np.float64)[:, ::-1]",
        "tail = np.cumsum(rewards, axis=1, dtype=np.float64)",
        [f"{T_POL}::test_returns_to_go_at_decision_points"],
    ),
    Mutant(
        "focal-weight-dropped",
        "train_policy.py",
        "return -((1 - logp.exp()) ** gamma) * logp",
        "return -logp",
        [f"{T_POL}::test_focal_loss_gamma2_by_hand"],
    ),
    Mutant(
        "phase-offsets-ignored",
        "train_policy.py",
        "off = torch.randint(0, self.n_offsets, (B,), generator=gen, device=dev)",
        "off = torch.zeros(B, dtype=torch.long, device=dev)",
        [f"{T_PROT}::test_phase_augmented_sampler_produces_every_offset"],
    ),
    Mutant(
        "prompt-from-the-worst-episodes",
        "train_policy.py",
        'best = torch.argsort(s["returns"], descending=True)[:top]',
        'best = torch.argsort(s["returns"], descending=False)[:top]',
        [f"{T_PROT}::test_prompts_are_the_tails_of_the_top_episodes"],
    ),
    Mutant(
        "padding-counted-in-the-loss",
        "train_policy.py",
        "loss = (policy_loss(model, pred, target, gamma) * mask).sum() / mask.sum()",
        "loss = policy_loss(model, pred, target, gamma).mean()",
        [f"{T_PROT}::test_policy_loss_ignores_padding"],
    ),
    Mutant(
        "bc-sees-shuffled-states",
        "train_policy.py",
        "return torch.tanh(self.net(hist[1]))  # states [B, L, S] -> actions [B, L, A]",
        "return torch.tanh(self.net(hist[1][torch.randperm(len(hist[1]))] if self.training else hist[1]))",
        [f"{T_LRN}::test_bc_fits_the_data_better_than_the_mean_action"],
    ),
    # ---- data collection (collect_sac.py)
    Mutant(
        "td-target-ignores-done",
        "collect_sac.py",
        "return rew + (1 - done) * self.args.gamma * min_q_next",
        "return rew + self.args.gamma * min_q_next",
        [f"{T_SAC}::test_td_target_by_hand_on_two_transitions"],
    ),
    Mutant(
        "td-target-drops-the-entropy-term",
        "collect_sac.py",
        "min_q_next = self.qf_target(next_obs, next_a).min(0).values - self.alpha * next_logp",
        "min_q_next = self.qf_target(next_obs, next_a).min(0).values - 0 * next_logp",
        [f"{T_SAC}::test_td_target_by_hand_on_two_transitions"],
    ),
    Mutant(
        "random-goals-frozen",
        "goskill_env.py",
        "            env._freeze_rand_vec = False\n",
        "            env._freeze_rand_vec = True\n",
        ["tests/test_collect.py::test_goal_sampler_random_positions_are_fresh_and_seeded"],
    ),
    # ---- deployment (evaluate.py)
    Mutant(
        "rtg-never-decremented",
        "evaluate.py",
        "self.rtg = self.rtg - self.reward_since / self.scale",
        "self.rtg = self.rtg - 0 * self.reward_since",
        [f"{T_POL}::test_deployment_decides_every_H_steps_and_resets_the_reference"],
    ),
    Mutant(
        "every-env-gets-task-0s-prompt",
        "evaluate.py",
        "ti = torch.tensor([self.task_index[t] for t in env_tasks])",
        "ti = torch.tensor([0 for t in env_tasks])",
        [f"{T_POL}::test_deployment_decides_every_H_steps_and_resets_the_reference"],
    ),
    Mutant(
        "deployment-state-not-scaled",
        "evaluate.py",
        "s_n = (torch.as_tensor(obs, dtype=torch.float32, device=self.device) - self.mean) / self.std",
        "s_n = torch.as_tensor(obs, dtype=torch.float32, device=self.device) - self.mean",
        [f"{T_POL}::test_deployment_decides_every_H_steps_and_resets_the_reference"],
    ),
    Mutant(
        "mh-heads-all-task-0-at-deployment",
        "evaluate.py",
        "self.task = ti.to(self.device)  # for the MH baselines' per-task heads",
        "self.task = torch.zeros_like(ti).to(self.device)",
        [f"{T_POL}::test_mh_deployment_uses_each_envs_task_head"],
    ),
    Mutant(
        "deployment-ignores-the-policys-skill",
        "evaluate.py",
        "idx = out.argmax(-1)",
        "idx = torch.zeros_like(out.argmax(-1))",
        [f"{T_POL}::test_deployment_decides_every_H_steps_and_resets_the_reference"],
    ),
    Mutant(
        "evaluation-on-the-datas-positions",
        "evaluate.py",
        'task_seed(seed * 1000 + i, t, "eval")',
        "task_seed(seed, t)",
        [f"{T_POL}::test_integration_four_stages"],
    ),
    Mutant(
        "success-at-the-last-step-only",
        "evaluate.py",
        'success[j] |= info["success"] > 0',
        'success[j] = info["success"] > 0',
        [f"{T_POL}::test_success_is_success_at_any_step_not_the_last"],
    ),
    Mutant(
        "decision-timesteps-off-by-one",
        "evaluate.py",
        "torch.arange(k0, n_dec, device=self.device)",
        "torch.arange(k0 + 1, n_dec + 1, device=self.device)",
        [f"{T_POL}::test_deployment_decides_every_H_steps_and_resets_the_reference"],
    ),
]


def copy_tree(dst: Path) -> None:
    for src in REPO.iterdir():
        if src.name in SKIP:
            continue
        if src.is_dir():
            shutil.copytree(src, dst / src.name, ignore=shutil.ignore_patterns(*SKIP))
        else:
            shutil.copy2(src, dst / src.name)


def apply(m: Mutant, root: Path) -> None:
    path = root / m.file
    text = path.read_text()
    if text.count(m.old) != 1:
        raise SystemExit(f"error: mutant {m.name}: {m.file}: expected the edited text once, found {text.count(m.old)}")
    path.write_text(text.replace(m.old, m.new))


def run(m: Mutant, timeout: int) -> dict:
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        root = Path(tmp)
        copy_tree(root)
        apply(m, root)
        t0 = time.time()
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *m.tests],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
        )
        seconds = round(time.time() - t0, 1)
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", proc.stdout, re.M)
    if proc.returncode == 1 and failed:
        status = "killed"
    elif proc.returncode == 0:
        status = "neutral" if m.neutral else "survived"
    else:  # collection errors, a missing test, ...: a defect of this list, not a verdict
        status = f"error (pytest exit {proc.returncode})"
    return dict(
        name=m.name,
        file=m.file,
        status=status,
        killed_by=failed[0] if failed else None,
        seconds=seconds,
        tests=m.tests,
        neutral=m.neutral or None,
        tail=None if failed or not status.startswith("error") else proc.stdout[-2000:],
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="names of the mutants to run (default: all)")
    ap.add_argument("--list", action="store_true", help="print the mutants and exit")
    ap.add_argument("--output-dir", default=".", help="where mutants.json goes")
    ap.add_argument("--timeout", type=int, default=1800, help="seconds per mutant")
    a = ap.parse_args()
    names = {m.name for m in MUTANTS}
    unknown = sorted(set(a.only or []) - names)
    if unknown:
        print(f"error: --only: unknown mutant(s) {', '.join(unknown)}; --list shows them", file=sys.stderr)
        return 2
    chosen = [m for m in MUTANTS if a.only is None or m.name in a.only]
    if a.list:
        for m in chosen:
            print(f"{m.name:40s} {m.file:18s} {' '.join(m.tests)}")
        return 0
    results = []
    for m in chosen:
        r = run(m, a.timeout)
        results.append(r)
        print(f"{r['status']:10s} {m.name:40s} {r['seconds']:7.1f} s  {r['killed_by'] or ''}", flush=True)
    out = Path(a.output_dir) / "mutants.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1))
    os.replace(tmp, out)
    bad = [r["name"] for r in results if r["status"] not in ("killed", "neutral")]
    print(f"{len(results) - len(bad)} of {len(results)} killed (or neutral, with evidence); wrote {out}")
    if bad:
        print(f"not killed: {', '.join(bad)}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
