"""Tests of bear_pp.py against the paper (Eq. 5, 10, 12, 13) and the BEAR-QL reference facts
(rlkit's BEARTrainer in rail-berkeley/d4rl_evaluations), not against itself. Run: pytest tests/test_bear_pp.py"""
import copy
import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import bear_pp  # noqa: E402
from helpers import HANG_GUARD_S, write_dataset  # noqa: E402

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bear_pp.py")


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread, like the script's default (--threads 1): far faster on a busy machine."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture
def float64():
    """Double precision, so that two different but equivalent computations agree to ~1e-12."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


# ----------------------------------------------------------------------------------------------
# MMD (rlkit: laplacian exp(-sum|x-y| / (2 sigma)), gaussian exp(-sum (x-y)^2 / (2 sigma)),
# MMD = sqrt(kxx + kyy - 2 kxy + 1e-6))
# ----------------------------------------------------------------------------------------------

def make_opts(nets, log_alpha, args):
    """The script's four Adams, by name (as in bear_pp.main)."""
    return {"actor": torch.optim.Adam(nets["actor"].parameters(), lr=args.lr_actor),
            "critic": torch.optim.Adam(nets["critic"].parameters(), lr=args.lr_critic),
            "vae": torch.optim.Adam(nets["vae"].parameters(), lr=args.lr_vae),
            "alpha": torch.optim.Adam([log_alpha], lr=args.lr_alpha)}

def mmd_double_loop(x, y, kernel, sigma):
    out = []
    for b in range(x.shape[0]):
        def k(u, v):
            d = (u - v).abs().sum() if kernel == "laplacian" else ((u - v) ** 2).sum()
            return math.exp(-float(d) / (2 * sigma))
        xs, ys = x[b], y[b]
        kxx = sum(k(u, v) for u in xs for v in xs) / (len(xs) ** 2)
        kyy = sum(k(u, v) for u in ys for v in ys) / (len(ys) ** 2)
        kxy = sum(k(u, v) for u in xs for v in ys) / (len(xs) * len(ys))
        out.append(math.sqrt(kxx + kyy - 2 * kxy + 1e-6))
    return torch.tensor(out)


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_mmd_matches_double_loop(kernel):
    g = torch.Generator().manual_seed(0)
    x, y = torch.randn(3, 4, 2, generator=g), torch.randn(3, 5, 2, generator=g) + 1.0
    for sigma in (0.7, 20.0):
        got = bear_pp.mmd(x, y, kernel, sigma)
        assert got.shape == (3,)
        torch.testing.assert_close(got, mmd_double_loop(x, y, kernel, sigma).float(), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("kernel", ["laplacian", "gaussian"])
def test_mmd_zero_for_identical_samples_and_symmetric(kernel):
    g = torch.Generator().manual_seed(1)
    x, y = torch.randn(4, 4, 3, generator=g), torch.randn(4, 4, 3, generator=g) * 3
    same = bear_pp.mmd(x, x.clone(), kernel, 1.0)
    torch.testing.assert_close(same, torch.full((4,), math.sqrt(1e-6)), rtol=1e-3, atol=1e-6)  # only the 1e-6
    torch.testing.assert_close(bear_pp.mmd(x, y, kernel, 1.0), bear_pp.mmd(y, x, kernel, 1.0))
    assert (bear_pp.mmd(x, y, kernel, 1.0) > 0.1).all()  # different sample sets are far apart


# ----------------------------------------------------------------------------------------------
# The target: 0.75 min + 0.25 max of the target critics per sample, max over the samples
# ----------------------------------------------------------------------------------------------
def test_bear_target_by_hand():
    class FixedActor:
        def sample(self, s, n, generator=None):
            self.n = n
            a = torch.tensor([[1.0, 2.0, -1.0], [0.5, -3.0, 0.0]]).unsqueeze(-1)  # (B=2, n=3, A=1)
            return a, a

    def critic_t(s, a):  # Q1' = a, Q2' = 2a - 1
        return a.squeeze(-1), 2 * a.squeeze(-1) - 1

    # state 0: a=1 -> (1, 1): 1;  a=2 -> (2, 3): .75*2+.25*3 = 2.25;  a=-1 -> (-1, -3): -2.25-.25 = -2.5
    #          max = 2.25 -> y = 1 + 0.9 * 2.25 = 3.025
    # state 1: a=.5 -> (.5, 0): .125;  a=-3 -> (-3, -7): -6;  a=0 -> (0, -1): -.75;  max = .125,
    #          terminal -> y = 2
    actor = FixedActor()
    y = bear_pp.bear_target(critic_t, actor, torch.tensor([1.0, 2.0]), torch.zeros(2, 5),
                            torch.tensor([1.0, 0.0]), 0.9, 3, 0.75)
    torch.testing.assert_close(y, torch.tensor([3.025, 2.0]))
    assert actor.n == 3
    # With only the second sample: y0 = 1 + .9 * 2.25 still, and a pure min target would give 1 + .9 * 2
    assert not torch.allclose(y[0], torch.tensor(1 + 0.9 * 2.0))


# ----------------------------------------------------------------------------------------------
# Networks, VAE loss, Lagrange multiplier
# ----------------------------------------------------------------------------------------------
def test_networks_follow_the_reference():
    actor, critic, vae = bear_pp.Actor(5, 3, 2.0), bear_pp.Critic(5, 3), bear_pp.VAE(5, 3, 2.0)
    assert [m.out_features for m in actor.net if isinstance(m, nn.Linear)] == [256, 256, 6]
    assert [m.out_features for m in critic.q1 if isinstance(m, nn.Linear)] == [256, 256, 1]
    assert [m.out_features for m in vae.encoder if isinstance(m, nn.Linear)] == [750, 750, 12]  # latent 2|A|
    assert vae.decoder[0].in_features == 5 + 6
    # log_std clamped to [-5, 2]: with a zero last layer and bias (mean 0, log_std +-10)
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        for log_std, expected in ((10.0, math.exp(2)), (-10.0, math.exp(-5))):
            actor.net[-1].bias.copy_(torch.tensor([0.0] * 3 + [log_std] * 3))
            a, u = actor.sample(torch.zeros(1, 5), 20000)
            assert abs(u.std().item() / expected - 1) < 0.03
            assert a.abs().max() <= 2.0 and torch.allclose(a, 2.0 * torch.tanh(u))
        assert torch.equal(actor(torch.zeros(1, 5)), torch.zeros(1, 3))  # deterministic: max_action tanh(mean)
        b_actions, b_u = vae.sample(torch.zeros(7, 5), 4)
        assert b_actions.shape == (7, 4, 3) and torch.allclose(b_actions, 2.0 * torch.tanh(b_u))


def test_vae_loss_direct():
    g = torch.Generator().manual_seed(2)
    recon, a = torch.randn(6, 3, generator=g), torch.randn(6, 3, generator=g)
    mean, std = torch.randn(6, 4, generator=g), torch.rand(6, 4, generator=g) + 0.2
    mse = sum(float((recon[i, j] - a[i, j]) ** 2) for i in range(6) for j in range(3)) / 18
    kl = sum(0.5 * (float(std[i, j]) ** 2 + float(mean[i, j]) ** 2 - 1 - 2 * math.log(float(std[i, j])))
             for i in range(6) for j in range(4)) / 24
    assert bear_pp.vae_loss(recon, a, mean, std).item() == pytest.approx(mse + 0.5 * kl, rel=1e-5)
    assert bear_pp.vae_loss(a, a, torch.zeros(6, 4), torch.ones(6, 4)).item() == pytest.approx(0.0, abs=1e-7)


def test_lagrange_multiplier_rises_falls_and_stays_clamped():
    for c, direction in ((0.3, 1), (0.01, -1)):  # MMD > epsilon: alpha rises; MMD < epsilon: it falls
        log_alpha = nn.Parameter(torch.zeros(()))
        opt = torch.optim.Adam([log_alpha], lr=1e-3)
        for step in range(1, 4):
            bear_pp.lagrange_step(log_alpha, opt, torch.tensor(c), 0.05)
            assert log_alpha.item() == pytest.approx(direction * step * 1e-3, rel=1e-3)  # Adam: lr per step
    for c, bound in ((1.0, 10.0), (0.0, -5.0)):  # log alpha clamped to [-5, 10]
        log_alpha = nn.Parameter(torch.zeros(()))
        big = torch.optim.Adam([log_alpha], lr=4.0)
        for _ in range(5):
            bear_pp.lagrange_step(log_alpha, big, torch.tensor(c), 0.05)
        assert log_alpha.item() == bound


# ----------------------------------------------------------------------------------------------
# GP (Eq. 10) and CR weights (Eq. 12)
# ----------------------------------------------------------------------------------------------
class LinearQ(nn.Module):
    """Q(s, a) = w . a + |s|^2 on x = [s, a]: grad_a Q = w exactly."""

    def __init__(self, w):
        super().__init__()
        self.w = nn.Parameter(torch.tensor(w))

    def forward(self, x):
        s, a = x[:, :-len(self.w)], x[:, -len(self.w):]
        return (a @ self.w + s.pow(2).sum(-1))[:, None]


class LinearCritic(nn.Module):
    def __init__(self, w1, w2):
        super().__init__()
        self.q1, self.q2 = LinearQ(w1), LinearQ(w2)
        self.w1, self.w2 = self.q1.w, self.q2.w


def test_gradient_penalty_closed_form():
    critic = LinearCritic([3.0, 4.0], [0.3, 0.4])  # norms 5 and 0.5
    s, a = torch.randn(7, 2), torch.rand(7, 2) * 2 - 1
    gp, norms = bear_pp.gradient_penalty(critic, s, a, 1.0)
    assert gp.item() == pytest.approx((5 - 1) ** 2)  # relu(5 - 1)^2 + relu(0.5 - 1)^2
    torch.testing.assert_close(norms, torch.tensor([[5.0] * 7, [0.5] * 7]))
    gp.backward()  # the penalty trains the critic: d/dw1 (|w1| - 1)^2 = 2 (|w1| - 1) w1 / |w1|
    torch.testing.assert_close(critic.w1.grad, 2 * 4 * torch.tensor([3.0, 4.0]) / 5)
    torch.testing.assert_close(critic.w2.grad, torch.zeros(2))
    assert bear_pp.gradient_penalty(critic, s, a, 6.0)[0].item() == 0.0  # both norms below k


def test_gradient_penalty_matches_td3bc_pp():
    """BEAR++ uses TD3BC++'s GP unchanged (same critic architecture, same function semantics)."""
    import td3bc_pp
    torch.manual_seed(3)
    ours, theirs = bear_pp.Critic(4, 2), td3bc_pp.Critic(4, 2)
    theirs.load_state_dict(ours.state_dict())
    s, a = torch.randn(9, 4), torch.rand(9, 2) * 2 - 1
    gp, norms = bear_pp.gradient_penalty(ours, s, a, 0.05)
    gp_ref, norms_ref = td3bc_pp.gradient_penalty(theirs, s, a, 0.05)
    torch.testing.assert_close(gp, gp_ref)
    torch.testing.assert_close(norms, norms_ref)


def test_gp_actions_random_repeats_states_in_the_box():
    s, a = torch.randn(5, 3), torch.zeros(5, 2)
    s_rep, a_rep = bear_pp.gp_pairs("random", s, a, None, 16, 0.4)
    assert s_rep.shape == (80, 3) and a_rep.shape == (80, 2)
    assert torch.equal(s_rep[5:10], s) and a_rep.abs().max() <= 0.4 and a_rep.std() > 0.1


def test_cr_weights():
    q = torch.tensor([2.0, -1.0, 5.0, 0.5], requires_grad=True)
    w = bear_pp.cr_weights(q * 1.0)
    torch.testing.assert_close(w, torch.tensor([0.5, 0.0, 1.0, 0.25]))
    assert not w.requires_grad and w.min() == 0 and w.max() == 1
    torch.testing.assert_close(bear_pp.cr_weights(torch.full((3,), 7.0)), torch.ones(3))  # max == min


def test_behaviour_q_is_the_mean_over_critics_and_samples():
    def critic(s, a):  # Q1 = sum(a), Q2 = 3 sum(a): the mean over the critics is 2 sum(a)
        return a.sum(-1) + 0 * s.sum(-1, keepdim=True), 3 * a.sum(-1)
    beta = torch.tensor([[[1.0, 0.0], [0.0, 3.0], [1.0, 1.0], [2.0, 0.0]],
                         [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-4.0, 0.0]]])  # (B=2, n=4, A=2)
    torch.testing.assert_close(bear_pp.behaviour_q(critic, torch.zeros(2, 3), beta),
                               torch.tensor([2 * 8 / 4, 2 * -4 / 4]))


# ----------------------------------------------------------------------------------------------
# One update against BEAR-QL (and BEAR-QL + CR, Eq. 13) written out independently
# ----------------------------------------------------------------------------------------------
def fixed_noise(*size, generator=None, device=None, dtype=None, **_):
    """Stands in for torch.randn: a fixed pattern per shape, so the test needs no draw order."""
    shape = tuple(size[0]) if len(size) == 1 and not isinstance(size[0], int) else size
    n = math.prod(shape)
    return (1.5 * torch.sin(torch.arange(n, dtype=torch.get_default_dtype()) * 1.3 + 0.1 * n)).reshape(shape)


def q(head, s, a):
    """One critic head at (s, a), shape (B,)."""
    return head(torch.cat([s, a], 1))[:, 0]


def reference_step(actor, critic, critic_t, vae, log_alpha, batch, it, warmup, kernel, cr,
                   sigma=20.0, eps=0.05, gamma=0.99, tau=0.005, n_target=10, n_mmd=4):
    """BEAR-QL as rlkit's BEARTrainer (d4rl_evaluations) defines it, with the in-place bug fixed
    (actor and critic losses on the pre-update networks) and, for cr=True, Eq. 13's W."""
    s, a, r, s2, nd = batch
    B, A, L = a.shape[0], a.shape[1], 2 * a.shape[1]
    opt_vae, opt_q = torch.optim.Adam(vae.parameters(), 3e-4), torch.optim.Adam(critic.parameters(), 3e-4)
    opt_pi, opt_alpha = torch.optim.Adam(actor.parameters(), 1e-4), torch.optim.Adam([log_alpha], 1e-3)
    # VAE first: MSE + 0.5 KL
    h = vae.encoder(torch.cat([s, a], 1))
    mu, std = h[:, :L], h[:, L:].clamp(-4, 15).exp()
    recon = torch.tanh(vae.decoder(torch.cat([s, mu + std * fixed_noise(B, L)], 1)))
    l_vae = ((recon - a) ** 2).mean() + 0.5 * (0.5 * (std ** 2 + mu ** 2 - 1 - 2 * std.log())).mean()
    opt_vae.zero_grad()
    l_vae.backward()
    opt_vae.step()
    # Target: per sample 0.75 min + 0.25 max, then the max over the 10 samples
    with torch.no_grad():
        out = actor.net(s2)
        noise, values = fixed_noise(B, n_target, A), []
        for j in range(n_target):
            a2 = torch.tanh(out[:, :A] + out[:, A:].clamp(-5, 2).exp() * noise[:, j])
            q1t, q2t = q(critic_t.q1, s2, a2), q(critic_t.q2, s2, a2)
            values.append(0.75 * torch.minimum(q1t, q2t) + 0.25 * torch.maximum(q1t, q2t))
        y = r + nd * gamma * torch.stack(values, 1).max(1).values
    l_q = ((q(critic.q1, s, a) - y) ** 2).mean() + ((q(critic.q2, s, a) - y) ** 2).mean()
    # Actor: MMD of 4 + 4 pre-tanh samples, per state
    with torch.no_grad():
        zb = fixed_noise(B, n_mmd, L).clamp(-0.5, 0.5)
        ub = torch.stack([vae.decoder(torch.cat([s, zb[:, j]], 1)) for j in range(n_mmd)], 1)
        if cr:  # W from the mean of both critics over the 4 behaviour samples, min-max over the batch
            qb = torch.stack([(q(critic.q1, s, torch.tanh(ub[:, j])) + q(critic.q2, s, torch.tanh(ub[:, j]))) / 2
                              for j in range(n_mmd)], 1).mean(1)
            w = (qb - qb.min()) / (qb.max() - qb.min())
        else:
            w = torch.ones(B)
    out = actor.net(s)
    u = out[:, None, :A] + out[:, None, A:].clamp(-5, 2).exp() * fixed_noise(B, n_mmd, A)

    def k(x, z):
        d = (x - z).abs().sum(-1) if kernel == "laplacian" else ((x - z) ** 2).sum(-1)
        return torch.exp(-d / (2 * sigma))
    kxx = sum(k(u[:, i], u[:, j]) for i in range(n_mmd) for j in range(n_mmd)) / n_mmd ** 2
    kyy = sum(k(ub[:, i], ub[:, j]) for i in range(n_mmd) for j in range(n_mmd)) / n_mmd ** 2
    kxy = sum(k(u[:, i], ub[:, j]) for i in range(n_mmd) for j in range(n_mmd)) / n_mmd ** 2
    mmd = (kxx + kyy - 2 * kxy + 1e-6).sqrt()
    alpha = log_alpha.exp().item()
    l_pi = (alpha * (w * mmd - eps)).mean()
    if it > warmup:
        a_pi = torch.tanh(u[:, 0])
        l_pi = l_pi - torch.minimum(q(critic.q1, s, a_pi), q(critic.q2, s, a_pi)).mean()
    g_q = torch.autograd.grad(l_q, list(critic.parameters()))
    g_pi = torch.autograd.grad(l_pi, list(actor.parameters()))
    for params, grads, opt in ((critic.parameters(), g_q, opt_q), (actor.parameters(), g_pi, opt_pi)):
        for p, g in zip(params, grads):
            p.grad = g
        opt.step()
    log_alpha.grad = -alpha * ((w * mmd).mean().detach() - eps) * torch.ones(())  # d/dlog_alpha of -alpha(c - eps)
    opt_alpha.step()
    with torch.no_grad():
        log_alpha.clamp_(-5, 10)
        for pt, p in zip(critic_t.parameters(), critic.parameters()):
            pt.mul_(1 - tau).add_(tau * p)
    return {"losses/vae": l_vae.item(), "losses/critic": l_q.item(), "losses/actor": l_pi.item(),
            "bear/mmd": mmd.mean().item(), "bear/mmd_weighted": (w * mmd).mean().item()}


@pytest.mark.parametrize("cr,warmup,kernel", [(False, 0, "laplacian"), (False, 1, "gaussian"), (True, 0, "laplacian")])
def test_update_equals_independent_bear_ql(float64, monkeypatch, cr, warmup, kernel):
    """--gp-lambda 0 --no-cr is exactly BEAR-QL; with --cr it is Eq. 13. warmup = 1 at update 1: the
    first `warmup` updates train the actor on the constraint alone."""
    torch.manual_seed(4)
    obs_dim, act_dim, B = 3, 2, 8
    nets = {"actor": bear_pp.Actor(obs_dim, act_dim, 1.0), "critic": bear_pp.Critic(obs_dim, act_dim),
            "critic_t": bear_pp.Critic(obs_dim, act_dim), "vae": bear_pp.VAE(obs_dim, act_dim, 1.0)}
    nets["critic_t"].load_state_dict(nets["critic"].state_dict())
    ref_nets = copy.deepcopy(list(nets.values()))
    log_alpha, ref_log_alpha = nn.Parameter(torch.zeros(())), nn.Parameter(torch.zeros(()))
    batch = (torch.randn(B, obs_dim), torch.rand(B, act_dim) * 2 - 1, torch.randn(B), torch.randn(B, obs_dim),
             (torch.rand(B) > 0.3).double())
    args = bear_pp.parse_args(["--gp-lambda", "0", "--cr" if cr else "--no-cr", "--warmup-steps", str(warmup),
                               "--kernel", kernel])
    bear_pp.resolve_preset(args, "Hopper-v5")
    opts = make_opts(nets, log_alpha, args)
    monkeypatch.setattr(torch, "randn", fixed_noise)
    got = {k: v.item() for k, v in bear_pp.update(1, batch, nets, opts, log_alpha, args, 1.0).items()}
    expected = reference_step(*ref_nets, ref_log_alpha, batch, 1, warmup, kernel, cr)
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    assert "losses/gp" not in got
    for net, ref in zip(nets.values(), ref_nets):
        for (name, p), p_ref in zip(net.named_parameters(), ref.parameters()):
            torch.testing.assert_close(p, p_ref, rtol=1e-9, atol=1e-12, msg=f"{type(net).__name__}.{name}")
    torch.testing.assert_close(log_alpha, ref_log_alpha)


def test_gp_runs_every_gp_every_updates():
    torch.manual_seed(5)
    args = bear_pp.parse_args(["--gp-every", "3", "--gp-repeats", "2"])
    bear_pp.resolve_preset(args, "Hopper-v5")
    nets, log_alpha = bear_pp.make_nets(3, 2, 1.0, "torch", torch.device("cpu"))
    opts = make_opts(nets, log_alpha, args)
    stats, batch = {}, (torch.randn(4, 3), torch.rand(4, 2), torch.randn(4), torch.randn(4, 3), torch.ones(4))
    for it in range(1, 7):
        bear_pp.accumulate(stats, bear_pp.update(it, batch, nets, opts, log_alpha, args, 1.0))
    assert stats["n/losses/gp"] == 2 and stats["n/losses/critic"] == 6


# ----------------------------------------------------------------------------------------------
# Evaluation: the highest-Q1 of the sampled actor actions (rlkit), or the deterministic action
# ----------------------------------------------------------------------------------------------
def test_evaluate_picks_the_highest_q1_sample():
    class OneStepEnv:
        def reset(self, seed=None):
            return np.zeros(2, np.float32), {}

        def step(self, action):
            self.action = action
            return np.zeros(2, np.float32), 1.0, True, False, {}

    class Candidates:
        def sample(self, s, n, generator=None):
            a = torch.tensor([[0.9], [0.25], [-0.5]])[:n]
            return a, a

        def __call__(self, s):
            return torch.tensor([0.7])

    class Q1:
        def q1(self, x):  # highest for the action closest to 0.3
            return -(x[..., -1:] - 0.3) ** 2

    env = OneStepEnv()
    returns = bear_pp.evaluate(Candidates(), Q1(), env, 1, 0, torch.zeros(2), torch.ones(2), torch.device("cpu"), 3)
    assert returns == [1.0] and env.action.tolist() == [0.25]
    bear_pp.evaluate(Candidates(), Q1(), env, 1, 0, torch.zeros(2), torch.ones(2), torch.device("cpu"), 0)
    assert env.action.tolist() == pytest.approx([0.7])


@pytest.mark.parametrize("flags,env_id,expected", [
    (["--preset", "paper"], "Hopper-v5", ("laplacian", 20.0, 1.0)),
    (["--preset", "paper"], "Walker2d-v5", ("laplacian", 20.0, 1.0)),
    (["--preset", "paper"], "HalfCheetah-v5", ("gaussian", 20.0, 1.0)),
    (["--preset", "paper"], "AdroitHandDoor-v1", ("gaussian", 50.0, 1.0)),
    (["--preset", "paper"], "AdroitHandPen-v1", ("gaussian", 50.0, 1.0)),
    (["--preset", "paper"], "AdroitHandRelocate-v1", ("gaussian", 50.0, 0.1)),
    (["--preset", "paper", "--kernel", "gaussian", "--gp-lambda", "0", "--mmd-sigma", "7"], "Hopper-v5",
     ("gaussian", 7.0, 0.0)),
    ([], "HalfCheetah-v5", ("laplacian", 20.0, 1.0)),
    ([], "AdroitHandDoor-v1", ("laplacian", 20.0, 1.0)),
])
def test_preset_paper_kernel_sigma_and_gp_lambda(flags, env_id, expected):
    """MuJoCo: the d4rl_evaluations BEAR README (laplacian hopper/walker2d, gaussian halfcheetah, sigma 20);
    Adroit: the launcher's default (gaussian, sigma 50); Table 7 lambda_GP; explicit flags win."""
    args = bear_pp.parse_args(flags)
    bear_pp.resolve_preset(args, env_id)
    assert (args.kernel, args.mmd_sigma, args.gp_lambda) == expected


# ----------------------------------------------------------------------------------------------
# Real runs (subprocess): files, determinism, resume, bad inputs
# ----------------------------------------------------------------------------------------------
RUN_FLAGS = ["--total-updates", "40", "--batch-size", "16", "--warmup-steps", "20", "--eval-every", "20",
             "--eval-episodes", "1", "--save-every", "20", "--diag-size", "20", "--gp-every", "2", "--seed", "3"]


def start(args, cwd):
    return subprocess.Popen([sys.executable, SCRIPT, *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def finish(proc):
    out, err = proc.communicate(timeout=HANG_GUARD_S)
    return proc.returncode, out, err


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_short_run_files_determinism_and_resume(tmp_path):
    write_dataset(str(tmp_path / "d.npz"), n=400)
    runs = [start(["--dataset", "d.npz", "--run-name", name, *RUN_FLAGS], tmp_path) for name in ("a", "b")]
    for proc in runs:
        rc, out, err = finish(proc)
        assert rc == 0, err
    a = tmp_path / "runs" / "a"
    rows = read_rows(a / "progress.csv")
    assert [r["step"] for r in rows] == ["20", "40"]
    for col in ("eval/return", "eval/normalized_score", "losses/critic", "losses/actor", "losses/gp", "losses/vae",
                "values/q_mean", "bear/mmd", "bear/alpha", "gp/grad_norm_mean", "gp/grad_norm_max",
                "cr/weight_mean", "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
                "diag/q_expert_mean", "diag/q_nonexpert_mean", "diag/grad_norm_policy_expert",
                "diag/grad_norm_policy_nonexpert"):
        assert math.isfinite(float(rows[-1][col])), col
    assert 0 <= float(rows[-1]["cr/weight_mean"]) <= 1
    config = json.loads((a / "config.json").read_text())
    assert config["algo"] == "BEAR++" and config["kernel"] == "laplacian" and config["gp_lambda"] == 1.0
    # policy.pt: a plain Sequential whose last layer gives 2 * act_dim values, the first half the mean
    pol = torch.load(a / "policy.pt", weights_only=True)
    assert (pol["format"], pol["output"], pol["obs_dim"], pol["act_dim"]) == ("policy-v1", "tanh_gaussian", 11, 3)
    layers, d = [], pol["obs_dim"]
    for h in pol["hidden"]:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    net = nn.Sequential(*layers, nn.Linear(d, 2 * pol["act_dim"]))
    net.load_state_dict(pol["actor"])
    obs = torch.randn(11)
    action = pol["max_action"] * torch.tanh(net((obs - pol["obs_mean"]) / pol["obs_std"])[:3])
    assert action.abs().max() <= 1.0
    # Same seed twice: the same progress.csv
    assert (a / "progress.csv").read_text() == (tmp_path / "runs" / "b" / "progress.csv").read_text()
    # A run stopped at its checkpoint at update 20, resumed to 40: the same rows as the uninterrupted run
    i = RUN_FLAGS.index("--total-updates")
    short = RUN_FLAGS[:i] + ["--total-updates", "20"] + RUN_FLAGS[i + 2:]
    rc, out, err = finish(start(["--dataset", "d.npz", "--run-name", "c", *short], tmp_path))
    assert rc == 0, err
    c = tmp_path / "runs" / "c"
    (c / "progress.csv").write_text("damaged")  # a record: --resume writes it again from the checkpoint
    rc, out, err = finish(start(["--resume", str(c), "--total-updates", "40"], tmp_path))
    assert rc == 0, err
    assert "resumed" in out
    assert read_rows(c / "progress.csv") == rows


def test_bad_inputs_exit_2_with_one_line(tmp_path):
    good = write_dataset(str(tmp_path / "good.npz"), n=200)
    with np.load(good) as z:
        data = {k: z[k] for k in z.files}
    np.savez(tmp_path / "nokey.npz", **{k: v for k, v in data.items() if k != "terminals"})
    nan_obs = data["observations"].copy()
    nan_obs[5, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **{**data, "observations": nan_obs})
    for name, env_id in (("walker", "Walker2d-v5"), ("ant", "Ant-v5")):  # hopper data whose metadata names another env
        meta = dict(json.loads(str(data["metadata"])), env_id=env_id)
        np.savez(tmp_path / f"{name}.npz", **{**data, "metadata": np.array(json.dumps(meta))})
    damaged = tmp_path / "damaged"  # a run folder whose checkpoint is not a checkpoint
    damaged.mkdir()
    saved = vars(bear_pp.parse_args(["--dataset", "good.npz", "--run-name", "damaged"]))
    (damaged / "config.json").write_text(json.dumps({**saved, "env_id": "Hopper-v5", "total_updates": 100, "algo": "BEAR++"}))
    (damaged / "checkpoint.pt").write_bytes(b"not a checkpoint")
    cases = {"missing file": ["--dataset", "nope.npz"],
             "missing key": ["--dataset", "nokey.npz"],
             "NaN": ["--dataset", "nan.npz"],
             "dims vs env": ["--dataset", "walker.npz"],
             "sigma": ["--dataset", "good.npz", "--mmd-sigma", "0"],
             "epsilon": ["--dataset", "good.npz", "--epsilon", "nan"],
             "mix": ["--dataset", "good.npz", "--target-mix", "1.5"],
             "batch": ["--dataset", "good.npz", "--batch-size", "0"],
             "preset": ["--dataset", "ant.npz", "--preset", "paper"],
             "resume": ["--resume", "not-a-run"],
             "damaged checkpoint": ["--resume", "damaged"]}
    procs = {name: start([*argv, "--runs-dir", "runs"], tmp_path) for name, argv in cases.items()}
    expected_words = {"missing file": "No such file", "missing key": "terminals", "NaN": "NaN",
                      "dims vs env": "dims", "sigma": "--mmd-sigma", "epsilon": "--epsilon",
                      "mix": "--target-mix", "batch": "--batch-size", "preset": "preset", "resume": "run folder",
                      "damaged checkpoint": "cannot load"}
    for name, proc in procs.items():
        rc, out, err = finish(proc)
        lines = err.strip().splitlines()
        assert rc == 2, (name, err)
        assert len(lines) == 1 and lines[0].startswith("error: ") and expected_words[name] in lines[0], (name, err)
    assert not (tmp_path / "runs").exists()  # nothing half-written


def test_closed_form_gp_gives_same_losses_over_100_updates(float64):
    """--gp-closed-form (the default) against --no-gp-closed-form (double backward). In float64: in float32 the
    two differ by matmul rounding (~1e-7), which BEAR's sampled MMD and alpha compound to ~1e-5 by
    update 100; the math is compared here, td3bc_pp's test shows float32 agreement for TD3BC++."""
    losses = []
    for closed in (False, True):
        torch.manual_seed(5)
        args = bear_pp.parse_args(["--gp-every", "2", "--gp-repeats", "2", "--gp-k", "0.05", "--warmup-steps", "50",
                                   "--lr-actor", "1e-3", "--lr-critic", "1e-3", "--lr-vae", "1e-3",
                                   "--gp-closed-form" if closed else "--no-gp-closed-form"])
        bear_pp.resolve_preset(args, "Hopper-v5")
        nets, log_alpha = bear_pp.make_nets(3, 2, 1.0, "torch", torch.device("cpu"))
        opts = make_opts(nets, log_alpha, args)
        g = torch.Generator().manual_seed(1)
        out = []
        for it in range(1, 101):
            batch = (torch.randn(8, 3, generator=g), torch.rand(8, 2, generator=g) * 2 - 1,
                     torch.randn(8, generator=g), torch.randn(8, 3, generator=g), torch.ones(8))
            stats = bear_pp.update(it, batch, nets, opts, log_alpha, args, 1.0)
            out.append([stats[k].item() for k in ("losses/critic", "losses/gp", "losses/actor") if k in stats])
        losses.append(out)
    assert sum(len(row) == 3 for row in losses[0]) == 50 and any(row[1] > 0 for row in losses[0] if len(row) == 3)
    for row_a, row_b in zip(*losses):
        assert np.allclose(row_a, row_b, rtol=1e-5, atol=1e-5)



def test_gp_closed_form_is_the_default_and_resume_takes_the_checkpoints_flags(tmp_path, monkeypatch):
    """A new run uses the closed form (--gp-closed-form, still accepted; --no-gp-closed-form: double backward);
    --resume takes the flags in checkpoint.pt (config.json is a record), and refuses a checkpoint that lacks one."""
    assert bear_pp.parse_args([]).gp_closed_form is True and bear_pp.parse_args(["--gp-closed-form"]).gp_closed_form
    assert bear_pp.parse_args(["--no-gp-closed-form"]).gp_closed_form is False
    write_dataset(str(tmp_path / "d.npz"), n=400)
    i = RUN_FLAGS.index("--total-updates")
    short = RUN_FLAGS[:i] + ["--total-updates", "2"] + RUN_FLAGS[i + 2:]
    rc, out, err = finish(start(["--dataset", "d.npz", "--run-name", "new", *short], tmp_path))
    assert rc == 0, err
    path, ckpt_path = tmp_path / "runs" / "new" / "config.json", str(tmp_path / "runs" / "new" / "checkpoint.pt")
    config = json.loads(path.read_text())
    assert config["gp_closed_form"] is True
    path.write_text(json.dumps(dict(config, gp_closed_form=False)))  # an edited record changes nothing
    monkeypatch.chdir(tmp_path)  # the run's config.json names its dataset relative to where it started
    good = torch.load(ckpt_path, weights_only=True)
    for saved in (False, True):
        torch.save(dict(good, config=dict(good["config"], gp_closed_form=saved)), ckpt_path)
        run = bear_pp.open_run(bear_pp.parse_args(["--resume", str(path.parent)]), "bear_pp")
        assert run.args.gp_closed_form is (saved is True), saved
    torch.save(dict(good, config={k: v for k, v in good["config"].items() if k != "init"}), ckpt_path)
    with pytest.raises(bear_pp.UsageError, match=r"KeyError: 'init'"):
        bear_pp.open_run(bear_pp.parse_args(["--resume", str(path.parent)]), "bear_pp")
