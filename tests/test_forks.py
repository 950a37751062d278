"""The README's forking table, row by row, as a fork would take it: each test makes the change the row names
(in this process, with monkeypatch, the way a fork edits one place) and runs what the row says it touches.

- another quantiser: a toy finite scalar quantiser written against the documented interface of
  `extract_skills.VectorQuantizer` alone (no subclass) trains extraction -> policy -> evaluation;
- another skill horizon: `--horizon 5`, no code change, end to end;
- another policy loss: `train_policy.policy_loss` replaced; `policy_step` trains with it;
- a new model flag: a config field + an `Args` field of the same name (two edits) reach the model, the
  checkpoint's `model_args` and the command line; `model_args` without the field load with its default.

The stages run in this process (`<stage>.main(tyro.cli(<stage>.Args, args=...))`) at tiny sizes, on the
session's scripted dataset: a few seconds each.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import random

import numpy as np
import pytest
import torch
import torch.nn as nn
import tyro
from helpers import ACT_DIM, OBS_DIM

import evaluate as ev
import extract_skills as es
import goskill_utils as gu
import train_policy as tp

SKILL = (
    "--tasks reach,push --n-layers 1 --d-model 16 --n-heads 2 --skill-dim 8 --encoder-hidden 16 --n-skills 4 "
    "--extract-iters 12 --enhance-iters 4 --kmeans-init-step 4 --warmup-steps 2 --batch-per-task 4 --log-every 4 "
    "--no-cuda --no-bf16"
).split()
POLICY = (
    "--tasks reach,push --n-layers 1 --d-model 16 --n-heads 2 --context-len 3 --prompt-len 2 --iters 6 "
    "--warmup-steps 2 --batch-per-task 2 --log-every 2 --save-every 6 --no-cuda --no-bf16"
).split()
EVAL = "--tasks reach-v3 --episodes-per-task 1 --envs-per-task 1 --no-cuda".split()


@contextlib.contextmanager
def stage_state(cwd):
    """What a stage's main changes in this process, put back afterwards: the working directory (TensorBoard
    writes runs/ there), torch's thread count and the random states."""
    saved = (os.getcwd(), torch.get_num_threads(), torch.get_rng_state(), np.random.get_state(), random.getstate())
    cwd.mkdir(parents=True, exist_ok=True)
    try:
        os.chdir(cwd)
        yield
    finally:
        cwd0, threads, torch_rng, np_rng, py_rng = saved
        os.chdir(cwd0)
        torch.set_num_threads(threads)
        torch.set_rng_state(torch_rng)
        np.random.set_state(np_rng)
        random.setstate(py_rng)


def run(stage, args, cwd) -> None:
    with stage_state(cwd):
        stage.main(tyro.cli(stage.Args, args=[str(a) for a in args]))


def pipeline(tmp_path, dataset, skill_extra=()) -> dict:
    """extract_skills -> train_policy (GO-Skill) -> evaluate at tiny sizes. -> results.json of the evaluation."""
    ck = tmp_path / "ck"
    run(es, [*SKILL, *skill_extra, "--data-dir", dataset, "--output-dir", ck], tmp_path)
    run(
        tp,
        [*POLICY, "--data-dir", dataset, "--skill-checkpoint", ck / "skills_extract.pt", "--output-dir", ck],
        tmp_path,
    )
    run(
        ev,
        [*EVAL, "--skill-checkpoint", ck / "skills.pt", "--policy-checkpoint", ck / "policy.pt", "--output-dir",
         tmp_path / "ev"],
        tmp_path,
    )  # fmt: skip
    return json.loads((tmp_path / "ev" / "results.json").read_text())


# ----------------------------------------------------------------------------------------------
# another quantiser
# ----------------------------------------------------------------------------------------------
class SignFSQ(nn.Module):
    """A toy finite scalar quantiser, written against VectorQuantizer's documented interface only: the first
    log2(M) dimensions of z rounded to their sign, the rest to 0. The M codes are fixed (no codebook to learn,
    no initialisation, no re-seeding); the loss is zero; a straight-through gradient."""

    def __init__(self, n_codes: int, dim: int, kind: str = "fsq", decay: float = 0.0):
        super().__init__()
        self.bits = n_codes.bit_length() - 1
        assert 2**self.bits == n_codes and self.bits <= dim, (n_codes, dim)
        signs = torch.tensor([[1.0 if (j >> b) & 1 else -1.0 for b in range(self.bits)] for j in range(n_codes)])
        self.register_buffer("codebook", torch.cat([signs, torch.zeros(n_codes, dim - self.bits)], 1))
        self.update_ema = True
        self.calls = {"init_codes": 0, "after_step": 0}

    def nearest(self, z: torch.Tensor) -> torch.Tensor:
        bits = (z[..., : self.bits].float() > 0).long()
        return (bits << torch.arange(self.bits, device=z.device)).sum(-1)

    def forward(self, z: torch.Tensor, alpha: float):
        idx = self.nearest(z)
        e = self.codebook[idx].to(z.dtype)
        return z + (e - z).detach(), idx, z.new_zeros(()).float()

    def commitment_weight(self, vq_alpha: float | None) -> float:
        return 0.0

    def action_loss_scale(self, act_dim: int) -> float:
        return 1.0

    def init_codes(self, z: torch.Tensor, batch: int, gen: torch.Generator) -> None:
        self.calls["init_codes"] += 1

    def after_step(self, step: int, idx: torch.Tensor, z: torch.Tensor, gen: torch.Generator, args) -> int:
        self.calls["after_step"] += 1
        return 0


@pytest.mark.slow  # trains (tiny, a few seconds)
def test_another_quantiser_trains_the_pipeline_end_to_end(tmp_path, dataset, monkeypatch):
    made = []

    def make(*a, **kw):
        made.append(SignFSQ(*a, **kw))
        return made[-1]

    monkeypatch.setattr(es, "VectorQuantizer", make)  # the one edit: the class SkillModel builds
    res = pipeline(tmp_path, dataset)
    assert 0.0 <= res["mean_success_rate"] <= 1.0 and res["tasks"]["reach-v3"]["episodes"] == 1
    trained = made[0]  # the extraction run's quantiser: the interface was called
    assert trained.calls["init_codes"] == 1 and trained.calls["after_step"] == 12 - 4
    ck = torch.load(tmp_path / "ck" / "skills.pt", weights_only=True)
    assert torch.equal(ck["model"]["vq.codebook"], trained.codebook) and "vq.ema_count" not in ck["model"]
    pol = torch.load(tmp_path / "ck" / "policy.pt", weights_only=True)
    assert pol["model_args"]["output"] == "skill_index" and pol["model_args"]["out_dim"] == 4
    usage = json.loads((tmp_path / "ev" / "skill_usage_eval.json").read_text())
    assert usage["n_skills"] == 4 and sum(map(sum, usage["counts"])) > 0  # deployment picked FSQ codes


# ----------------------------------------------------------------------------------------------
# another skill horizon
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow  # trains (tiny, a few seconds)
def test_horizon_5_runs_end_to_end(tmp_path, dataset):
    res = pipeline(tmp_path, dataset, ["--horizon", "5"])
    assert res["tasks"]["reach-v3"]["episodes"] == 1
    skills = torch.load(tmp_path / "ck" / "skills.pt", weights_only=True)
    policy = torch.load(tmp_path / "ck" / "policy.pt", weights_only=True)
    assert skills["model_args"]["horizon"] == 5 and policy["horizon"] == 5
    assert policy["model_args"]["max_timestep"] == (gu.EPISODE_LEN - 1) // 5 + 1  # one decision per H steps


# ----------------------------------------------------------------------------------------------
# another policy loss
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow  # trains (tiny, a few seconds)
def test_another_policy_loss_plugs_in(tmp_path, dataset, skills_a, monkeypatch):
    """A label-smoothed cross-entropy in place of `policy_loss`: policy_step trains with it, nothing else
    changes (the checkpoint evaluates as before)."""
    calls = []

    def smoothed_ce(model, pred, target, gamma):
        calls.append(pred.shape)
        if model.output != "skill_index":
            return (pred.float() - target).pow(2).sum(-1)
        flat = torch.nn.functional.cross_entropy(
            pred.float().flatten(0, 1), target.flatten(), label_smoothing=0.1, reduction="none"
        )
        return flat.view(target.shape)

    monkeypatch.setattr(tp, "policy_loss", smoothed_ce)
    ck = tmp_path / "ck"
    skills = skills_a.out / "skills_extract.pt"
    run(tp, [*POLICY, "--data-dir", dataset, "--skill-checkpoint", skills, "--output-dir", ck], tmp_path)
    assert len(calls) == 6 and all(len(s) == 3 for s in calls)  # once per iteration, logits [B, K, M]
    policy, _ = tp.load_policy(str(ck / "policy.pt"))
    assert policy.output == "skill_index"


# ----------------------------------------------------------------------------------------------
# a new model flag: a config field and an Args field of the same name
# ----------------------------------------------------------------------------------------------
def with_field(cls, name: str, default, base_default=None):
    """`cls` with one more dataclass field (what a fork writes into the class body)."""
    value = default if base_default is None else base_default
    return dataclasses.make_dataclass(
        cls.__name__, [(name, type(default), dataclasses.field(default=value))], bases=(cls,)
    )


def test_a_new_model_flag_is_two_edits(monkeypatch):
    # skill model: SkillModelConfig gets `extra_tokens: int = 0`, Args takes its default from there
    config = with_field(es.SkillModelConfig, "extra_tokens", 0)
    args_cls = with_field(es.Args, "extra_tokens", 0, config.extra_tokens)
    monkeypatch.setattr(es, "SkillModelConfig", config)
    monkeypatch.setattr(es.SkillModel, "config_class", config)
    args = tyro.cli(args_cls, args=["--extra-tokens", "3", "--n-layers", "1", "--d-model", "16", "--n-heads", "2"])
    cfg = es.model_config(args, OBS_DIM)  # copies every config field from Args by name
    model = es.SkillModel(cfg)
    assert model.cfg.extra_tokens == 3 and dataclasses.asdict(model.cfg)["extra_tokens"] == 3
    assert es.model_config(args_cls(), OBS_DIM).extra_tokens == 0  # the default: the behaviour before the flag
    old = {k: v for k, v in dataclasses.asdict(model.cfg).items() if k != "extra_tokens"}  # a checkpoint before
    loaded = gu.build_from_checkpoint(es.SkillModel, {"model_args": old, "model": model.state_dict()}, "old.pt")
    assert loaded.cfg.extra_tokens == 0

    # policy: PolicyConfig gets `head_bias: bool = True`, Args takes its default from there
    pconfig = with_field(tp.PolicyConfig, "head_bias", True)
    pargs_cls = with_field(tp.Args, "head_bias", True, pconfig.head_bias)
    monkeypatch.setattr(tp, "PolicyConfig", pconfig)
    monkeypatch.setattr(tp.SeqPolicy, "config_class", pconfig)
    pargs = tyro.cli(pargs_cls, args=["--no-head-bias", "--policy", "prompt-dt", "--n-layers", "1", "--d-model", "16"])
    policy = tp.build_policy(pargs, None, OBS_DIM, 50, 2)  # names every config field from Args by name
    assert policy.cfg.head_bias is False and policy.cfg.token_dim == ACT_DIM
    assert tp.build_policy(pargs_cls(policy="prompt-dt"), None, OBS_DIM, 50, 2).cfg.head_bias is True


@pytest.fixture(autouse=True)
def _no_cuda_warning(monkeypatch):
    """The stages run in this process: their command line is the one given to tyro, not pytest's."""
    monkeypatch.setattr(gu.sys, "argv", ["stage.py"])
