"""The HarmoDT baseline (baselines/harmodt.py): the mask update against a hand-computed case, the masks applied per
sequence, a tiny run and its deployment by evaluate.py, and a learning test against the random agent."""

from __future__ import annotations

import contextlib
import copy
import json

import pytest
import torch
from helpers import POLICY_TINY, assert_one_error_line, run_cli, run_stage
from test_learning import LEARN_POLICY_ARGS, assert_beats_a_random_agent_on_reach

import goskill_run as gr
import train_policy as tp
from baselines import harmodt as h

HARMO_TINY = [
    *POLICY_TINY, "--iters", "40", "--batch-per-task", "4", "--mask-interval", "10", "--save-every", "20",
    "--snapshot-every", "20",
]  # fmt: skip


def test_harmony_update_matches_a_hand_computed_case():
    masks = torch.tensor([[1, 1, 0, 0], [1, 0, 1, 0]], dtype=torch.bool)
    # masked gradients: 0 at the inactive entries of forward-masked weights (entries 1-2), not of the others (3)
    grads = torch.tensor([[1.0, -2, 0, 4], [-1, 0, 0.5, -3]])
    # gbar = mean_i g_i = [0, -1, .25, .5];  a_0 = gbar * g_0 = [0, 2, 0, 2];  a_1 = gbar * g_1 = [0, 0, .125, -1.5]
    # prune, lowest 10 a + g^2 among m = 1: task 0 [1, 24, -, -] -> entry 0; task 1 [1, -, 1.5, -] -> entry 0
    # revive, highest a among m = 0: task 0 [-, -, 0, 2] -> entry 3; task 1 [-, 0, -, -1.5] -> entry 1
    expected = torch.tensor([[0, 1, 0, 1], [0, 1, 1, 0]], dtype=torch.bool)
    assert torch.equal(h.harmony_update(masks, grads, 1, 10.0), expected)
    # gamma 0, the Fisher term alone: task 1 prunes entry 2 (g^2 = .25 < 1) instead
    expected = torch.tensor([[0, 1, 0, 1], [1, 1, 0, 0]], dtype=torch.bool)
    assert torch.equal(h.harmony_update(masks, grads, 1, 0.0), expected)


def official_step(dt, opt, masks: dict, forward_masked: set, batch, clip: float) -> None:
    """The authors' training step, transcribed from their prompt_seq_trainer.py `train_step_mix` and
    fl_utils.py (apply_mask_model, apply_mask_grad, load_original_parameters), on dicts of per-weight masks."""
    hist, prompt, target, mask = batch
    original = copy.deepcopy(dt.state_dict())
    dt.load_state_dict({k: v * masks[k] if k in forward_masked else v for k, v in dt.state_dict().items()})
    pred = dt(hist, prompt)
    loss = torch.mean((pred[mask] - target[mask]) ** 2)
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(dt.parameters(), clip)
    for n, p in dt.named_parameters():
        if n in forward_masked:
            p.grad = p.grad * masks[n]
    opt.step()
    current = dt.state_dict()
    dt.load_state_dict({k: current[k] * masks[k] + original[k] * (1 - masks[k]) if k in masks else current[k]
                        for k in current})  # fmt: skip


class FixedBatches:
    """A sampler that hands out given one-task batches, in order."""

    def __init__(self, batches):
        self.batches = list(batches)

    def sample(self, per_task, gen, only=None):
        hist, prompt, target, mask = self.batches.pop(0)
        return hist, prompt, target, mask, torch.full((len(target),), only)


@pytest.fixture
def float64():
    """Float64 throughout: the attention's key bias has a zero gradient in exact arithmetic, and in float32 its
    round-off (which differs between two ways of computing the same step) is blown up to lr size by Adam."""
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(torch.float32)


def test_a_training_step_is_the_authors_one_task_masked_step(float64):
    """Four iterations of harmo_step against the authors' step transcribed (official_step) from the same weights,
    masks and batches: the same weights after each, every entry outside the task's mask as it was, and the
    embeddings and head moved only inside their masks."""
    torch.manual_seed(0)
    cfg = h.HarmoConfig(n_layers=1, n_heads=2, d_model=16, context_len=3, prompt_len=2, n_tasks=2, dropout=0.0)
    model = h.Policy(cfg)
    model.masks.copy_(h.erk_masks(model.shapes, 0.5, 2, torch.Generator().manual_seed(0)))
    ref = copy.deepcopy(model.dt)
    args = h.Args(lr=1e-2, warmup_steps=1, batch_per_task=3)  # a large lr, so the masks' effect is visible
    opt, sched = gr.make_optimizer(model, args)
    ref_opt = torch.optim.AdamW(ref.parameters(), lr=1e-2, weight_decay=args.weight_decay)
    seq = lambda L: (
        torch.randn(3, L),
        torch.randn(3, L, 39),
        torch.rand(3, L, 4) * 2 - 1,
        torch.arange(L).repeat(3, 1),
    )
    batches = [(seq(3), seq(2), torch.rand(3, 3, 4) * 2 - 1, torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0]]).bool())
               for _ in range(4)]  # fmt: skip
    sampler = FixedBatches(batches)
    forward_masked = {n for n, fm in zip(model.names, model.forward_masked) if fm}
    assert forward_masked and "head.weight" not in forward_masked and "embed_state.weight" not in forward_masked
    for step in range(4):
        task = step % 2
        masks = dict(zip(model.names, (m.float() for m in model.task_masks(task))))
        old = {n: p.detach().clone() for n, p in model.dt.named_parameters()}
        h.harmo_step(model, opt, sched, sampler, args, None, contextlib.nullcontext(), step=step)
        official_step(ref, ref_opt, masks, forward_masked, batches[step], args.grad_clip)
        for n, p in model.dt.named_parameters():
            assert torch.allclose(p, ref.get_parameter(n), atol=1e-6), (step, n)
            outside = masks[n] == 0
            assert torch.equal(p[outside], old[n][outside]), (step, n)
        assert not torch.equal(model.dt.head.weight, old["head.weight"])


def test_deployment_builds_each_tasks_weights_once():
    """In eval mode the masked weights are built once and reused (the same tensors at the second forward), give
    the training path's output, and are rebuilt after a step changes the weights."""
    torch.manual_seed(0)
    cfg = h.HarmoConfig(n_layers=1, n_heads=2, d_model=16, context_len=3, prompt_len=2, n_tasks=2, dropout=0.0)
    model = h.Policy(cfg)
    model.masks.copy_(h.erk_masks(model.shapes, 0.5, 2, torch.Generator().manual_seed(0)))
    seq = lambda L: (
        torch.randn(4, L),
        torch.randn(4, L, 39),
        torch.rand(4, L, 4) * 2 - 1,
        torch.arange(L).repeat(4, 1),
    )
    hist, prompt, task = seq(3), seq(2), torch.tensor([0, 1, 1, 0])
    with torch.no_grad():
        train_out = model(hist, prompt, task)
        model.eval()
        out = model(hist, prompt, task)
        first = model.deployed[0]["transformer.blocks.0.qkv.weight"]
        assert torch.equal(out, train_out) and model(hist, prompt, task).equal(out)
        assert model.deployed[0]["transformer.blocks.0.qkv.weight"] is first
        model.train()
        model.dt.head.weight.add_(1.0)
        model.eval()
        assert not model(hist, prompt, task).equal(out)


def test_mask_schedule_and_initial_density():
    """k_t at the official values (0 -> 100 -> 0 over 1e6 iterations); ERK masks over every weight keep
    1 - sparsity overall, with the 1-D weights (biases, LayerNorms) dense and independent draws per task."""
    args = h.Args(iters=1_000_000)
    # halfway, iteration index 499_999: int(99.99...) = 99, as the official int() gives
    assert [h.mask_changes(s, args) for s in (500, 500_000, 1_000_000)] == [0, 99, 0]
    model = h.Policy(h.HarmoConfig(n_layers=2, n_heads=2, d_model=32, n_tasks=3))
    masks = h.erk_masks(model.shapes, 0.8, 3, torch.Generator().manual_seed(0))
    assert abs(masks.float().mean().item() - 0.8) < 0.01
    one_d = torch.cat([torch.full((s.numel(),), len(s) == 1) for s in model.shapes])
    assert masks[:, one_d].all() and not masks[0].equal(masks[1])


def test_each_sequence_runs_through_its_task_mask():
    """A mixed batch: task 1's mask all ones gives the unmasked network's output, task 0's masked output differs."""
    torch.manual_seed(0)
    cfg = h.HarmoConfig(n_layers=1, n_heads=2, d_model=16, context_len=3, prompt_len=2, n_tasks=2, dropout=0.0)
    model = h.Policy(cfg).eval()
    model.masks[0] = h.erk_masks(model.shapes, 0.5, 1, torch.Generator().manual_seed(0))[0]
    B = 4
    seq = lambda L: (
        torch.randn(B, L),
        torch.randn(B, L, 39),
        torch.rand(B, L, 4) * 2 - 1,
        torch.arange(L).repeat(B, 1),
    )
    hist, prompt = seq(3), seq(2)
    task = torch.tensor([1, 0, 1, 0])
    with torch.no_grad():
        out, dense = model(hist, prompt, task), model.dt(hist, prompt)
    assert torch.allclose(out[task == 1], dense[task == 1], atol=1e-6)
    assert (out[task == 0] - dense[task == 0]).abs().max() > 1e-3


def test_bad_flag_is_one_error_line(tmp_path):
    assert_one_error_line(run_cli("baselines/harmodt", ["--sparsity", "1"], tmp_path), "--sparsity")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, dataset):
    folder = tmp_path_factory.mktemp("harmodt")
    run_stage("baselines/harmodt", [*HARMO_TINY, "--data-dir", dataset, "--output-dir", folder / "out"], folder)
    return folder


@pytest.mark.slow  # trains a baseline (the fast tier keeps its unit tests)
def test_tiny_run_writes_a_policy_checkpoint_with_updated_masks(tiny_run, policies):
    ck = torch.load(tiny_run / "out" / "policy.pt", weights_only=True)
    mtdt = torch.load(policies("mtdt").path, weights_only=True)
    assert ck["policy"] == "harmodt" and set(ck) == set(mtdt), set(ck) ^ set(mtdt)
    model, _ = tp.load_policy(str(tiny_run / "out" / "policy.pt"))
    assert isinstance(model, h.Policy)
    initial = h.erk_masks(model.shapes, 0.8, 2, torch.Generator().manual_seed(1))  # --seed 1's masks
    assert not model.masks.equal(initial), "the mask updates changed nothing"
    assert torch.equal(model.masks.sum(1), initial.sum(1)), "an update changed a mask's density"
    assert not model.masks[0].equal(model.masks[1])
    snap = torch.load(tiny_run / "out" / "policy_20.pt", weights_only=True)
    assert snap["step"] == 20 and not snap["model"]["masks"].equal(ck["model"]["masks"])


@pytest.mark.slow  # trains a baseline (the fast tier keeps its unit tests)
def test_resume_from_a_snapshot_reproduces_the_run(tiny_run, dataset, tmp_path):
    """The tiny run's `policy_20.pt` resumed to 40 iterations: the same masks and weights as the run itself (the
    masks are part of the model's state; the mask schedule spans the same --iters)."""
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "policy_last.pt").write_bytes((tiny_run / "out" / "policy_20.pt").read_bytes())
    run_stage(
        "baselines/harmodt",
        [*HARMO_TINY, "--resume", "--data-dir", dataset, "--output-dir", tmp_path / "out"],
        tmp_path,
    )
    a = torch.load(tiny_run / "out" / "policy.pt", weights_only=True)["model"]
    b = torch.load(tmp_path / "out" / "policy.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow  # trains a baseline (the fast tier keeps its unit tests)
def test_evaluate_deploys_harmodt(tiny_run):
    ev = tiny_run / "ev"
    run_stage(
        "evaluate",
        [
            *("--policy-checkpoint", tiny_run / "out" / "policy.pt", "--tasks", "reach-v3"),
            *("--episodes-per-task", "2", "--envs-per-task", "2", "--no-cuda", "--output-dir", ev),
        ],
        tiny_run,
    )
    res = json.loads((ev / "results.json").read_text())["tasks"]["reach-v3"]
    assert len(res["returns"]) == 2


@pytest.mark.slow
def test_trained_harmodt_beats_a_random_agent_on_reach(dataset, tmp_path):
    """As test_learning's agents: the deployed reach-v3 return vs uniform random actions on the same 10 positions,
    on the sequences the flat baselines there see (one task's batch per iteration: 2 x their 300 iterations),
    with mask updates every 50 iterations, at the flat baselines' learning rate: in 600 iterations the authors'
    1e-4 does not learn reach at this size (return 666 against 2646 at 3e-4, seed 1)."""
    args = [*LEARN_POLICY_ARGS, "--iters", "600", "--lr", "3e-4", "--mask-interval", "50"]  # tyro: the last wins
    args += ["--data-dir", dataset, "--output-dir", tmp_path / "ck"]
    run_stage("baselines/harmodt", args, tmp_path)
    assert_beats_a_random_agent_on_reach("harmodt", ["--policy-checkpoint", tmp_path / "ck" / "policy.pt"], tmp_path)
