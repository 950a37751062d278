"""The paper's protocol pieces that are easy to get subtly wrong (issue: random goals, faithful
baselines, phase augmentation, bf16): the policy sampler's prompts and phase offsets on a hand-built
episode, the MH baselines' per-task heads, and the bf16 training path that a GPU takes.
"""

from __future__ import annotations

import contextlib
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import ACT_DIM, OBS_DIM, random_episodes, tiny_policy, tiny_skill_model

import collect_sac as cs
import extract_skills as es
import goskill_run as gr
import goskill_utils as gu
import train_policy as tp

H, K, K_STAR, TOP = 5, 3, 2, 2


def hand_built_seqs(kind: str, n_tasks: int = 2, n_ep: int = 3) -> dict:
    """Sequences whose entries name their own position: state[..., 0] = task, [..., 1] = episode,
    [..., 2] = position p; episode e of task i has return 100 * i + e (the last episode is the best)."""
    seqs = {}
    for i in range(n_tasks):
        W = gu.EPISODE_LEN - H + 1 if kind == "go-skill" else gu.EPISODE_LEN
        states = torch.zeros(n_ep, W, OBS_DIM)
        states[..., 0] = i
        states[..., 1] = torch.arange(n_ep)[:, None].float()
        states[..., 2] = torch.arange(W).float()
        targets = (torch.arange(W) % 7).repeat(n_ep, 1) if kind == "go-skill" else torch.zeros(n_ep, W, ACT_DIM)
        seqs[f"task{i}"] = {
            "rtg": torch.arange(W).float().repeat(n_ep, 1),
            "states": states,
            "tokens": None if kind == "go-skill" else targets.clone(),
            "targets": targets,
            "stride": H if kind == "go-skill" else 1,
            "returns": 100.0 * i + torch.arange(n_ep).float(),
        }
    return seqs


def test_prompts_are_the_tails_of_the_top_episodes():
    seqs = hand_built_seqs("go-skill")
    table = torch.randn(7, 4)
    p = tp.make_prompts(seqs, K_STAR, TOP, table)
    n_dec = (gu.EPISODE_LEN - H) // H + 1  # decisions at 0, H, ..., 500 - H
    for i in range(2):
        # best episodes first: episode 2, then 1
        assert p["states"][i, :, 0, 1].tolist() == [2.0, 1.0]
        for j in range(TOP):
            pos = p["states"][i, j, :, 2].tolist()
            assert pos == [H * (n_dec - 2), H * (n_dec - 1)]  # the last K* decision points of the episode
            assert p["timesteps"][i, j].tolist() == [n_dec - 2, n_dec - 1]
            assert torch.equal(p["tokens"][i, j], table[torch.tensor(pos).long() % 7])  # codebook rows of the labels
        assert p["target_return"][i] == 100.0 * i + 2


def test_sampler_prompt_changes_between_batches_and_belongs_to_the_task():
    seqs = hand_built_seqs("prompt-dt", n_ep=4)
    p = tp.make_prompts(seqs, K_STAR, TOP, None)
    sampler = tp.SequenceSampler(seqs, p, K, True, "cpu")
    gen = torch.Generator().manual_seed(0)
    seen = set()
    for _ in range(20):
        hist, prompt, target, mask, task = sampler.sample(4, gen)
        assert torch.equal(prompt[1][:, 0, 0], task.float())  # a prompt of the sequence's own task
        assert torch.equal(hist[1][:, 0, 0], task.float())
        assert (prompt[1][:, :, 1] >= 2).all()  # one of the two best episodes (2 and 3)
        assert (prompt[1][:, -1, 2] == gu.EPISODE_LEN - 1).all()  # ending at the episode's last step
        seen |= set(prompt[1][:, 0, 1].tolist())
    assert seen == {2.0, 3.0}  # drawn anew: both top episodes occur


@pytest.mark.parametrize("augment", [True, False])
def test_phase_augmented_sampler_produces_every_offset(augment):
    seqs = hand_built_seqs("go-skill")
    table = torch.randn(7, 4)
    sampler = tp.SequenceSampler(seqs, tp.make_prompts(seqs, K_STAR, TOP, table), K, augment, "cpu", table)
    gen = torch.Generator().manual_seed(1)
    offsets = set()
    for _ in range(50):
        hist, prompt, target, mask, task = sampler.sample(8, gen)
        pos = hist[1][..., 2]  # [B, K] window positions
        offsets |= set((pos[:, 0] % H).long().tolist())
        # decisions H steps apart while valid; the timestep is the decision index pos // H
        valid = mask[:, 1:] & mask[:, :-1]
        assert torch.equal((pos[:, 1:] - pos[:, :-1])[valid], torch.full_like(pos[:, 1:][valid], H))
        assert torch.equal(hist[3][mask], (pos[mask] // H).long())
        # the target is the label of the window at the same position; the token its codebook row
        assert torch.equal(target, pos.long() % 7) and torch.equal(hist[2], table[target])
        assert torch.equal(hist[0], pos)  # rtg aligned with the state (no shift)
        # a short window is left-aligned at the episode start, padded (masked) at the end
        assert mask[:, 0].all()
        assert (pos[:, -1] <= gu.EPISODE_LEN - H).all()
    assert offsets == (set(range(H)) if augment else {0})


@pytest.mark.parametrize("past_end", [True, False])
def test_windows_past_the_episode_end(past_end):
    """past_end: some windows start inside the episode and are cut short at its last decision (the default);
    --no-windows-past-end (the authors' r_blank = 0): a window is short only at the episode start."""
    seqs = hand_built_seqs("go-skill")
    table = torch.randn(7, 4)
    prompts = tp.make_prompts(seqs, K_STAR, TOP, table)
    sampler = tp.SequenceSampler(seqs, prompts, K, False, "cpu", table, past_end=past_end)
    n_dec = gu.EPISODE_LEN // H
    hist, _, _, mask, _ = sampler.sample(2000, torch.Generator().manual_seed(0))
    step, length = hist[3], mask.sum(1)
    cut_at_end = (length < K) & (step[:, 0] > 0)
    assert cut_at_end.any() == past_end
    assert ((step.gather(1, (length - 1)[:, None]).squeeze(1) == n_dec - 1) & (length < K)).any() == past_end
    assert (length[step[:, 0] > 0] == K).all() != past_end
    assert (step[:, 0] == 0).any() and (length < K).any()  # short histories at the start either way


@pytest.mark.parametrize("policy", ["go-skill", "prompt-dt"])
def test_default_windows_are_the_authors(policy):
    """By default GO-Skill's training windows never run past the episode end (the authors' r_blank = 0) and the
    flat DTs' do (Prompt-DT's get_batch); --windows-past-end lets GO-Skill's run past it too."""
    skill = tiny_skill_model() if policy == "go-skill" else None
    seqs = hand_built_seqs(policy)
    run = tp.PolicyData({}, skill, None, seqs, torch.zeros(OBS_DIM), torch.ones(OBS_DIM), H, 0)
    small = dict(policy=policy, n_layers=1, d_model=16, n_heads=2, context_len=K, prompt_len=K_STAR,
                 prompt_top_episodes=TOP)  # fmt: skip
    for past_end in (False, True):
        args = tp.Args(**small, **({"windows_past_end": True} if past_end else {}))
        sampler = tp.build_training(args, run, list(seqs), "cpu")[1]
        assert sampler.past_end == (past_end or policy != "go-skill")


def test_mh_policy_has_one_head_per_task():
    torch.manual_seed(0)
    pol = tiny_policy(
        max_timestep=50, dropout=0.0, context_len=K, prompt_len=K_STAR, use_prompt=False, n_task_heads=3
    ).eval()
    assert pol.head.out_features == 3 * ACT_DIM
    hist = (torch.rand(2, K), torch.randn(2, K, OBS_DIM), torch.rand(2, K, ACT_DIM), torch.arange(K).repeat(2, 1))
    with torch.no_grad():
        outs = [pol(hist, None, torch.tensor([t, t])) for t in range(3)]
        mixed = pol(hist, None, torch.tensor([0, 2]))
        # head t's output by hand: its slice of the head's weights
        h = pol.transformer(
            pol.embed_ln(pol.embed((pol.embed_rtg, pol.embed_state, pol.embed_token, pol.embed_time), *hist))
        )[:, 1::3]
        by_hand = torch.tanh(h @ pol.head.weight[ACT_DIM : 2 * ACT_DIM].T + pol.head.bias[ACT_DIM : 2 * ACT_DIM])
    assert not torch.allclose(outs[0], outs[1]) and not torch.allclose(outs[1], outs[2])  # heads differ
    assert torch.allclose(mixed[0], outs[0][0]) and torch.allclose(mixed[1], outs[2][1])  # chosen per sequence
    assert torch.allclose(outs[1], by_hand, atol=1e-6)


def test_bc_policy_ignores_everything_but_the_state():
    torch.manual_seed(0)
    bc = tp.BCPolicy(tp.BCConfig(hidden=32, n_layers=3)).eval()
    assert sum(isinstance(m, torch.nn.Linear) for m in bc.net) == 4  # 3 hidden layers + output
    s = torch.randn(2, K, OBS_DIM)
    a = bc((torch.rand(2, K), s, torch.rand(2, K, ACT_DIM), torch.arange(K).repeat(2, 1)), None, None)
    b = bc((torch.rand(2, K) + 5, s, torch.rand(2, K, ACT_DIM), torch.arange(K).repeat(2, 1) + 7), "p", torch.ones(2))
    assert torch.equal(a, b) and a.shape == (2, K, ACT_DIM)


# ----------------------------------------------------------------------------------------------
# bf16: the code path a GPU (and a CPU with AMX) takes, exercised here whatever the CPU
# ----------------------------------------------------------------------------------------------
def random_tasks_and_model():
    """Two tasks of 2 random episodes each, and a tiny skill model normalised on them."""
    rng = np.random.default_rng(0)
    raw = {t: random_episodes(rng, 2, reward_high=1.0) for t in ("a", "b")}
    model = tiny_skill_model()
    mean, std, act_std = gu.pooled_stats(raw)
    model.set_normalization(mean, std, act_std)
    return raw, model, mean, std


def extraction_args(**kw):
    """The Args fields the training steps read, tiny; overrides as keywords."""
    from types import SimpleNamespace

    base = dict(
        lr=1e-3,
        weight_decay=0.0,
        warmup_steps=1,
        grad_clip=1.0,
        n_skills=8,
        vq_alpha=0.25,
        extract_iters=4,
        kmeans_init_step=0,
        reseed_every=2,
        log_every=1,
        save_every=100,
        batch_per_task=16,
        no_resampling=False,
        focal_gamma=2.0,
        policy_loss="focal",
        prompt_layernorm=False,
        init="torch",
        return_scale=100.0,
    )
    return SimpleNamespace(**{**base, **kw})


def test_code_choice_is_fp32_under_bf16_autocast_and_matches_label_skills():
    model = tiny_skill_model()
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(6, gu.EPISODE_LEN + 1, OBS_DIM, generator=g)
    act = torch.rand(6, gu.EPISODE_LEN, ACT_DIM, generator=g) * 2 - 1
    starts = torch.arange(0, gu.EPISODE_LEN - H + 1)
    labels, _ = es.label_skills(model, obs, act, starts, normalized=True)  # fp32, no autocast
    ar = torch.arange(H + 1)
    ep = torch.arange(6).repeat_interleave(len(starts))
    t = starts.repeat(6)
    ow, aw = obs[ep[:, None], t[:, None] + ar], act[ep[:, None], t[:, None] + ar[:-1]]
    with torch.autocast("cpu", dtype=torch.bfloat16):
        z = model.skill_input(ow, aw)
        _, idx, _, _ = model(ow, aw, 0.25)  # the training forward's code choice
        z_bf16 = model.goal_encoder(ow[:, -1] - ow[:, 0])  # what the encoder gives inside autocast
    assert z.dtype == torch.float32 and z_bf16.dtype == torch.bfloat16
    assert torch.equal(idx, labels.flatten())  # the same code for every window, in training and in labelling
    # control: codes picked from the bf16 encoder output differ from the labels for some windows,
    # so the equality above is a real check of the fp32 path
    assert (model.vq.nearest(z_bf16) != labels.flatten()).any()


def test_multi_head_skills_start_from_the_warm_up_head_at_the_k_means_step():
    """MH-GO-Skill: before the codebook exists every window's index is 0, so the warm-up trains head 0 alone; at
    the k-means step every skill's head starts from it (lr 0 here, so nothing moves the heads after that)."""
    raw, _, mean, std = random_tasks_and_model()
    model = tiny_skill_model(multi_head=True)
    data = es.EpisodeData(raw, ["a", "b"], mean, std, "cpu")
    heads = lambda: model.action_head.weight.detach().view(model.M, ACT_DIM, -1).clone()
    first = heads()
    assert not torch.allclose(first[0], first[1])  # control: the heads start apart
    for kmeans_step, equal in ((0, False), (2, True)):  # at step 0 there is no warm-up to copy
        args = extraction_args(extract_iters=kmeans_step + 1, kmeans_init_step=kmeans_step, reseed_every=0, lr=0.0)
        opt, sched = gr.make_optimizer(model, args)
        es.run_extraction(
            model,
            data,
            args,
            opt,
            sched,
            torch.Generator().manual_seed(0),
            contextlib.nullcontext(),
            SimpleNamespace(add_scalar=lambda *a: None),
        )
        w = heads()
        assert all(torch.equal(w[j], first[0]) for j in range(model.M)) == equal, kmeans_step


@pytest.mark.parametrize("kind", ["go-skill", "prompt-dt", "mh-mtdt", "bc"])
def test_one_training_step_of_every_stage_under_bf16(kind):
    """Extraction, enhancement and policy steps run under bf16 autocast with finite losses and move the weights."""
    from types import SimpleNamespace

    amp = torch.autocast("cpu", dtype=torch.bfloat16)
    gen = torch.Generator().manual_seed(0)
    raw, model, mean, std = random_tasks_and_model()
    args = extraction_args(extract_iters=3, kmeans_init_step=1, reseed_every=1, batch_per_task=4)
    if kind == "go-skill":
        data = es.EpisodeData(raw, ["a", "b"], mean, std, "cpu")
        opt, sched = gr.make_optimizer(model, args)
        before = {k: v.clone() for k, v in model.state_dict().items()}

        class Writer:
            def add_scalar(self, *a):
                assert np.isfinite(a[1]), a

        es.run_extraction(model, data, args, opt, sched, gen, amp, Writer())
        assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items() if k.startswith("decoder."))
        labels, _ = es.label_skills(model, data.obs, data.act, torch.arange(0, gu.EPISODE_LEN - H + 1), normalized=True)
        index = es.build_skill_index(labels, torch.arange(0, gu.EPISODE_LEN - H + 1))
        params = es.freeze_encoder_and_codebook(model)
        opt_e = torch.optim.AdamW(params, lr=1e-3)
        mse = es.enhancement_step(model, opt_e, params, data, index, 8, args, gen, amp)
        assert torch.isfinite(mse)
    seqs = {
        t: tp.build_sequences(kind, raw[t], model if kind == "go-skill" else None, mean, std, 100.0, H)
        for t in ("a", "b")
    }
    table = tp.token_table_of(model if kind == "go-skill" else None)
    prompts = tp.make_prompts(seqs, K_STAR, TOP, table)
    sampler = tp.SequenceSampler(seqs, prompts, K, True, "cpu", table)
    pargs = SimpleNamespace(
        policy=kind,
        n_layers=1,
        n_heads=2,
        d_model=16,
        dropout=0.0,
        context_len=K,
        prompt_len=K_STAR,
        bc_hidden=16,
        bc_layers=2,
        **vars(args),
    )
    first = seqs["a"]
    policy = tp.build_policy(
        pargs, model if kind == "go-skill" else None, OBS_DIM, (first["rtg"].shape[1] - 1) // first["stride"] + 1, 2
    )
    opt_p, sched_p = gr.make_optimizer(policy, pargs)
    before = [p.clone() for p in policy.parameters()]
    loss, pred, target, mask = tp.policy_step(policy, opt_p, sched_p, sampler, pargs, gen, amp)
    assert torch.isfinite(loss)
    assert any(not torch.equal(a, b) for a, b in zip(before, policy.parameters()))


# ----------------------------------------------------------------------------------------------
# k-means initialisation, dead-code re-seeding and --focal-gamma in the training steps
# ----------------------------------------------------------------------------------------------
class RecordingWriter:
    def __init__(self):
        self.scalars = {}

    def add_scalar(self, tag, value, step):
        self.scalars.setdefault(tag, []).append((step, float(value)))


def test_kmeans_finds_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    x = torch.cat([c + 0.1 * torch.randn(60, 2, generator=g) for c in centres])
    found = es.kmeans(x, 4, 10, torch.Generator().manual_seed(1))
    d = torch.cdist(centres, found)
    assert (d.min(1).values < 0.05).all(), found  # every cluster found, at its mean
    assert sorted(d.argmin(1).tolist()) == [0, 1, 2, 3]  # one centre each


@pytest.mark.parametrize("reseed_every", [2, 10**6])
def test_dead_codes_are_reseeded_with_goal_embeddings(reseed_every, monkeypatch):
    """A code that no window picks (put far away right after k-means) is moved onto a goal embedding of the
    batch after --reseed-every steps; the control (no re-seeding in the run) leaves it where it was."""
    raw, model, mean, std = random_tasks_and_model()
    data = es.EpisodeData(raw, ["a", "b"], mean, std, "cpu")
    real = es.kmeans

    def kmeans_with_a_dead_code(x, k, iters, gen):
        centres = real(x, k, iters, gen)
        centres[0] = 1e3  # no goal embedding is near it
        return centres

    monkeypatch.setattr(es, "kmeans", kmeans_with_a_dead_code)
    args = extraction_args(reseed_every=reseed_every)
    opt, sched = gr.make_optimizer(model, args)
    writer = RecordingWriter()
    es.run_extraction(model, data, args, opt, sched, torch.Generator().manual_seed(0), contextlib.nullcontext(), writer)
    code0 = model.vq.codebook.detach()[0]
    with torch.no_grad():
        o, a = data.windows(*data.sample_per_task(64, H, torch.Generator().manual_seed(5)), H)
        z = model.skill_input(o, a)
    if reseed_every == 2:
        assert writer.scalars["charts/codes_reseeded"][0] == (1, 1.0)  # one dead code, at the first re-seed
        assert torch.cdist(code0[None], z).min() < 0.5 * torch.cdist(torch.full_like(code0, 1e3)[None], z).min()
        assert code0.abs().max() < 10
    else:
        assert "charts/codes_reseeded" not in writer.scalars
        assert torch.allclose(code0, torch.full_like(code0, 1e3), rtol=1e-3)


def test_no_code_is_reseeded_in_the_last_reseed_every_steps(monkeypatch):
    """Every code saved after extraction trained with the encoder and decoder for >= --reseed-every steps:
    with every window on code 0 (all others dead at every check), re-seeds happen at steps 1 and 3 of 6,
    not at step 5 (the old rule re-seeded on the very last step, straight into skills_extract.pt)."""
    raw, model, mean, std = random_tasks_and_model()
    data = es.EpisodeData(raw, ["a", "b"], mean, std, "cpu")
    monkeypatch.setattr(es.VectorQuantizer, "nearest", lambda self, z: torch.zeros(z.shape[:-1], dtype=torch.long))
    args = extraction_args(extract_iters=6, kmeans_init_step=0, reseed_every=2)
    opt, sched = gr.make_optimizer(model, args)
    writer = RecordingWriter()
    es.run_extraction(model, data, args, opt, sched, torch.Generator().manual_seed(0), contextlib.nullcontext(), writer)
    assert [step for step, _ in writer.scalars["charts/codes_reseeded"]] == [1, 3]
    # the schedule itself: the quick start's sizes (2000, k-means at 200, every 200) end at 1799, not 1999
    quick = SimpleNamespace(extract_iters=2000, kmeans_init_step=200, reseed_every=200)
    assert [s for s in range(2000) if es.VectorQuantizer.reseed_due(s, quick)] == list(range(399, 1800, 200))
    assert not any(
        es.VectorQuantizer.reseed_due(s, SimpleNamespace(extract_iters=50, kmeans_init_step=0, reseed_every=0))
        for s in range(50)
    )


def test_focal_gamma_reaches_the_policy_loss():
    """policy_step's loss is Eq. 9 with the args' gamma on the batch it drew (gamma 0: cross-entropy)."""
    raw, model, mean, std = random_tasks_and_model()
    seqs = {t: tp.build_sequences("go-skill", raw[t], model, mean, std, 100.0, H) for t in ("a", "b")}
    table = tp.token_table_of(model)
    sampler = tp.SequenceSampler(seqs, tp.make_prompts(seqs, K_STAR, TOP, table), K, True, "cpu", table)
    losses = {}
    for gamma in (0.0, 2.0, 5.0):
        args = extraction_args(
            focal_gamma=gamma, policy="go-skill", n_layers=1, n_heads=2, d_model=16, dropout=0.0, context_len=K
        )
        args.prompt_len, args.batch_per_task = K_STAR, 8
        torch.manual_seed(0)
        policy = tp.build_policy(args, model, OBS_DIM, (seqs["a"]["rtg"].shape[1] - 1) // seqs["a"]["stride"] + 1, 2)
        opt, sched = gr.make_optimizer(policy, args)
        policy.eval()  # the same logits before and inside the step (no dropout anyway)
        hist, prompt, target, mask, task = sampler.sample(8, torch.Generator().manual_seed(7))
        with torch.no_grad():
            logits = policy(hist, prompt, task)
        p = torch.softmax(logits.float(), -1).gather(-1, target[..., None])[..., 0]
        want = ((-((1 - p) ** gamma) * p.log()) * mask).sum() / mask.sum()
        loss = tp.policy_step(
            policy, opt, sched, sampler, args, torch.Generator().manual_seed(7), contextlib.nullcontext()
        )[0]
        assert loss.item() == pytest.approx(want.item(), rel=1e-5), gamma
        losses[gamma] = loss.item()
    assert losses[0.0] > losses[2.0] > losses[5.0]  # the gamma of the args, not a fixed one


def test_policy_loss_ignores_padding():
    """Windows that start before the episode are padded; policy_step averages the loss over real positions
    only (the padded ones repeat the last decision and must not count twice)."""
    raw, model, mean, std = random_tasks_and_model()
    seqs = {t: tp.build_sequences("go-skill", raw[t], model, mean, std, 100.0, H) for t in ("a", "b")}
    table, k_long = tp.token_table_of(model), 40  # a long history: about a third of the windows are padded
    sampler = tp.SequenceSampler(seqs, tp.make_prompts(seqs, K_STAR, TOP, table), k_long, True, "cpu", table)
    args = extraction_args(policy="go-skill", n_layers=1, n_heads=2, d_model=16, dropout=0.0, context_len=k_long)
    args.prompt_len, args.batch_per_task, args.policy_loss = K_STAR, 8, "ce"
    torch.manual_seed(0)
    policy = tp.build_policy(args, model, OBS_DIM, (seqs["a"]["rtg"].shape[1] - 1) // seqs["a"]["stride"] + 1, 2)
    opt, sched = gr.make_optimizer(policy, args)
    policy.eval()
    hist, prompt, target, mask, task = sampler.sample(8, torch.Generator().manual_seed(3))
    assert (~mask).sum() >= 10 and mask.sum() >= 10  # the case under test: real and padded positions
    with torch.no_grad():
        per_pos = F.cross_entropy(policy(hist, prompt, task).float().transpose(1, 2), target, reduction="none")
    loss = tp.policy_step(policy, opt, sched, sampler, args, torch.Generator().manual_seed(3), contextlib.nullcontext())
    assert loss[0].item() == pytest.approx(per_pos[mask].mean().item(), rel=1e-5)
    assert abs(per_pos[mask].mean() - per_pos.mean()) > 1e-3  # padding would have moved it


# ----------------------------------------------------------------------------------------------
# the GPU path's host syncs and device round trips, checked on the CPU
# ----------------------------------------------------------------------------------------------
def test_training_steps_make_no_host_syncs(monkeypatch):
    """`.item()`, `.tolist()` and bool() of a tensor force a CUDA host sync: none in the stages' hot loops (log time
    only). Counted where the stage files call them (torch's own CPU-side step counters do not sync)."""
    import sys
    from pathlib import Path
    from types import SimpleNamespace

    stage_files = {str(Path(m.__file__).resolve()) for m in (cs, es, tp)}
    calls = []
    for name in ("item", "tolist", "__bool__", "__int__", "__float__"):
        real = getattr(torch.Tensor, name)

        def counting(self, *a, _real=real, _name=name, **k):
            caller = sys._getframe(1).f_code
            if str(Path(caller.co_filename).resolve()) in stage_files:
                calls.append(f"{_name} in {caller.co_name}")
            return _real(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, name, counting)
    amp = torch.autocast("cpu", enabled=False)
    gen = torch.Generator().manual_seed(0)
    raw, model, mean, std = random_tasks_and_model()
    data = es.EpisodeData(raw, ["a", "b"], mean, std, "cpu")
    args = extraction_args(
        extract_iters=8,
        reseed_every=10**6,
        log_every=10**6,
        save_every=10**6,
        batch_per_task=4,
        policy="go-skill",
        n_layers=1,
        n_heads=2,
        d_model=16,
        dropout=0.0,
        context_len=K,
        prompt_len=K_STAR,
    )
    writer = SimpleNamespace(add_scalar=lambda *a: None)
    opt, sched = gr.make_optimizer(model, args)
    per_run = []
    for n in (4, 12):  # steps 1..n-1: no k-means, no re-seeding; the last step logs (its syncs are allowed)
        calls.clear()
        es.run_extraction(
            model, data, SimpleNamespace(**{**vars(args), "extract_iters": n}), opt, sched, gen, amp, writer, start=1
        )
        per_run.append(list(calls))
    assert per_run[0] == per_run[1], f"extraction: host syncs grow with the number of steps: {per_run}"
    starts = torch.arange(0, gu.EPISODE_LEN - H + 1)
    labels, _ = es.label_skills(model, data.obs, data.act, starts, normalized=True)
    index = es.build_skill_index(labels, starts)
    params = es.freeze_encoder_and_codebook(model)
    opt_e = torch.optim.AdamW(params, lr=1e-3)
    seqs = {t: tp.build_sequences("go-skill", raw[t], model, mean, std, 100.0, H) for t in ("a", "b")}
    table = tp.token_table_of(model)
    sampler = tp.SequenceSampler(seqs, tp.make_prompts(seqs, K_STAR, TOP, table), K, True, "cpu", table)
    policy = tp.build_policy(args, model, OBS_DIM, 100, 2)
    opt_p, sched_p = gr.make_optimizer(policy, args)
    calls.clear()
    for _ in range(3):
        es.enhancement_step(model, opt_e, params, data, index, 8, args, gen, amp)
    assert calls == [], f"enhancement steps: {calls}"
    per_run = []
    for n in (3, 9):  # only the end-of-loop finiteness check syncs, whatever the number of steps
        calls.clear()
        losses = tp.train_steps(policy, opt_p, sched_p, sampler, args, gen, amp, n, start=1)
        per_run.append(list(calls))
        assert losses.shape == (n,) and torch.isfinite(losses).all()
    assert per_run[0] == per_run[1] and len(per_run[0]) <= 1, f"policy steps: {per_run}"


def test_generator_state_of_another_device_type_is_refused():
    gen = torch.Generator()
    state = gen.get_state()
    gu.restore_generator(gen, state.clone(), "x.pt")  # same kind: restored
    with pytest.raises(gu.CheckpointError, match=r"x\.pt: field 'generator': saved by a run on another device"):
        gu.restore_generator(gen, torch.zeros(16, dtype=torch.uint8), "x.pt")  # a CUDA generator's state size


def test_checkpoint_loads_to_cpu_and_moves_with_the_model(tmp_path):
    """A checkpoint is loaded to the CPU whatever device saved it; optimiser state follows the parameters."""
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    ck = {
        "format_version": gu.CKPT_VERSION,
        "kind": "skill_model",
        "model": model.state_dict(),
        "optimizer": opt.state_dict(),
        "generator": torch.Generator().get_state(),
    }
    torch.save(ck, tmp_path / "ck.pt")
    loaded = gu.load_checkpoint(str(tmp_path / "ck.pt"), "skill_model")
    assert all(v.device.type == "cpu" for v in loaded["model"].values())
    assert loaded["generator"].dtype == torch.uint8 and loaded["generator"].device.type == "cpu"
    model2 = torch.nn.Linear(3, 2)
    opt2 = torch.optim.AdamW(model2.parameters())
    model2.load_state_dict(loaded["model"])
    opt2.load_state_dict(loaded["optimizer"])
    st = opt2.state[next(iter(model2.parameters()))]
    assert st["exp_avg"].device == next(iter(model2.parameters())).device
    assert st["step"].device.type == "cpu"  # AdamW's step counter stays on the CPU (no per-parameter sync)


def test_policy_saves_fall_on_save_every_snapshot_every_and_the_last_step():
    # train_loop's and MTDiff-P's rule, by hand: --save-every 5, --snapshot-every 3, --iters 10
    args = SimpleNamespace(save_every=5, snapshot_every=3, iters=10)
    assert [s for s in range(1, 11) if tp.save_due(s, args)] == [3, 5, 6, 9, 10]
    args.snapshot_every = 0
    assert [s for s in range(1, 11) if tp.save_due(s, args)] == [5, 10]


def test_train_loop_refuses_a_hook_without_its_period():
    args = SimpleNamespace(save_every=5, snapshot_every=0, iters=10)
    for hook, every in ((print, 0), (None, 5)):
        with pytest.raises(ValueError, match="hook and hook_every"):
            tp.train_loop(args, None, None, None, None, None, None, 0, None, None, hook=hook, hook_every=every)
