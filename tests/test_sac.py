"""Stage 1's SAC, piece by piece: the replay rows, the twin critic, the TD target, and the whole
update step against a plain re-implementation of CleanRL's (two nn.Linear critics,
torch.distributions, for-loop Adam, parameter-by-parameter Polyak update).

The fast SAC of collect_sac.py computes the same algorithm differently (docs/data.md, "SAC speed");
these tests fail if a change of the computation changes the algorithm.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import collect_sac as cs
import goskill_utils as gu

CPU = torch.device("cpu")


def numbered_episodes(n: int = 2) -> dict:
    """Episodes whose every row says where it is: observation (e, t) = e*1000 + t, action and reward
    (e, s) = e*1000 + s, a terminal at episode 1 step 7."""
    d = gu.empty_episodes(n, 3)
    e, t = np.meshgrid(np.arange(n), np.arange(gu.EPISODE_LEN + 1), indexing="ij")
    d["observations"][:] = (e * 1000 + t)[..., None]
    d["actions"][:] = (e * 1000 + t)[:, :-1, None]
    d["rewards"][:] = (e * 1000 + t)[:, :-1]
    d["terminals"][min(1, n - 1), 7] = True
    return d


def test_replay_batch_reads_the_right_rows():
    d = numbered_episodes()
    k = torch.tensor([0, 499, 500, 507, 999])
    obs, act, rew, done, nxt = cs.Replay(d, CPU).batch(k)
    es = [(0, 0), (0, 499), (1, 0), (1, 7), (1, 499)]  # (episode, step) of each transition
    want = torch.tensor([e * 1000 + s for e, s in es], dtype=torch.float32)
    assert torch.equal(obs[:, 0], want) and torch.equal(obs[:, -1], want)  # all 39 floats of the row
    assert torch.equal(nxt[:, 0], want + 1)  # the next state: s_{t+1}, s_500 for the last step
    assert torch.equal(act[:, 0], want) and torch.equal(rew, want)
    assert torch.equal(done, torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0]))  # the timeout at step 500 bootstraps


def test_replay_samples_only_transitions_seen():
    d = numbered_episodes()
    torch.manual_seed(0)
    obs, *_ = cs.Replay(d, CPU).sample(3, 2000)
    assert set(obs[:, 0].tolist()) == {0.0, 1.0, 2.0}


def test_replay_is_a_view_of_the_dataset():
    """Steps stored after the Replay is made are visible to it (no copy at construction)."""
    d = numbered_episodes()
    replay = cs.Replay(d, CPU)
    d["observations"][1, 3] = -5.0
    assert torch.equal(replay.observation(gu.EPISODE_LEN + 1 + 3), torch.full((gu.OBS_DIM,), -5.0))


def two_linear_critics(twin) -> list[nn.Sequential]:
    """The members of a TwinQ as CleanRL's SoftQNetwork layout: Linear-ReLU-Linear-ReLU-Linear."""
    out = []
    for i in range(2):
        layers = []
        for j, (w, b) in enumerate(zip(twin.weights, twin.biases)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i, 0])
            layers += [lin, nn.ReLU()] if j < len(twin.weights) - 1 else [lin]
        out.append(nn.Sequential(*layers))
    return out


def test_twin_q_is_two_independent_critics():
    TwinQ = cs.TwinQ
    torch.manual_seed(0)
    twin = TwinQ()
    q1, q2 = two_linear_critics(twin)
    obs, act = torch.randn(32, gu.OBS_DIM), torch.rand(32, gu.ACT_DIM) * 2 - 1
    x = torch.cat([obs, act], 1)
    torch.testing.assert_close(twin(obs, act), torch.stack([q1(x)[:, 0], q2(x)[:, 0]]))
    assert not torch.equal(twin.weights[0][0], twin.weights[0][1])  # two different initialisations
    for w, b in zip(twin.weights, twin.biases):  # nn.Linear's init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        bound = w.shape[1] ** -0.5
        assert w.abs().max() <= bound and w.abs().max() > 0.9 * bound and b.abs().max() <= bound


def cleanrl_action(actor, x):
    """CleanRL's Actor.get_action (action scale 1, bias 0), with torch.distributions."""
    mean, log_std = actor(x)
    normal = torch.distributions.Normal(mean, log_std.exp())
    x_t = normal.rsample()
    y_t = torch.tanh(x_t)
    log_prob = (normal.log_prob(x_t) - torch.log(1 - y_t.pow(2) + 1e-6)).sum(1, keepdim=True)
    return y_t, log_prob


def test_td_target_by_hand_on_two_transitions():
    """y = r + gamma (1 - done) (min_i Q'_i(s', a') - alpha log pi(a'|s')): a terminal transition gets
    y = r, a non-terminal one the bootstrapped value computed here with CleanRL's own formulas."""
    args = cs.Args(gamma=0.9)
    torch.manual_seed(1)
    agent = cs.SAC(args, CPU)
    agent.alpha = torch.tensor(0.3)
    with torch.no_grad():  # targets apart from the online critics, as after some Polyak updates
        for p in agent.qf_target.parameters():
            p.add_(0.05 * torch.randn_like(p))
    d = numbered_episodes(1)
    d["observations"][0, :3] = torch.randn(3, gu.OBS_DIM).numpy()
    d["rewards"][0, :2] = [1.5, -2.0]
    d["terminals"][0] = False
    d["terminals"][0, 1] = True
    obs, act, rew, done, nxt = cs.Replay(d, CPU).batch(torch.tensor([0, 1]))

    torch.manual_seed(7)
    y = agent.td_target(rew, done, nxt)
    torch.manual_seed(7)
    with torch.no_grad():
        a2, logp = cleanrl_action(agent.actor, nxt)
        q1, q2 = two_linear_critics(agent.qf_target)
        x = torch.cat([nxt, a2], 1)
        soft_v = torch.min(q1(x), q2(x)) - 0.3 * logp
    assert y[1].item() == pytest.approx(-2.0)  # terminal: no bootstrap
    assert y[0].item() == pytest.approx(1.5 + 0.9 * soft_v[0, 0].item(), rel=1e-5)
    assert abs(y[0].item() - 1.5) > 1e-3  # the bootstrap term is there


@pytest.mark.parametrize("autotune", [True, False])
def test_update_equals_cleanrl_step(autotune):
    """Six updates of collect_sac.SAC and of CleanRL's loop body (same start, same batches, same RNG)
    end with the same actor, critics, targets and temperature."""
    args = cs.Args(autotune=autotune, alpha=0.1)
    torch.manual_seed(3)
    agent = cs.SAC(args, CPU)
    actor = copy.deepcopy(agent.actor)
    qf1, qf2 = two_linear_critics(agent.qf)
    start_actor, start_q1 = copy.deepcopy(actor), copy.deepcopy(qf1)
    qf1_t, qf2_t = two_linear_critics(agent.qf_target)
    q_opt = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=args.q_lr, foreach=False)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.policy_lr, foreach=False)
    log_alpha = torch.zeros(1, requires_grad=True)
    a_opt = torch.optim.Adam([log_alpha], lr=args.q_lr, foreach=False)
    alpha = log_alpha.exp().item() if autotune else args.alpha

    g = torch.Generator().manual_seed(0)
    batches = [
        (
            torch.randn(64, gu.OBS_DIM, generator=g),
            torch.rand(64, gu.ACT_DIM, generator=g) * 2 - 1,
            torch.randn(64, generator=g),
            (torch.rand(64, generator=g) < 0.2).float(),
            torch.randn(64, gu.OBS_DIM, generator=g),
        )
        for _ in range(6)
    ]
    torch.manual_seed(11)
    for step, batch in enumerate(batches):
        agent.update(*batch, step)
    torch.manual_seed(11)
    for step, (obs, act, rew, done, nxt) in enumerate(batches):  # CleanRL, sac_continuous_action.py
        with torch.no_grad():
            na, nlp = cleanrl_action(actor, nxt)
            x = torch.cat([nxt, na], 1)
            min_q = torch.min(qf1_t(x), qf2_t(x)) - alpha * nlp
            target = rew + (1 - done) * args.gamma * min_q.view(-1)
        x = torch.cat([obs, act], 1)
        qf_loss = F.mse_loss(qf1(x).view(-1), target) + F.mse_loss(qf2(x).view(-1), target)
        q_opt.zero_grad()
        qf_loss.backward()
        q_opt.step()
        if step % args.policy_frequency == 0:
            for _ in range(args.policy_frequency):
                pi, log_pi = cleanrl_action(actor, obs)
                x = torch.cat([obs, pi], 1)
                actor_loss = (alpha * log_pi - torch.min(qf1(x), qf2(x))).mean()
                actor_opt.zero_grad()
                actor_loss.backward()
                actor_opt.step()
                if autotune:
                    with torch.no_grad():
                        _, log_pi = cleanrl_action(actor, obs)
                    alpha_loss = (-log_alpha.exp() * (log_pi + -4.0)).mean()
                    a_opt.zero_grad()
                    alpha_loss.backward()
                    a_opt.step()
                    alpha = log_alpha.exp().item()
        if step % args.target_network_frequency == 0:
            for net, tgt in ((qf1, qf1_t), (qf2, qf2_t)):
                for p, tp in zip(net.parameters(), tgt.parameters()):
                    tp.data.copy_(args.tau * p.data + (1 - args.tau) * tp.data)

    tol = dict(rtol=1e-4, atol=1e-5)
    for ours, ref in ((agent.actor, actor),):
        for p, q in zip(ours.parameters(), ref.parameters()):
            torch.testing.assert_close(p, q, **tol)
    for twin, pair in ((agent.qf, (qf1, qf2)), (agent.qf_target, (qf1_t, qf2_t))):
        for mine, ref in zip(two_linear_critics(twin), pair):
            for p, q in zip(mine.parameters(), ref.parameters()):
                torch.testing.assert_close(p, q, **tol)
    assert agent.alpha.item() == pytest.approx(alpha, rel=1e-5)
    if autotune:
        assert alpha != 1.0  # the temperature moved
    # the updates did move the networks: the comparison is not between two untouched copies
    assert not torch.allclose(actor.fc1.weight, start_actor.fc1.weight, atol=1e-4)
    assert not torch.allclose(qf1[0].weight, start_q1[0].weight, atol=1e-4)


@pytest.mark.parametrize("native", [True, False])
def test_medium_matmul_precision_only_where_the_cpu_has_bf16(monkeypatch, native):
    """--matmul-precision medium (default) bought nothing on an AVX-512 CPU without avx512_bf16 / AMX (bit-identical
    updates, 0.82-1.00x `highest`'s speed): there sac_setup keeps `highest`; `highest` stays `highest`."""
    monkeypatch.setattr(cs, "native_bf16", lambda device: native)
    before = torch.get_float32_matmul_precision()
    try:
        cs.sac_setup("reach-v3", cs.Args(cuda=False))
        assert torch.get_float32_matmul_precision() == ("medium" if native else "highest")
        cs.sac_setup("reach-v3", cs.Args(cuda=False, matmul_precision="highest"))
        assert torch.get_float32_matmul_precision() == "highest"
    finally:
        torch.set_float32_matmul_precision(before)
