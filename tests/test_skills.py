"""Stage 2 (extract_skills.py): goal encoder, VQ codebook, causal skill decoder, extraction + enhancement.

Unit tests import the model pieces and check them against the paper (Sec. 3.1, Eq. 3-7, Algorithm 1)
on hand-made numbers. The end-to-end tests run `python extract_skills.py ...` in a subprocess with
tiny settings, the data and outputs in temporary folders and the working directory set to a
temporary folder (TensorBoard writes `runs/` there); they assert on what the runs wrote.

The tiny scripted dataset and the tiny skill-model runs are session fixtures (tests/conftest.py),
built once per pytest session and shared with the other test files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
from types import SimpleNamespace

# The stage scripts set torch's thread count to the number of cores; on a machine that is busy with
# another job, spinning OpenMP workers make tiny runs ~50x slower. Passive waiting changes no result.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch
from helpers import (
    ACT_DIM,
    EPISODES,
    H_DEFAULT,
    M_DEFAULT,
    OBS_DIM,
    POLICY_TINY,
    TASKS,
    TINY,
    assert_one_error_line,
    describe,
    no_tmp_files,
    random_episodes,
    run_cli,
    run_stage,
    tb_scalars,
    tiny_skill_model,
    with_flag,
)

import extract_skills as es
import goskill_run as gr
import goskill_utils as gu

CKPT_KEYS = {
    "model_args",
    "model",
    "obs_mean",
    "obs_std",
    "tasks",
    "benchmark_seed",
    "optimizer",
    "step",
    "skill_set_id",
}


# ----------------------------------------------------------------------------------------------
# helpers (the subprocess helpers and the session fixtures are in tests/helpers.py and tests/conftest.py)
# ----------------------------------------------------------------------------------------------
def tiny_model(seed: int = 0, **kw) -> es.SkillModel:
    """helpers.tiny_skill_model with H = 6, 2 layers, dropout 0.1 and an N(0, 1) codebook."""
    return tiny_skill_model(seed, codebook_std=1.0, **{"horizon": 6, "n_layers": 2, "dropout": 0.1, **kw})


def random_windows(model: es.SkillModel, B: int = 8, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, model.H + 1, OBS_DIM, generator=g)
    act = torch.rand(B, model.H, ACT_DIM, generator=g) * 2 - 1
    return obs, act


# ----------------------------------------------------------------------------------------------
# 1. vector quantisation (Eq. 3, 5) and its straight-through gradient
# ----------------------------------------------------------------------------------------------
def hand_vq():
    vq = es.VectorQuantizer(3, 2)
    with torch.no_grad():
        vq.codebook.copy_(torch.tensor([[0.0, 0.0], [1.0, 1.0], [-2.0, 0.0]]))
    z = torch.tensor([[0.2, 0.1], [0.9, 1.3], [-1.5, 0.2]], requires_grad=True)
    return vq, z


def test_vq_nearest_code_by_l2():
    vq = es.VectorQuantizer(3, 2)
    with torch.no_grad():
        vq.codebook.copy_(torch.tensor([[0.0, 0.0], [3.0, 0.0], [0.0, 5.0]]))
    # (1, 0) is nearest to code 0 by L2 although its dot product with code 1 is the largest;
    # (1.6, 0) is 1.4 from code 1 and 1.6 from code 0
    z = torch.tensor([[1.0, 0.0], [2.9, 0.5], [0.1, 4.0], [1.6, 0.0], [-3.0, -3.0], [0.2, 2.6]])
    assert vq.nearest(z).tolist() == [0, 1, 2, 1, 0, 2]
    assert vq.nearest(z.view(2, 3, 2)).tolist() == [[0, 1, 2], [1, 0, 2]]  # any leading shape
    z_q, idx, _ = vq(z, 0.25)
    assert idx.tolist() == [0, 1, 2, 1, 0, 2]
    assert torch.allclose(z_q, vq.codebook[idx], atol=1e-6)


def test_vq_loss_is_eq3_on_hand_example():
    vq, z = hand_vq()
    alpha = 0.25
    z_q, idx, loss = vq(z, alpha)
    assert idx.tolist() == [0, 1, 2]
    # squared distances to the chosen codes, by hand: 0.2^2+0.1^2, 0.1^2+0.3^2, 0.5^2+0.2^2
    sq = [0.05, 0.10, 0.29]
    expected = (1 + alpha) * sum(sq) / 3  # ||sg[z]-e||^2 + alpha ||z-sg[e]||^2, mean over the batch
    assert loss.item() == pytest.approx(expected, rel=1e-5)
    assert loss.item() == pytest.approx(0.18333333, rel=1e-5)


def test_vq_loss_terms_reach_only_their_side():
    """Codebook term -> codebook only; commitment term (alpha) -> z only."""
    grads = {}
    for alpha in (0.0, 0.25):
        vq, z = hand_vq()
        _, idx, loss = vq(z, alpha)
        loss.backward()
        grads[alpha] = (z.grad.clone(), vq.codebook.grad.clone())
    e = torch.tensor([[0.0, 0.0], [1.0, 1.0], [-2.0, 0.0]])
    zv = torch.tensor([[0.2, 0.1], [0.9, 1.3], [-1.5, 0.2]])
    # alpha = 0: only the codebook term is left, and z gets nothing from it
    assert torch.count_nonzero(grads[0.0][0]) == 0
    # d/de_j of 1/B sum_i ||z_i - e_j||^2 = 2 (e_j - z_i) / B for the rows that chose j, whatever alpha
    assert torch.allclose(grads[0.0][1], 2 * (e - zv) / 3, atol=1e-6)
    assert torch.allclose(grads[0.25][1], grads[0.0][1], atol=1e-7)
    # the commitment term's gradient on z: alpha * 2 (z - e) / B
    assert torch.allclose(grads[0.25][0], 0.25 * 2 * (zv - e) / 3, atol=1e-6)


def test_vq_straight_through_gradient_reaches_z():
    vq, z = hand_vq()
    alpha = 0.25
    z_q, idx, loss = vq(z, alpha)
    assert torch.allclose(z_q, vq.codebook[idx].detach(), atol=1e-6)  # forward value: the chosen code
    w = torch.tensor([[1.0, -2.0], [0.5, 3.0], [-1.0, 0.25]])
    ((w * z_q).sum() + loss).backward()
    commit = alpha * 2 * (z.detach() - vq.codebook[idx].detach()) / 3
    assert torch.count_nonzero(z.grad) > 0
    assert torch.allclose(z.grad, w + commit, atol=1e-6)  # d(w.z_q)/dz = w (straight-through) + commitment
    # the codebook receives only the codebook term (2 (e - z) / B), nothing through z_q
    assert torch.allclose(vq.codebook.grad, 2 * (vq.codebook[idx].detach() - z.detach()) / 3, atol=1e-6)


def test_vq_unused_codes_get_no_gradient():
    vq, z = hand_vq()
    with torch.no_grad():
        vq.codebook[2] = torch.tensor([50.0, 50.0])  # now nobody picks code 2
    _, idx, loss = vq(z, 0.25)
    assert 2 not in idx.tolist()
    loss.backward()
    assert torch.count_nonzero(vq.codebook.grad[2]) == 0 and torch.count_nonzero(vq.codebook.grad[:2]) > 0


def test_ema_codebook_update_on_hand_example():
    """--codebook ema: counts and sums are moving averages (decay d), a code is sum / Laplace-smoothed count;
    the loss is the commitment term alone, a mean over batch and dims, and reaches z only."""
    vq = es.VectorQuantizer(3, 2, kind="ema", decay=0.5)
    e0 = torch.tensor([[0.0, 0.0], [1.0, 1.0], [-2.0, 0.0]])
    vq.set_codes(e0, torch.tensor([2.0, 1.0, 1.0]))  # as if code 0 had 2 goals per batch, codes 1, 2 one
    z = torch.tensor([[0.2, 0.1], [0.9, 1.3], [-1.5, 0.2], [0.4, -0.1]], requires_grad=True)
    vq.train()
    z_q, idx, loss = vq(z, 1.0)
    assert idx.tolist() == [0, 1, 2, 0]
    assert torch.allclose(z_q, e0[idx], atol=1e-6)  # the forward value is the code before the update
    # by hand: squared distances 0.05, 0.10, 0.29, 0.17 over 4 x 2 entries
    assert loss.item() == pytest.approx((0.05 + 0.10 + 0.29 + 0.17) / 8, rel=1e-5)
    count = 0.5 * torch.tensor([2.0, 1.0, 1.0]) + 0.5 * torch.tensor([2.0, 1.0, 1.0])  # = [2, 1, 1]
    sums = 0.5 * e0 * torch.tensor([2.0, 1.0, 1.0])[:, None] + 0.5 * torch.tensor([[0.6, 0.0], [0.9, 1.3], [-1.5, 0.2]])
    n, eps = count.sum(), 1e-5
    want = sums / ((count + eps) / (n + 3 * eps) * n)[:, None]
    assert torch.allclose(vq.codebook.detach(), want, atol=1e-5)
    # code 0 by hand: sum 0.5 * 2 * (0, 0) + 0.5 * ((0.2, 0.1) + (0.4, -0.1)) = (0.3, 0), count 2
    assert torch.allclose(vq.codebook[0].detach(), torch.tensor([0.15, 0.0]), atol=1e-4)
    loss.backward()
    assert torch.allclose(z.grad, 2 * (z.detach() - e0[idx]) / 8, atol=1e-6)
    assert vq.codebook.grad is None  # codes move by EMA only
    # eval mode, and a frozen codebook (enhancement), leave the codes where they are
    before = vq.codebook.detach().clone()
    vq.eval()
    vq(z.detach(), 1.0)
    vq.train()
    vq.update_ema = False
    vq(z.detach(), 1.0)
    assert torch.equal(vq.codebook.detach(), before)


def test_ema_codebook_update_is_fp32_inside_bf16_autocast():
    """The training loop calls the quantiser inside bf16 autocast (CUDA, bf16 CPUs): its EMA update must still
    be the fp32 one (the official codebook is fp32). 20 forwards on the same goals, with and without autocast,
    give the same codebook within 1e-6; under bf16 the cluster sums alone would differ by ~1e-1."""
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(256, 16, generator=gen) * 3.0 + 1.0
    init = torch.randn(8, 16, generator=gen)
    books = []
    for autocast in (False, True):
        vq = es.VectorQuantizer(8, 16, kind="ema", decay=0.8)
        vq.set_codes(init, torch.full((8,), 32.0))
        vq.train()
        for _ in range(20):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
                vq(z, 1.0)
        books.append(vq.codebook.detach().clone())
    assert books[0].dtype == books[1].dtype == torch.float32
    assert (books[0] - books[1]).abs().max().item() <= 1e-6


def test_ema_codebook_follows_moving_goals_where_grad_lags():
    """The reason for EMA at small budgets: goals that move as the encoder trains. Two clusters drift
    away; after 20 steps the EMA codes sit on them, gradient codes (Adam, lr 3e-4) have barely moved."""
    torch.manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    ema, grad = es.VectorQuantizer(2, 2, kind="ema"), es.VectorQuantizer(2, 2, kind="grad")
    for vq in (ema, grad):
        vq.set_codes(centres, torch.tensor([32.0, 32.0]))
    opt = torch.optim.Adam(grad.parameters(), lr=3e-4)
    for step in range(20):
        shift = 0.02 * (step + 1)
        z = torch.cat([centres[0] + shift + 0.01 * torch.randn(32, 2), centres[1] - shift + 0.01 * torch.randn(32, 2)])
        ema(z, 1.0)
        opt.zero_grad()
        grad(z, 0.25)[2].backward()
        opt.step()
    target = centres + torch.tensor([[0.4, 0.4], [-0.4, -0.4]])
    # EMA lags a steady drift by speed * d / (1 - d) = 0.02 * 4 per coordinate: 0.113 here
    assert (ema.codebook.detach() - target).norm(dim=1).max() < 0.13
    assert (grad.codebook.detach() - target).norm(dim=1).min() > 0.3


# ----------------------------------------------------------------------------------------------
# 2. goals (Eq. 4, 6) and the causal decoder (Eq. 7)
# ----------------------------------------------------------------------------------------------
def test_goals_are_against_the_window_start():
    model = tiny_model().eval()
    obs, act = random_windows(model)
    with torch.no_grad():
        g = model.goals(obs)
        assert g.shape == (obs.shape[0], model.H + 1, 16)
        # z_{t,0} = G(0)
        assert torch.allclose(g[:, 0], model.goal_encoder(torch.zeros(obs.shape[0], OBS_DIM)), atol=1e-6)
        for h in range(model.H + 1):  # z_{t,h} = G(s_{t+h} - s_t)
            assert torch.allclose(g[:, h], model.goal_encoder(obs[:, h] - obs[:, 0]), atol=1e-6)
        # the quantised vector is z_{t,H} = G(s_{t+H} - s_t) (Eq. 4)
        assert torch.allclose(model.skill_input(obs, act), model.goal_encoder(obs[:, -1] - obs[:, 0]), atol=1e-6)
        # forward = decoder(nearest code of z_{t,H}, reached goals z_{t,0..H-1}, s_{t..t+H-1}, a_{t..t+H-1})
        pred, idx, _, z = model(obs, act, 0.25)
        assert torch.equal(idx, model.vq.nearest(z))
        ref = model.decode(model.vq.codebook[idx], model.goals(obs[:, :-1]), obs[:, :-1], act, idx)
        assert torch.allclose(pred, ref, atol=1e-6)
        assert pred.shape == act.shape and pred.abs().max() <= 1


def test_positions_before_the_input_layernorm():
    """--positions-before-ln: the input LayerNorm sees the tokens plus the per-token positions (none inside the
    transformer); by default it sees the tokens alone and the transformer adds its own."""
    seen = {}
    for before in (False, True):
        torch.manual_seed(0)
        model = tiny_model(positions_before_ln=before, decoder_input_ln=True).eval()
        assert (model.decoder.pos is None) == before and (model.pos_before_ln is not None) == before
        pos = model.pos_before_ln if before else model.decoder.pos
        with torch.no_grad():
            pos.normal_()
        obs, act = random_windows(model)
        hook = model.input_ln.register_forward_hook(lambda m, inp, out, b=before: seen.__setitem__(b, inp[0].clone()))
        with torch.no_grad():
            model(obs, act, 0.0)
        hook.remove()
    torch.testing.assert_close(seen[True] - seen[False], pos.expand_as(seen[True]).detach())


@pytest.mark.parametrize(
    "kw", [{}, {"no_reached_goal": True}, {"multi_head": True}], ids=["default", "no-reached-goal", "multi-head"]
)
def test_decoder_is_causal(kw):
    model = tiny_model(**kw).eval()
    obs, act = random_windows(model)
    H = model.H
    with torch.no_grad():
        pred, idx, _, _ = model(obs, act, 0.25)
        for h in range(H):
            # a_{t+h}: the prediction of a_{t+h} and earlier must not see it; later ones do
            a2 = act.clone()
            a2[:, h] += 0.7
            p2, idx2, _, _ = model(obs, a2, 0.25)
            assert torch.equal(idx2, idx)
            assert torch.allclose(p2[:, : h + 1], pred[:, : h + 1], atol=1e-6), f"a_(t+{h}) leaks into step <= {h}"
            if h + 1 < H:
                assert not torch.allclose(p2[:, h + 1 :], pred[:, h + 1 :], atol=1e-4)
            if h + 1 < H:  # s_{t+h+1} (s_{t+H} would change the skill itself)
                o2 = obs.clone()
                o2[:, h + 1] += 0.7
                p3, idx3, _, _ = model(o2, act, 0.25)
                assert torch.equal(idx3, idx)
                assert torch.allclose(p3[:, : h + 1], pred[:, : h + 1], atol=1e-6), (
                    f"s_(t+{h + 1}) leaks into step <= {h}"
                )
                assert not torch.allclose(p3[:, h + 1], pred[:, h + 1], atol=1e-4)
            # s_{t+h} itself changes the prediction at step h
            o3 = obs.clone()
            o3[:, h] += 0.7
            p4 = model.decode(
                model.vq.codebook[idx], model.goals(o3[:, :-1]) if model.use_rg else None, o3[:, :-1], act, idx
            )
            assert not torch.allclose(p4[:, h], pred[:, h], atol=1e-4), f"s_(t+{h}) not used at step {h}"


def test_decoder_multi_head_uses_the_head_of_the_skill():
    model = tiny_model(multi_head=True).eval()
    obs, act = random_windows(model, B=4)
    skill = model.vq.codebook[:4].detach()
    reached = model.goals(obs[:, :-1])
    with torch.no_grad():
        outs = [model.decode(skill, reached, obs[:, :-1], act, torch.full((4,), j)) for j in range(model.M)]
        x_all = model.action_head.weight.shape[0]
        assert x_all == model.M * ACT_DIM
        assert not torch.allclose(outs[0], outs[1], atol=1e-4)  # another code, another head
        # mixed indices = the rows of the per-code results
        mixed = model.decode(skill, reached, obs[:, :-1], act, torch.tensor([3, 0, 5, 3]))
        for b, j in enumerate([3, 0, 5, 3]):
            assert torch.allclose(mixed[b], outs[j][b], atol=1e-6)


# ----------------------------------------------------------------------------------------------
# 3. ablations: every flag builds and trains
# ----------------------------------------------------------------------------------------------
ABLATIONS = {
    "default": {},
    "no-reached-goal": {"no_reached_goal": True},
    "continuous-skills": {"continuous_skills": True},
    "action-encoder": {"action_encoder": True, "no_reached_goal": True},
    "multi-head": {"multi_head": True},
    "horizon-3-skills-4-dim-8": {"horizon": 3, "n_skills": 4, "skill_dim": 8},
    "horizon-25": {"horizon": 25},
}


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_ablation_model_trains_one_step(name):
    kw = ABLATIONS[name]
    model = tiny_model(**kw).train()
    H, D = model.H, model.cfg.skill_dim
    obs, act = random_windows(model, B=12)
    assert model.tokens_per_step == (2 if kw.get("no_reached_goal") else 3)
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    pred, idx, vq_loss, z = model(obs, act, 0.25)
    assert pred.shape == (12, H, ACT_DIM) and z.shape == (12, D) and idx.shape == (12,)
    if kw.get("continuous_skills"):
        assert (idx == -1).all() and vq_loss.item() == 0
    else:
        assert ((0 <= idx) & (idx < model.M)).all() and vq_loss.item() > 0
    loss = es.action_mse(pred, act).mean() + vq_loss
    assert torch.isfinite(loss)
    opt.zero_grad()
    loss.backward()
    opt.step()
    changed = {k for k, v in model.named_parameters() if not torch.equal(v, before[k])}
    prefixes = lambda names, p: any(n.startswith(p) for n in names)
    assert prefixes(changed, "decoder.") and prefixes(changed, "action_head")
    if kw.get("action_encoder"):  # skill from the actions: the goal encoder is unused
        assert prefixes(changed, "action_encoder.") and not prefixes(changed, "goal_encoder.")
    else:
        assert prefixes(changed, "goal_encoder.") and model.action_encoder is None
    assert ("vq.codebook" in changed) == (not kw.get("continuous_skills"))
    assert prefixes(changed, "embed_goal") == (not kw.get("no_reached_goal"))


def test_action_encoder_skill_comes_from_the_actions():
    model = tiny_model(action_encoder=True, no_reached_goal=True).eval()
    obs, act = random_windows(model)
    with torch.no_grad():
        z = model.skill_input(obs, act)
        assert torch.allclose(model.skill_input(obs + 1.0, act), z)  # states do not matter
        assert not torch.allclose(model.skill_input(obs, act.flip(1)), z, atol=1e-4)


def test_check_args_rejects_bad_combinations():
    with pytest.raises(gu.GoSkillError, match="--no-reached-goal"):
        gr.check_skill_args(es.Args(action_encoder=True))
    with pytest.raises(gu.GoSkillError, match="continuous"):
        gr.check_skill_args(es.Args(multi_head=True, continuous_skills=True))
    with pytest.raises(gu.GoSkillError, match="n-heads"):
        gr.check_skill_args(es.Args(d_model=30, n_heads=4))
    gr.check_skill_args(es.Args(action_encoder=True, no_reached_goal=True))


def fake_episode_data(H: int, n_ep: int = 3, seed: int = 0):
    rng = np.random.default_rng(seed)
    data = {t: random_episodes(rng, n_ep) for t in TASKS}
    return es.EpisodeData(data, TASKS, torch.zeros(OBS_DIM), torch.ones(OBS_DIM), torch.device("cpu"))


@pytest.mark.parametrize("codebook", ["ema", "grad"])
def test_enhancement_and_extraction_give_the_decoder_one_action_loss_scale(codebook, monkeypatch):
    """Extraction, enhancement (and fine-tuning, which calls enhancement_step) weight the action MSE alike: on
    the same windows both put the same gradient on the decoder (with the EMA codebook a per-dimension mean)."""
    model = tiny_model(codebook=codebook, dropout=0.0).train()
    data = fake_episode_data(model.H)
    starts = torch.arange(0, gu.EPISODE_LEN - model.H + 1)
    labels, _ = es.label_skills(model, data.obs, data.act, starts, normalized=True)
    index = es.build_skill_index(labels, starts)
    model.train()
    obs_w, act_w = data.windows(*data.sample_per_task(4, model.H, torch.Generator().manual_seed(3)), model.H)
    monkeypatch.setattr(data, "windows", lambda *a: (obs_w, act_w))
    params = es.freeze_encoder_and_codebook(model)
    es.extraction_loss(model, obs_w, act_w, 0.25, True)[0].backward()
    want = [p.grad.clone() for p in params]
    args = SimpleNamespace(no_resampling=False, grad_clip=1e9)
    opt = torch.optim.SGD(params, lr=0.0)
    es.enhancement_step(model, opt, params, data, index, 8, args, torch.Generator(), contextlib.nullcontext())
    for p, g in zip(params, want):
        assert torch.allclose(p.grad, g, rtol=1e-5, atol=1e-8)
    assert es.action_loss_scale(model) == (1 / ACT_DIM if codebook == "ema" else 1.0)


@pytest.mark.parametrize("no_resampling", [False, True])
def test_no_resampling_flag_and_frozen_encoder_in_enhancement(no_resampling, monkeypatch):
    model = tiny_model().train()
    data = fake_episode_data(model.H)
    starts = torch.arange(0, gu.EPISODE_LEN - model.H + 1)
    labels, _ = es.label_skills(model, data.obs, data.act, starts, normalized=True)
    model.train()
    index = es.build_skill_index(labels, starts)
    calls = []
    orig = es.sample_uniform_per_class
    monkeypatch.setattr(es, "sample_uniform_per_class", lambda *a, **k: calls.append(1) or orig(*a, **k))
    params = es.freeze_encoder_and_codebook(model)
    frozen = {k: v.detach().clone() for k, v in model.named_parameters() if k.startswith(("goal_encoder.", "vq."))}
    trained = {k: v.detach().clone() for k, v in model.named_parameters() if k.startswith("decoder.")}
    opt = torch.optim.AdamW(params, lr=1e-2)
    args = SimpleNamespace(no_resampling=no_resampling, vq_alpha=0.25, grad_clip=1.0)
    mse = es.enhancement_step(
        model, opt, params, data, index, 16, args, torch.Generator().manual_seed(0), contextlib.nullcontext()
    )
    assert torch.isfinite(mse)
    assert len(calls) == (0 if no_resampling else 1)
    p = dict(model.named_parameters())
    assert all(torch.equal(p[k], v) for k, v in frozen.items()), "enhancement moved the goal encoder / codebook"
    assert any(not torch.equal(p[k], v) for k, v in trained.items()), "enhancement did not train the decoder"


def test_action_encoder_needs_no_reached_goal_one_error_line(tmp_path):
    proc = run_cli(
        "extract_skills",
        [*TINY, "--action-encoder", "--data-dir", tmp_path / "nodata", "--output-dir", tmp_path / "out"],
        tmp_path / "cwd",
    )
    assert_one_error_line(proc, "--action-encoder", "--no-reached-goal")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags",
    [["--action-encoder", "--no-reached-goal"], ["--continuous-skills"], ["--no-reached-goal"], ["--multi-head"]],
    ids=["action-encoder", "continuous-skills", "no-reached-goal", "multi-head"],
)
def test_ablation_end_to_end(flags, dataset, tmp_path):
    """Each skill-model ablation (Table 1) through the user's three commands: extract_skills.py with the flag,
    train_policy.py on its skills, evaluate.py deploying the pair (a skill every H steps, the ablated decoder)."""
    out = tmp_path / "out"
    skill_args = [*TINY, *flags, "--extract-iters", "30", "--enhance-iters", "20", "--log-every", "10"]
    run_stage("extract_skills", [*skill_args, "--data-dir", dataset, "--output-dir", out], tmp_path)
    model, ck = es.load_skill_model(str(out / "skills.pt"))
    assert ck["step"] == 50
    cfg = ck["model_args"]
    assert (cfg["continuous_skills"], cfg["action_encoder"], cfg["no_reached_goal"], cfg["multi_head"]) == (
        "--continuous-skills" in flags,
        "--action-encoder" in flags,
        "--no-reached-goal" in flags,
        "--multi-head" in flags,
    )
    assert model.use_vq != ("--continuous-skills" in flags) and model.use_rg != ("--no-reached-goal" in flags)
    if "--multi-head" in flags:
        assert model.action_head.out_features == M_DEFAULT * ACT_DIM  # one action head per skill
    d = gu.load_datasets(str(dataset), TASKS)
    obs = torch.as_tensor(d["reach-v3"]["observations"][:1])
    idx, emb = es.label_skills(
        model, obs, torch.as_tensor(d["reach-v3"]["actions"][:1]), torch.arange(0, 491, 10), embeddings=True
    )
    assert torch.isfinite(emb).all() and emb.shape == (1, 50, cfg["skill_dim"])
    assert (idx == -1).all() == ("--continuous-skills" in flags)
    assert (out / "skill_distribution.json").exists()

    policy = [*POLICY_TINY, "--policy", "go-skill", "--iters", "10", "--batch-per-task", "4"]
    run_stage(
        "train_policy",
        [*policy, "--data-dir", dataset, "--skill-checkpoint", out / "skills_extract.pt", "--output-dir", out],
        tmp_path,
    )
    pck = torch.load(out / "policy.pt", weights_only=True)
    assert pck["model_args"]["output"] == ("skill_embedding" if "--continuous-skills" in flags else "skill_index")
    res_dir = tmp_path / "results"
    eval_args = ["--episodes-per-task", "1", "--envs-per-task", "1", "--no-cuda", "--output-dir", res_dir]
    proc = run_stage(
        "evaluate",
        ["--skill-checkpoint", out / "skills.pt", "--policy-checkpoint", out / "policy.pt", *eval_args],
        tmp_path,
    )
    res = json.loads((res_dir / "results.json").read_text())
    assert sorted(res["tasks"]) == sorted(TASKS), proc.stdout
    for v in res["tasks"].values():
        assert v["episodes"] == 1 and math.isfinite(v["mean_return"])
    no_tmp_files(out)


# ----------------------------------------------------------------------------------------------
# 4. skill enhancement: uniform resampling over skill classes
# ----------------------------------------------------------------------------------------------
def test_uniform_resampling_balances_imbalanced_classes():
    sizes = {3: 10000, 7: 100, 12: 10}  # class id -> number of windows
    E, W = 10, 1011
    lab = torch.cat([torch.full((n,), c) for c, n in sizes.items()])
    labels = lab[torch.randperm(len(lab), generator=torch.Generator().manual_seed(0))].view(E, W)
    starts = torch.arange(W) * 2  # window start t of column w is 2w
    ep, t, classes, counts, offsets = es.build_skill_index(labels, starts)
    assert classes.tolist() == [3, 7, 12] and counts.tolist() == [10000, 100, 10]
    assert offsets.tolist() == [0, 10000, 10100]
    lab_sorted = labels[ep, t // 2]
    for c, n, o in zip(classes.tolist(), counts.tolist(), offsets.tolist()):
        assert (lab_sorted[o : o + n] == c).all()
    assert len(set(zip(ep.tolist(), t.tolist()))) == E * W  # every window once

    n = 30000
    pos = es.sample_uniform_per_class(counts, offsets, n, torch.Generator().manual_seed(1))
    frac = torch.bincount(lab_sorted[pos], minlength=13)[[3, 7, 12]].float() / n
    assert torch.allclose(frac, torch.full((3,), 1 / 3), atol=0.02), frac
    # within a class, windows are uniform too: each of class 12's 10 windows ~ n/3/10 times
    per_window = torch.bincount(pos[lab_sorted[pos] == 12] - 10100, minlength=10).float()
    assert per_window.min() > 0.8 * n / 30 and per_window.max() < 1.2 * n / 30
    # uniform window sampling would not balance them
    uni = torch.randint(0, len(lab_sorted), (n,), generator=torch.Generator().manual_seed(2))
    frac_u = torch.bincount(lab_sorted[uni], minlength=13)[[3, 7, 12]].float() / n
    assert frac_u[0] > 0.95 and frac_u[2] < 0.01


# ----------------------------------------------------------------------------------------------
# 5. the end-to-end run: training curves, checkpoints, labels and the skill distribution
# ----------------------------------------------------------------------------------------------
# (whether the decoder learns to use its skill, against shuffled codes: tests/test_learning.py)
def test_skill_stats_count_the_codes_in_use(skills_a):
    """skill_stats.json: codes_in_use is the number of codes that label at least one window, and the
    per-skill MSE tables cover exactly those codes."""
    stats = json.loads((skills_a.out / "skill_stats.json").read_text())
    used = {k for k, n in stats["windows_per_code"].items() if n > 0}
    assert stats["codes_in_use"] == len(used) > 1
    assert set(stats["mse_per_skill_after_extraction"]) == used
    assert set(stats["mse_per_skill_after_enhancement"]) == used


@pytest.mark.parametrize("name,step,stage", [("skills_extract.pt", 60, "extract"), ("skills.pt", 100, "enhance")])
def test_checkpoints_load_with_weights_only(skills_a, dataset, name, step, stage):
    ck = torch.load(skills_a.out / name, map_location="cpu", weights_only=True)
    assert CKPT_KEYS <= set(ck), CKPT_KEYS - set(ck)
    assert ck["step"] == step and ck["stage"] == stage and ck["format_version"] == gu.CKPT_VERSION
    assert ck["tasks"] == TASKS and ck["benchmark_seed"] == 0
    assert ck["model_args"]["horizon"] == H_DEFAULT and ck["model_args"]["n_skills"] == M_DEFAULT
    assert ck["model_args"]["d_model"] == 32 and ck["model_args"]["n_layers"] == 1
    assert ck["obs_mean"].shape == (OBS_DIM,) and (ck["obs_std"] > 0).all()
    # obs_mean / obs_std: pooled over all tasks' observations
    d = gu.load_datasets(str(dataset), TASKS)
    all_obs = np.concatenate([d[t]["observations"].reshape(-1, OBS_DIM) for t in TASKS])
    assert np.allclose(ck["obs_mean"].numpy(), all_obs.mean(0), atol=1e-4)
    assert torch.equal(ck["model"]["obs_mean"], ck["obs_mean"])
    no_tmp_files(skills_a.out)


def test_enhancement_keeps_encoder_and_codebook_and_one_skill_set(skills_a):
    ext = torch.load(skills_a.out / "skills_extract.pt", weights_only=True)
    fin = torch.load(skills_a.out / "skills.pt", weights_only=True)
    assert ext["skill_set_id"] == fin["skill_set_id"] and isinstance(fin["skill_set_id"], str)
    for k, v in ext["model"].items():
        if k.startswith(("goal_encoder.", "vq.", "obs_", "act_std")):
            assert torch.equal(v, fin["model"][k]), f"{k} changed during enhancement"
    assert any(not torch.equal(v, fin["model"][k]) for k, v in ext["model"].items() if k.startswith("decoder."))


def test_load_skill_model_labels_the_data_as_the_training_run_did(skills_a, dataset):
    """The loaded skills.pt labels every window of the data exactly as the trained model did inside its own run
    (skill_stats.json's windows per code, counted in the training process before saving). A loader that lost the
    normalisation, the goal encoder or the codebook labels differently: the controls below show each of them."""
    model, ck = es.load_skill_model(str(skills_a.out / "skills.pt"))
    assert not model.training
    stats = json.loads((skills_a.out / "skill_stats.json").read_text())
    d = gu.load_datasets(str(dataset), ck["tasks"], ck["data_quality"])
    obs = torch.cat([torch.as_tensor(d[t]["observations"]) for t in ck["tasks"]])
    act = torch.cat([torch.as_tensor(d[t]["actions"]) for t in ck["tasks"]])
    starts = torch.arange(0, gu.EPISODE_LEN - model.H + 1)

    def windows_per_code(m) -> dict:
        labels, _ = es.label_skills(m, obs, act, starts)  # raw observations: normalised by the model's stats
        counts = torch.bincount(labels.flatten(), minlength=m.M)
        return {str(k): int(n) for k, n in enumerate(counts.tolist()) if n}

    assert len(stats["windows_per_code"]) > 1
    assert windows_per_code(model) == stats["windows_per_code"]
    broken = {  # what a loader could get wrong, one at a time
        "no normalisation": lambda m: (m.obs_mean.zero_(), m.obs_std.fill_(1.0)),
        "fresh goal encoder": lambda m: [p.normal_(0, 0.3) for p in m.goal_encoder.parameters()],
        "fresh codebook": lambda m: m.vq.codebook.normal_(),
    }
    for name, damage in broken.items():
        other, _ = es.load_skill_model(str(skills_a.out / "skills.pt"))
        torch.manual_seed(0)
        with torch.no_grad():
            damage(other)
        assert windows_per_code(other) != stats["windows_per_code"], f"the check cannot see a loader with {name}"


def test_window_sampler_and_labels_agree_with_the_training_step():
    """EpisodeData on hand-built episodes (values encode episode, step and dimension): windows hold the
    right rows, sample_per_task draws equally from every task inside the valid starts; the code the training
    forward picks for a window (fp32 and under bf16 autocast) is label_skills' label for it; the class index
    built from the labels hands out only windows of the sampled class."""
    L, H = gu.EPISODE_LEN, 6
    counts = {"reach-v3": 2, "push-v3": 3}  # unequal episode counts
    rng = np.random.default_rng(0)
    data, e0 = {}, 0
    for t, n in counts.items():
        ep = np.arange(e0, e0 + n)[:, None, None]
        steps = np.arange(L + 1)[None, :, None]
        obs = 1000.0 * ep + steps + np.arange(OBS_DIM)[None, None] / 100  # obs[e, t, s] = 1000 e + t + s / 100
        noise = rng.normal(size=obs.shape) * 1e-3
        data[t] = {
            "observations": (obs + noise).astype(np.float32),
            "actions": (ep + steps[:, :-1] / 1000 + np.arange(ACT_DIM)[None, None] / 10).astype(np.float32),
        }
        e0 += n
    tasks = list(counts)
    ed = es.EpisodeData(data, tasks, torch.zeros(OBS_DIM), torch.ones(OBS_DIM), "cpu")
    gen = torch.Generator().manual_seed(3)
    ep, t = ed.sample_per_task(400, H, gen)
    assert ep.shape == t.shape == (800,)
    assert ep[:400].max() < 2 <= ep[400:].min() and ep[400:].max() == 4  # task 0: episodes 0-1, task 1: 2-4
    assert t.min() >= 0 and t.max() == L - H  # the last window ends at the final observation
    o, a = ed.windows(ep, t, H)
    assert o.shape == (800, H + 1, OBS_DIM) and a.shape == (800, H, ACT_DIM)
    j = torch.arange(H + 1)
    want_o = 1000.0 * ep[:, None] + t[:, None] + j  # dimension 0
    assert torch.allclose(o[..., 0].double(), want_o.double(), atol=0.05)
    want_a = ep[:, None] + (t[:, None] + j[:-1]) / 1000
    assert torch.allclose(a[..., 0].double(), want_a.double(), atol=1e-4)

    # labels vs the training step's codes on random-valued episodes of the same layout
    for t_name in tasks:
        data[t_name]["observations"] = rng.normal(size=data[t_name]["observations"].shape).astype(np.float32)
    ed = es.EpisodeData(data, tasks, torch.zeros(OBS_DIM), torch.ones(OBS_DIM), "cpu")
    model = tiny_model(horizon=H, dropout=0.0)
    with torch.no_grad():  # codes at goal embeddings of the data (as k-means puts them): many codes in use
        model.vq.codebook.copy_(model.skill_input(*ed.windows(*ed.sample_per_task(4, H, gen), H)))
    starts = torch.arange(0, L - H + 1)
    labels, _ = es.label_skills(model, ed.obs, ed.act, starts, normalized=True)  # [E, W]
    ep, t = ed.sample_per_task(256, H, gen)
    model.train()
    for amp in (contextlib.nullcontext(), torch.autocast("cpu", dtype=torch.bfloat16)):
        with torch.no_grad(), amp:
            idx = model(*ed.windows(ep, t, H), 0.25)[1]
        assert torch.equal(idx, labels[ep, t]), f"{(idx != labels[ep, t]).sum()} of {len(idx)} windows differ"
    assert len(labels[ep, t].unique()) >= 6
    sorted_ep, sorted_t, classes, class_counts, offsets = es.build_skill_index(labels, starts)
    pos = es.sample_uniform_per_class(class_counts, offsets, 2000, gen)
    cls = classes[torch.searchsorted(offsets, pos, right=True) - 1]  # the class whose block holds pos
    assert torch.equal(labels[sorted_ep[pos], sorted_t[pos]], cls)
    assert set(cls.tolist()) == set(classes.tolist())


def test_label_skills_indices_and_embeddings(skills_a, dataset):
    model, _ = es.load_skill_model(str(skills_a.out / "skills.pt"))
    d = gu.load_datasets(str(dataset), TASKS)
    obs = torch.as_tensor(d["reach-v3"]["observations"])
    act = torch.as_tensor(d["reach-v3"]["actions"])
    starts = torch.arange(0, gu.EPISODE_LEN - model.H + 1)
    idx, emb = es.label_skills(model, obs, act, starts, embeddings=True)
    assert idx.shape == (EPISODES, len(starts)) and emb.shape == (EPISODES, len(starts), model.cfg.skill_dim)
    assert idx.dtype == torch.long and idx.min() >= 0 and idx.max() < model.M
    assert torch.allclose(emb, model.vq.codebook.detach()[idx], atol=1e-6)
    assert len(idx.unique()) > 1
    # the label is the nearest code of G(s_{t+H} - s_t) of the normalised window, for any start
    for e, t in [(0, 0), (1, 37), (3, gu.EPISODE_LEN - model.H)]:
        w = model.normalize(obs[e : e + 1, t : t + model.H + 1])
        with torch.no_grad():
            assert model.vq.nearest(model.skill_input(w, act[e : e + 1, t : t + model.H])).item() == idx[e, t].item()
    # chunking does not change the result
    idx2, emb2 = es.label_skills(model, obs, act, starts, chunk=700, embeddings=True)
    assert torch.equal(idx, idx2) and torch.allclose(emb, emb2)


def test_skill_distribution_outputs(skills_a, dataset):
    table = json.loads((skills_a.out / "skill_distribution.json").read_text())
    counts = np.array(table["counts"])
    assert table["tasks"] == TASKS and table["n_skills"] == M_DEFAULT
    assert counts.shape == (len(TASKS), M_DEFAULT)
    n_windows = EPISODES * (gu.EPISODE_LEN + 1 - H_DEFAULT)  # stride-1 windows of one task
    assert counts.sum(1).tolist() == [n_windows] * len(TASKS)
    assert np.allclose(np.array(table["fraction"]).sum(1), 1.0, atol=1e-3)
    stats = json.loads((skills_a.out / "skill_stats.json").read_text())
    assert stats["codes_in_use"] == int((counts.sum(0) > 0).sum())
    assert {int(k): v for k, v in stats["windows_per_code"].items()} == {
        j: int(c) for j, c in enumerate(counts.sum(0)) if c > 0
    }
    png = (skills_a.out / "skill_distribution.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    # the labels in the table are those of the frozen model
    model, _ = es.load_skill_model(str(skills_a.out / "skills_extract.pt"))
    d = gu.load_datasets(str(dataset), TASKS)
    idx, _ = es.label_skills(
        model,
        torch.as_tensor(d["push-v3"]["observations"]),
        torch.as_tensor(d["push-v3"]["actions"]),
        torch.arange(0, gu.EPISODE_LEN - H_DEFAULT + 1),
    )
    assert np.bincount(idx.flatten().numpy(), minlength=M_DEFAULT).tolist() == counts[1].tolist()


# ----------------------------------------------------------------------------------------------
# 6. --resume
# ----------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_resume_continues_the_step_count(skills_short, dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(skills_short.out, out)
    first = torch.load(out / "skills_last.pt", weights_only=True)
    assert first["step"] == 40
    proc = run_stage(
        "extract_skills",
        [
            *TINY,
            "--extract-iters",
            "40",
            "--enhance-iters",
            "30",
            "--save-every",
            "20",
            "--log-every",
            "10",
            "--resume",
            "--data-dir",
            dataset,
            "--output-dir",
            out,
        ],
        tmp_path / "cwd",
        check=False,
    )
    assert proc.returncode == 0, describe(proc)
    assert "resumed" in proc.stdout and "at iteration 40" in proc.stdout, proc.stdout
    final = torch.load(out / "skills.pt", weights_only=True)
    assert final["step"] == 70 and final["stage"] == "enhance"
    assert torch.load(out / "skills_last.pt", weights_only=True)["step"] == 70
    assert final["skill_set_id"] == first["skill_set_id"]  # the same skill set, continued
    for k, v in first["model"].items():
        if k.startswith(("goal_encoder.", "vq.")):
            assert torch.equal(v, final["model"][k]), k
    steps = [s for s, _ in tb_scalars(tmp_path / "cwd", "losses/enhance_action_mse")]
    assert min(steps) >= 40 and max(steps) == 69
    no_tmp_files(out)


def test_resume_with_other_model_args_is_one_error_line(skills_short, dataset, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(skills_short.out, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    proc = run_cli(
        "extract_skills",
        [
            *with_flag(TINY, "--d-model", "64"),
            "--extract-iters",
            "40",
            "--enhance-iters",
            "30",
            "--resume",
            "--data-dir",
            dataset,
            "--output-dir",
            out,
        ],
        tmp_path / "cwd",
    )
    assert_one_error_line(proc, "model_args", "d_model")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing rewritten
    no_tmp_files(out)


# ----------------------------------------------------------------------------------------------
# 7. bad input: one clear line, nothing half-written
# ----------------------------------------------------------------------------------------------
def test_wrong_observation_size_is_one_error_line(dataset, tmp_path):
    bad = tmp_path / "data"
    bad.mkdir()
    shutil.copy(dataset / "push-v3.npz", bad / "push-v3.npz")
    arrays = gu.empty_episodes(2, 6)
    arrays["observations"] = np.zeros((2, gu.EPISODE_LEN + 1, OBS_DIM - 1), np.float32)
    gu.save_npz_atomic(str(bad / "reach-v3.npz"), arrays, gu.read_metadata(str(dataset / "reach-v3.npz")))
    out = tmp_path / "out"
    proc = run_cli(
        "extract_skills",
        [*TINY, "--extract-iters", "30", "--enhance-iters", "0", "--data-dir", bad, "--output-dir", out],
        tmp_path / "cwd",
    )
    assert_one_error_line(proc, "reach-v3.npz", "observations", "39")
    assert not out.exists() or not any(out.iterdir())


def test_task_missing_from_data_dir_is_one_error_line(dataset, tmp_path):
    out = tmp_path / "out"
    proc = run_cli(
        "extract_skills",
        [
            *with_flag(TINY, "--tasks", "reach,drawer-close"),
            "--extract-iters",
            "30",
            "--enhance-iters",
            "0",
            "--data-dir",
            dataset,
            "--output-dir",
            out,
        ],
        tmp_path / "cwd",
    )
    assert_one_error_line(proc, "drawer-close-v3")
    assert not out.exists() or not any(out.iterdir())


def test_checkpoint_of_another_format_version(tmp_path, skills_a):
    ck = torch.load(skills_a.out / "skills.pt", weights_only=True)
    ck["format_version"] = 999
    torch.save(ck, tmp_path / "v999.pt")
    with pytest.raises(gu.CheckpointError) as e:
        gu.load_checkpoint(str(tmp_path / "v999.pt"), "skill_model")
    msg = str(e.value)
    assert "format_version" in msg and "999" in msg and "v999.pt" in msg and "\n" not in msg
    with pytest.raises(gu.CheckpointError, match="format_version"):
        es.load_skill_model(str(tmp_path / "v999.pt"))
    # a policy checkpoint is not a skill model; a truncated file and a missing one are one line too
    ck["format_version"] = gu.CKPT_VERSION
    ck["kind"] = "policy"
    torch.save(ck, tmp_path / "policy.pt")
    with pytest.raises(gu.CheckpointError, match="kind"):
        gu.load_checkpoint(str(tmp_path / "policy.pt"), "skill_model")
    (tmp_path / "trunc.pt").write_bytes((skills_a.out / "skills.pt").read_bytes()[:1000])
    for p in ("trunc.pt", "missing.pt"):
        with pytest.raises(gu.CheckpointError) as e:
            gu.load_checkpoint(str(tmp_path / p), "skill_model")
        assert p in str(e.value) and "\n" not in str(e.value)


# ----------------------------------------------------------------------------------------------
# model configs: one source of defaults; a missing field takes its default; an older format is refused
# ----------------------------------------------------------------------------------------------
PARITY_FIELDS = ("codebook", "ema_decay", "decoder_embedding", "decoder_input_ln", "decoder_positions", "init")


def test_args_take_their_model_defaults_from_the_configs():
    """Args and the model configs agree by construction: every model flag's default is the config field's, and
    the config a default run builds is the config's default (the official layout)."""
    import train_policy as tp

    skill_fields = [f.name for f in dataclasses.fields(es.SkillModelConfig) if f.name not in ("obs_dim", "act_dim")]
    assert {n: getattr(es.Args(), n) for n in skill_fields} == {
        n: getattr(es.SkillModelConfig(), n) for n in skill_fields
    }
    assert es.model_config(es.Args(), gu.OBS_DIM) == es.SkillModelConfig()
    new = es.model_config(es.Args(), gu.OBS_DIM)
    assert (new.decoder_embedding, new.decoder_input_ln, new.codebook, new.init) == ("shared", True, "ema", "gpt2")
    assert es.Args().reseed_every == 0  # the EMA codebook without re-seeding (official)
    shared = set(f.name for f in dataclasses.fields(tp.PolicyConfig)) & set(f.name for f in dataclasses.fields(tp.Args))
    assert shared >= {
        "n_layers",
        "n_heads",
        "d_model",
        "dropout",
        "context_len",
        "prompt_len",
        "prompt_layernorm",
        "init",
    }
    assert all(getattr(tp.Args(), n) == getattr(tp.PolicyConfig(), n) for n in shared)
    assert (tp.Args().bc_hidden, tp.Args().bc_layers) == (tp.BCConfig().hidden, tp.BCConfig().n_layers)
    assert (tp.PolicyConfig().prompt_layernorm, tp.PolicyConfig().init) == (False, "gpt2")


def test_checkpoint_without_a_config_field_loads_with_its_default():
    """`model_args` that lack a field (one added within the format version) rebuild with the config's default,
    weights and all; a layout that does not fit the weights, or a field the config does not know, is one error
    line naming the checkpoint. The same for the policy's config."""
    from helpers import tiny_policy

    import train_policy as tp

    defaults = {n: getattr(es.SkillModelConfig(), n) for n in PARITY_FIELDS}
    model = tiny_skill_model(**defaults)
    args = dataclasses.asdict(model.cfg)
    old = {k: v for k, v in args.items() if k not in PARITY_FIELDS}
    loaded = gu.build_from_checkpoint(es.SkillModel, {"model_args": old, "model": model.state_dict()}, "old.pt")
    assert loaded.cfg == model.cfg
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in loaded.state_dict().items())
    # another layout (separate embeddings) does not fit the weights: the defaults matter
    with pytest.raises(gu.CheckpointError, match=r"old\.pt: field 'model': weights do not match"):
        other = {**old, "decoder_embedding": "separate"}
        gu.build_from_checkpoint(es.SkillModel, {"model_args": other, "model": model.state_dict()}, "old.pt")
    with pytest.raises(gu.CheckpointError, match=r"old\.pt: field 'model_args': n_codes not in SkillModelConfig"):
        gu.build_from_checkpoint(es.SkillModel, {"model_args": {**args, "n_codes": 8}, "model": {}}, "old.pt")

    policy = tiny_policy(context_len=3, prompt_len=2, prompt_layernorm=False, init="gpt2")
    old_policy = {k: v for k, v in dataclasses.asdict(policy.cfg).items() if k not in ("prompt_layernorm", "init")}
    ck = {"model_args": old_policy, "model": policy.state_dict()}
    assert gu.build_from_checkpoint(tp.SeqPolicy, ck, "old_policy.pt").cfg == policy.cfg


def test_checkpoint_of_an_older_format_version_is_refused(tmp_path, skills_a):
    """A checkpoint of an earlier layout (format version < CKPT_VERSION) is one line: the file, its version is
    older, re-train it; the loaders of both stages say the same."""
    import train_policy as tp

    ck = torch.load(skills_a.out / "skills.pt", weights_only=True)
    for kind, loader in (("skill_model", es.load_skill_model), ("policy", tp.load_policy)):
        torch.save({**ck, "kind": kind, "format_version": gu.CKPT_VERSION - 1}, tmp_path / f"old_{kind}.pt")
        with pytest.raises(gu.CheckpointError) as e:
            loader(str(tmp_path / f"old_{kind}.pt"))
        msg = str(e.value)
        assert f"old_{kind}.pt" in msg and "format_version" in msg and "older" in msg and "re-train" in msg
        assert "\n" not in msg


@pytest.mark.slow  # a tiny training (the fresh control is the shared skills_a run)
def test_enhancement_continues_the_extraction_optimiser(skills_a, dataset, tmp_path):
    """--enhance-optimizer continue: the final optimiser is the extraction's, its decoder entries stepped through
    extraction and enhancement and the frozen encoder's left at the extraction's count; fresh (the default,
    skills_a): a decoder-only AdamW stepped by the enhancement alone. A resume with the other setting is one error
    line before any work."""

    def steps(ck: dict, decoder_only: bool) -> dict:  # parameter name -> AdamW step count
        names = [n for n, _ in es.SkillModel(es.SkillModelConfig(**ck["model_args"])).named_parameters()]
        if decoder_only:
            names = [n for n in names if not n.startswith(("goal_encoder.", "vq.", "action_encoder."))]
        return {names[i]: int(v["step"]) for i, v in ck["optimizer"]["state"].items()}

    fresh = torch.load(skills_a.out / "skills.pt", weights_only=False)
    assert set(steps(fresh, decoder_only=True).values()) == {40}  # SKILLS_A_ARGS: 60 + 40
    args = [*with_flag(TINY, "--kmeans-init-step", "2"), "--extract-iters", "6", "--enhance-iters", "4"]
    args += ["--warmup-steps", "2", "--data-dir", dataset, "--output-dir", tmp_path / "continue"]
    run_stage("extract_skills", [*args, "--enhance-optimizer", "continue"], tmp_path)
    cont = steps(torch.load(tmp_path / "continue" / "skills.pt", weights_only=False), decoder_only=False)
    assert cont["goal_encoder.0.weight"] == 6 and cont["action_head.weight"] == 10
    proc = run_cli("extract_skills", [*with_flag(args, "--enhance-iters", "6"), "--resume"], tmp_path)
    assert_one_error_line(proc, "enhance_optimizer", "continue")
    assert "codes in use" not in proc.stdout  # refused before the labelling
