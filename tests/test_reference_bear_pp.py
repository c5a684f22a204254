"""bear_pp.update() against an independent float64 reference of the whole BEAR++ / BEAR-QL step.

Specification (Gao et al. 2022, arXiv 2210.10469, Eq. 5, 10, 12, 13; BEAR-QL as in rlkit's
BEARTrainer, the code the paper ran), one update `it` (counting from 1) on a batch
(s, a, r, s', not_done), m = max_action, A = action dim, L = 2A latent dim:

  behaviour VAE   (mu, log sd) = enc(s, a), sd = exp(clip(log sd, -4, 15)), z = mu + sd * xi;
                  L_VAE = mean (m tanh dec(s, z) - a)^2 + 0.5 * (-0.5 mean(1 + log sd^2 - mu^2 - sd^2));
                  one Adam step, before anything else.
  actor samples   (mu, log sd) = pi(s), u = mu + exp(clip(log sd, -5, 2)) * eps, action m tanh(u).
  BEAR target     10 samples a'_j ~ pi(.|s') from the current actor, TARGET critics:
                  y = r + gamma * not_done * max_j [0.75 min(Q1', Q2') + 0.25 max(Q1', Q2')](s', a'_j)
  critic loss     L_Q = mean (Q1 - y)^2 + mean (Q2 - y)^2 (+ lambda_GP * GP of Eq. 10 where
                  it % gp_every == 0: states repeated gp_repeats times with u ~ U([-m, m]^A),
                  GP = mean over pairs of sum_i ReLU(||grad_a Q_i|| - k)^2).
  MMD (Eq. 5)     4 actor samples and 4 VAE samples beta_j = dec(s, clip(z_j, -0.5, 0.5)) (VAE after
                  its step) per state, on the PRE-tanh values; kernel laplacian exp(-sum|x-y|/(2 sigma))
                  or gaussian exp(-sum (x-y)^2/(2 sigma)); MMD = sqrt(k_xx + k_yy - 2 k_xy + 1e-6).
  CR (Eq. 12, 13) W = min-max normalised over the batch of the mean over both (pre-step) critics and
                  the 4 behaviour actions m tanh(beta_j) of Q_i(s, .), no gradient (W = 1 without CR).
  actor loss      L_pi = mean alpha (W MMD - epsilon), alpha = exp(log alpha) with no gradient; after
                  the warm-up (it > warmup_steps) also - mean min(Q1, Q2)(s, first actor sample),
                  pre-step critics, gradient to the actor only.
  Lagrange        d/dlog alpha of -exp(log alpha) (E[W MMD] - epsilon): one Adam step, then log alpha
                  clipped to [-5, 10].
  targets         theta' <- tau theta + (1 - tau) theta' for both critics, every step.

Critic, actor and Lagrange losses are all built on the pre-update critic and actor. The reference
below is written from these equations with explicit weight tensors and its own Adam; it never
calls the script's math. Both sides start from the same weights and see the same batches and
random draws (the script's draws are recorded and replayed), and every loss, every parameter
(VAE, actor, online and target critics), log alpha and log_alpha.grad agree to ~1e-10.
"""
import math
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# ==============================================================================================
# ADAPTER: the only code in this file that touches bear_pp's internals (constructing the nets
# and optimisers, the flags Namespace, calling update(), reading its metrics, intercepting its
# random draws). Re-point these few functions when the script's API changes.
# ==============================================================================================
import bear_pp as BP  # noqa: E402

NETS = ("actor", "critic.q1", "critic.q2", "critic_t.q1", "critic_t.q2", "vae.encoder", "vae.decoder")
# our metric name -> the script's stats key
METRICS = {"vae": "losses/vae", "critic": "losses/critic", "q_mean": "values/q_mean", "gp": "losses/gp",
           "gp_norm_mean": "gp/grad_norm_mean", "gp_norm_max": "gp/grad_norm_max", "actor": "losses/actor",
           "mmd": "bear/mmd", "mmd_weighted": "bear/mmd_weighted", "alpha": "bear/alpha",
           "w_mean": "cr/weight_mean"}


def make_args(**flags):
    """The script's flags Namespace with the given values (names as in bear_pp.parse_args)."""
    args = BP.parse_args([])
    for key, value in flags.items():
        assert hasattr(args, key), key
        setattr(args, key, value)
    return args


def make_system(obs_dim, act_dim, max_action, args, log_alpha0):
    """The script's networks and optimisers, built as its main() builds them (float64 default dtype).
    Output layouts (rlkit): actor head = [mean (A), log std (A)], encoder head = [mean (L), log std (L)]."""
    actor, critic = BP.Actor(obs_dim, act_dim, max_action), BP.Critic(obs_dim, act_dim)
    critic_t, vae = BP.Critic(obs_dim, act_dim), BP.VAE(obs_dim, act_dim, max_action)
    critic_t.load_state_dict(critic.state_dict())
    log_alpha = torch.nn.Parameter(torch.full((), float(log_alpha0)))
    opts = {"actor": torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
            "critic": torch.optim.Adam(critic.parameters(), lr=args.lr_critic),
            "vae": torch.optim.Adam(vae.parameters(), lr=args.lr_vae),
            "alpha": torch.optim.Adam([log_alpha], lr=args.lr_alpha)}
    nets = {"actor": actor, "critic": critic, "critic_t": critic_t, "vae": vae}
    return {"nets": nets, "log_alpha": log_alpha, "opts": opts, "max_action": max_action}


def _linears(system, name):
    actor, critic, critic_t, vae = (system["nets"][k] for k in ("actor", "critic", "critic_t", "vae"))
    module = {"actor": actor.net, "critic.q1": critic.q1, "critic.q2": critic.q2, "critic_t.q1": critic_t.q1,
              "critic_t.q2": critic_t.q2, "vae.encoder": vae.encoder, "vae.decoder": vae.decoder}[name]
    return [m for m in module if isinstance(m, torch.nn.Linear)]


def get_layers(system, name):
    """[(W, b), ...] of one network, input layer first (y = x W^T + b), as detached copies."""
    return [(m.weight.detach().clone(), m.bias.detach().clone()) for m in _linears(system, name)]


def set_layers(system, name, layers):
    with torch.no_grad():
        for m, (w, b) in zip(_linears(system, name), layers):
            m.weight.copy_(w)
            m.bias.copy_(b)


def log_alpha_and_grad(system):
    """(log alpha, its .grad from the last Lagrange step) as floats."""
    la = system["log_alpha"]
    return la.item(), (None if la.grad is None else la.grad.item())


class record_draws:
    """Records every torch.randn / torch.rand the script draws inside the block, in order, as
    (kind, shape, value)."""

    def __enter__(self):
        self.draws, self.real = [], {"randn": torch.randn, "rand": torch.rand}

        def recorder(kind):
            def draw(*size, **kwargs):
                out = self.real[kind](*size, **kwargs)
                self.draws.append((kind, tuple(out.shape), out.detach().clone()))
                return out
            return draw
        torch.randn, torch.rand = recorder("randn"), recorder("rand")
        return self

    def __exit__(self, *exc):
        torch.randn, torch.rand = self.real["randn"], self.real["rand"]


def run_update(system, it, batch, args):
    """One call of the script's update(); returns (our-named metrics of this update, draws)."""
    with record_draws() as rec:
        out = BP.update(it, batch, system["nets"], system["opts"], system["log_alpha"], args, system["max_action"])
    metrics = {ours: float(out[key]) for ours, key in METRICS.items() if key in out}
    return metrics, rec.draws

# ==============================================================================================
# END OF ADAPTER. Everything below is the independent reference and the tests.
# ==============================================================================================


@pytest.fixture(autouse=True)
def float64_one_thread():
    dtype, threads = torch.get_default_dtype(), torch.get_num_threads()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    yield
    torch.set_default_dtype(dtype)
    torch.set_num_threads(threads)


class Draws:
    """The script's recorded draws, replayed to the reference in the order the equations use them."""

    def __init__(self, draws):
        self.draws = list(draws)

    def take(self, kind, shape):
        assert self.draws, f"the reference needs a {kind}{tuple(shape)} draw the script did not make"
        got_kind, got_shape, value = self.draws.pop(0)
        assert (got_kind, got_shape) == (kind, tuple(shape)), \
            f"the script drew {got_kind}{got_shape} where the reference draws {kind}{tuple(shape)}"
        return value

    def done(self):
        assert not self.draws, f"the script made draws the reference does not: {[d[:2] for d in self.draws]}"


def mlp(layers, x):
    """ReLU MLP with explicit weights, on the last dimension of x."""
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < len(layers) - 1:
            x = torch.clamp(x, min=0.0)
    return x


def with_state(s, x):
    """cat(s, x) on the last dim, s (B, S) repeated over the sample dim of x (B, n, X) if present."""
    if x.dim() == 3:
        s = s[:, None, :].expand(x.shape[0], x.shape[1], s.shape[1])
    return torch.cat([s, x], -1)


def q_value(layers, s, a):
    return mlp(layers, with_state(s, a))[..., 0]


class Adam:
    """Kingma & Ba's Adam (PyTorch's defaults: betas 0.9, 0.999, eps 1e-8), on a list of tensors."""

    def __init__(self, params, lr, betas=(0.9, 0.999), eps=1e-8):
        self.lr, self.b1, self.b2, self.eps, self.t = lr, betas[0], betas[1], eps, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    def step(self, params, grads):
        self.t += 1
        out = []
        for i, (p, g) in enumerate(zip(params, grads)):
            self.m[i] = self.b1 * self.m[i] + (1 - self.b1) * g
            self.v[i] = self.b2 * self.v[i] + (1 - self.b2) * g * g
            m_hat = self.m[i] / (1 - self.b1 ** self.t)
            v_hat = self.v[i] / (1 - self.b2 ** self.t)
            out.append(p - self.lr * m_hat / (torch.sqrt(v_hat) + self.eps))
        return out


def flat(layers):
    return [t for wb in layers for t in wb]


def unflat(tensors):
    return [(tensors[i], tensors[i + 1]) for i in range(0, len(tensors), 2)]


def leaves(layers):
    return unflat([t.detach().clone().requires_grad_(True) for t in flat(layers)])


def kernel_mean(x, y, kernel, sigma):
    """mean over sample pairs (j, l) of k(x_j, y_l), per state: x (B, n, A), y (B, n', A)."""
    total = 0.0
    for j in range(x.shape[1]):
        for l in range(y.shape[1]):
            d = x[:, j] - y[:, l]
            dist = d.abs().sum(-1) if kernel == "laplacian" else (d * d).sum(-1)
            total = total + torch.exp(-dist / (2.0 * sigma))
    return total / (x.shape[1] * y.shape[1])


class Reference:
    """BEAR++ from the equations of the module docstring, state as explicit tensors."""

    def __init__(self, params, log_alpha, cfg):
        self.p = {name: [(w.clone(), b.clone()) for w, b in layers] for name, layers in params.items()}
        self.log_alpha, self.cfg = torch.tensor(float(log_alpha)), cfg
        self.adam = {"actor": Adam(flat(self.p["actor"]), cfg["lr_actor"]),
                     "critic": Adam(flat(self.p["critic.q1"]) + flat(self.p["critic.q2"]), cfg["lr_critic"]),
                     "vae": Adam(flat(self.p["vae.encoder"]) + flat(self.p["vae.decoder"]), cfg["lr_vae"]),
                     "alpha": Adam([self.log_alpha], cfg["lr_alpha"])}
        self.log = {"gp_norms": [], "alpha_clipped": 0, "sd_clipped": 0, "z_clipped": 0}

    def actor_samples(self, actor_layers, s, n, eps):
        A = eps.shape[-1]
        out = mlp(actor_layers, s)
        mu, log_sd = out[:, :A], out[:, A:]
        self.log["sd_clipped"] += int(((log_sd < -5) | (log_sd > 2)).sum())
        u = mu[:, None, :] + torch.exp(torch.clamp(log_sd, -5.0, 2.0))[:, None, :] * eps
        return self.cfg["max_action"] * torch.tanh(u), u

    def step(self, it, batch, draws):
        c, p, m = self.cfg, self.p, self.cfg["max_action"]
        s, a, r, s2, not_done = batch
        B, A = a.shape
        L = 2 * A
        out = {}
        # 1. Behaviour VAE, stepped first
        enc, dec = leaves(p["vae.encoder"]), leaves(p["vae.decoder"])
        h = mlp(enc, torch.cat([s, a], -1))
        mu, log_sd = h[:, :L], h[:, L:]
        self.log["sd_clipped"] += int(((log_sd < -4) | (log_sd > 15)).sum())
        sd = torch.exp(torch.clamp(log_sd, -4.0, 15.0))
        z = mu + sd * draws.take("randn", (B, L))
        recon = m * torch.tanh(mlp(dec, torch.cat([s, z], -1)))
        kl = -0.5 * (1 + torch.log(sd ** 2) - mu ** 2 - sd ** 2).mean()
        loss_vae = ((recon - a) ** 2).mean() + 0.5 * kl
        out["vae"] = loss_vae.item()
        vae_leaves = flat(enc) + flat(dec)
        new = self.adam["vae"].step([t.detach() for t in vae_leaves], torch.autograd.grad(loss_vae, vae_leaves))
        k = len(flat(enc))
        p["vae.encoder"], p["vae.decoder"] = unflat(new[:k]), unflat(new[k:])
        # 2. Target from the current actor's samples and the TARGET critics (no gradient)
        n_t = c["target_samples"]
        a2, _ = self.actor_samples(p["actor"], s2, n_t, draws.take("randn", (B, n_t, A)))
        q1t, q2t = q_value(p["critic_t.q1"], s2, a2), q_value(p["critic_t.q2"], s2, a2)
        soft = 0.75 * torch.minimum(q1t, q2t) + 0.25 * torch.maximum(q1t, q2t)
        y = r + c["discount"] * not_done * soft.max(dim=1).values
        # 3. Critic loss + GP (Eq. 10) on the pre-step critics
        q1_l, q2_l = leaves(p["critic.q1"]), leaves(p["critic.q2"])
        q1, q2 = q_value(q1_l, s, a), q_value(q2_l, s, a)
        critic_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        out["critic"], out["q_mean"] = critic_loss.item(), ((q1 + q2) / 2).mean().item()
        if c["gp_lambda"] > 0 and it % c["gp_every"] == 0:
            n = c["gp_repeats"]
            u_gp = draws.take("rand", (n * B, A))
            s_gp, a_gp = torch.cat([s] * n, 0), m * (2 * u_gp - 1)  # the batch tiled n times
            norms = []
            for layers in (q1_l, q2_l):
                a_leaf = a_gp.clone().requires_grad_(True)
                (g,) = torch.autograd.grad(q_value(layers, s_gp, a_leaf).sum(), a_leaf, create_graph=True)
                norms.append(torch.sqrt((g ** 2).sum(-1)))
            gp = sum(torch.clamp(nrm - c["gp_k"], min=0.0) ** 2 for nrm in norms).mean()
            critic_loss = critic_loss + c["gp_lambda"] * gp
            allnorms = torch.cat(norms)
            out.update(gp=gp.item(), gp_norm_mean=allnorms.mean().item(), gp_norm_max=allnorms.max().item())
            self.log["gp_norms"].append(allnorms.detach())
        # 4. Behaviour samples (VAE after its step), W (Eq. 12), MMD (Eq. 5), actor loss (Eq. 13)
        zb = draws.take("randn", (B, c["mmd_samples"], L))
        self.log["z_clipped"] += int((zb.abs() > 0.5).sum())
        beta_u = mlp(p["vae.decoder"], with_state(s, torch.clamp(zb, -0.5, 0.5)))
        beta_a = m * torch.tanh(beta_u)
        if c["cr"] and not (it <= c["warmup_steps"] and c["cr_warmup"] == "off"):
            if c["cr_action"] == "behaviour":  # W(s, beta(s)), Eq. 13: mean over critics and VAE samples
                qb = ((q_value(p["critic.q1"], s, beta_a) + q_value(p["critic.q2"], s, beta_a)) / 2).mean(1)
            else:  # W(s, a) at the dataset action, Eq. 12, from the pre-step critics
                qb = ((q1 + q2) / 2).detach()
            w = (qb - qb.min()) / (qb.max() - qb.min())
        else:
            w = torch.ones(B)
        actor_l = leaves(p["actor"])
        pi_a, pi_u = self.actor_samples(actor_l, s, c["mmd_samples"], draws.take("randn", (B, c["mmd_samples"], A)))
        sig, ker = c["mmd_sigma"], c["kernel"]
        mmd = torch.sqrt(kernel_mean(pi_u, pi_u, ker, sig) + kernel_mean(beta_u, beta_u, ker, sig)
                         - 2 * kernel_mean(pi_u, beta_u, ker, sig) + 1e-6)
        constraint = (w * mmd).mean()
        alpha = torch.exp(self.log_alpha)
        actor_loss = (alpha * (w * mmd - c["epsilon"])).mean()
        if it > c["warmup_steps"]:
            a0 = pi_a[:, 0]
            q_min = torch.minimum(q_value(p["critic.q1"], s, a0), q_value(p["critic.q2"], s, a0))
            actor_loss = actor_loss - q_min.mean()
        out.update(actor=actor_loss.item(), mmd=mmd.mean().item(), mmd_weighted=constraint.item(),
                   alpha=alpha.item(), w_mean=w.mean().item())
        # 5. Optimiser steps: critic (from its pre-step loss), actor, Lagrange multiplier
        critic_leaves = flat(q1_l) + flat(q2_l)
        new = self.adam["critic"].step([t.detach() for t in critic_leaves],
                                       torch.autograd.grad(critic_loss, critic_leaves))
        k = len(flat(q1_l))
        p["critic.q1"], p["critic.q2"] = unflat(new[:k]), unflat(new[k:])
        p["actor"] = unflat(self.adam["actor"].step([t.detach() for t in flat(actor_l)],
                                                    torch.autograd.grad(actor_loss, flat(actor_l))))
        la = self.log_alpha.clone().requires_grad_(True)
        (g_alpha,) = torch.autograd.grad(-(torch.exp(la) * (constraint.detach() - c["epsilon"])), la)
        self.log_alpha_grad = g_alpha.item()
        (stepped,) = self.adam["alpha"].step([self.log_alpha], [g_alpha])
        self.log_alpha = torch.clamp(stepped, -5.0, 10.0)
        self.log["alpha_clipped"] += int(stepped.item() != self.log_alpha.item())
        # 6. Soft target updates of both critics
        tau = c["tau"]
        for online, target in (("critic.q1", "critic_t.q1"), ("critic.q2", "critic_t.q2")):
            p[target] = [(tau * wo + (1 - tau) * wt, tau * bo + (1 - tau) * bt)
                         for (wo, bo), (wt, bt) in zip(p[online], p[target])]
        draws.done()
        return out


# ---------------------------------------------------------------------------------------------
# The test setting: tiny batch, max_action 2, hyperparameters away from their defaults so that a
# hard-coded constant in the script cannot pass, target critics that differ from the online
# ones, critics scaled so that ||grad_a Q|| straddles k, and the clips exercised (one actor
# log-std output above 2, one encoder log-std output below -4).
# ---------------------------------------------------------------------------------------------
OBS, ACT, B, MAX_ACTION, UPDATES = 4, 2, 8, 2.0, 8
BASE = dict(discount=0.9, tau=0.05, lr_actor=2e-3, lr_critic=3e-3, lr_vae=1e-3, lr_alpha=1e-2,
            target_samples=10, target_mix=0.75, mmd_samples=4, kernel="laplacian", mmd_sigma=5.0, epsilon=0.3,
            warmup_steps=4, gp_lambda=0.7, gp_k=0.8, gp_every=3, gp_repeats=16, gp_actions="random",
            gp_closed_form=False, cr=True, cr_action="behaviour", cr_warmup="weighted")
# name: (flag overrides, initial log alpha)
CONFIGS = {
    "bear++-laplacian": ({}, 0.3),
    "bear++-gaussian-closed-form": (dict(kernel="gaussian", gp_closed_form=True), 0.3),
    "bear++-3-repeats": (dict(gp_repeats=3), 0.3),
    "bear++-w-at-the-dataset-action": (dict(cr_action="dataset"), 0.3),
    "bear++-w-off-in-the-warm-up": (dict(cr_warmup="off"), 0.3),
    "bear++-w-at-the-dataset-action-off-in-the-warm-up": (dict(cr_action="dataset", cr_warmup="off"), 0.3),
    "bear-ql-laplacian": (dict(gp_lambda=0.0, cr=False), 0.3),
    "bear-ql-gaussian": (dict(gp_lambda=0.0, cr=False, kernel="gaussian"), 0.3),
    "log-alpha-at-its-upper-clip": (dict(epsilon=0.0), 9.99),
    "log-alpha-at-its-lower-clip": (dict(epsilon=5.0), -4.99),
}


def perturbed(layers, gen, scale):
    return [(w + scale * torch.randn(w.shape, generator=gen), b + scale * torch.randn(b.shape, generator=gen))
            for w, b in layers]


def batches(gen, n):
    for _ in range(n):
        s = torch.randn(B, OBS, generator=gen)
        a = MAX_ACTION * 0.9 * (2 * torch.rand(B, ACT, generator=gen) - 1)
        r = torch.randn(B, generator=gen)
        s2 = torch.randn(B, OBS, generator=gen)
        not_done = (torch.arange(B) % 3 != 0).double()  # some terminal transitions in every batch
        yield s, a, r, s2, not_done


def setup(name):
    overrides, log_alpha0 = CONFIGS[name]
    flags = dict(BASE, **overrides)
    torch.manual_seed(0)
    args = make_args(**flags)
    system = make_system(OBS, ACT, MAX_ACTION, args, log_alpha0)
    gen = torch.Generator().manual_seed(1)
    for q in ("critic.q1", "critic.q2"):  # ||grad_a Q|| around k: the GP is active on some pairs
        layers = get_layers(system, q)
        set_layers(system, q, layers[:-1] + [(12.0 * layers[-1][0], 12.0 * layers[-1][1])])
        set_layers(system, q.replace("critic", "critic_t"), perturbed(get_layers(system, q), gen, 0.05))
    actor = get_layers(system, "actor")
    actor[-1][1][ACT] = 2.5  # the first log-std output clipped at 2
    set_layers(system, "actor", actor)
    enc = get_layers(system, "vae.encoder")
    enc[-1][1][2 * ACT] = -4.5  # the first latent log-std clipped at -4
    set_layers(system, "vae.encoder", enc)
    params = {net: get_layers(system, net) for net in NETS}
    ref = Reference(params, log_alpha0, dict(flags, max_action=MAX_ACTION))
    return flags, args, system, ref, gen


def close(x, y, tol=1e-10):
    return abs(x - y) <= tol * (1 + abs(y))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_update_matches_the_reference_step(name):
    """VAE step, the 0.75/0.25 soft-clipped 10-sample target from the target critics, critic loss +
    GP (Eq. 10), MMD on pre-tanh samples, W(s, beta(s)) (Eq. 12), the actor loss before and after
    the warm-up (Eq. 5 / 13), the Lagrange gradient and step, and the soft target updates: 8
    consecutive update() calls equal the reference in every loss, every parameter, log alpha and
    log_alpha.grad to 1e-10."""
    flags, args, system, ref, gen = setup(name)
    gp_steps = []
    for it, batch in enumerate(batches(gen, UPDATES), start=1):
        got, draws = run_update(system, it, batch, args)
        want = ref.step(it, batch, Draws(draws))
        assert set(got) == set(want), f"update {it}: the script logged {sorted(got)}, reference {sorted(want)}"
        for key in want:
            assert close(got[key], want[key]), f"update {it}: {key} = {got[key]!r}, reference {want[key]!r}"
        log_alpha, grad = log_alpha_and_grad(system)
        assert grad is not None and close(grad, ref.log_alpha_grad), \
            f"update {it}: log_alpha.grad = {grad!r}, reference {ref.log_alpha_grad!r}"
        assert close(log_alpha, ref.log_alpha.item()), \
            f"update {it}: log alpha {log_alpha!r}, reference {ref.log_alpha.item()!r}"
        for net in NETS:
            for i, ((w, b), (w_ref, b_ref)) in enumerate(zip(get_layers(system, net), ref.p[net])):
                for what, x, x_ref in (("weight", w, w_ref), ("bias", b, b_ref)):
                    err = ((x - x_ref).abs() / (1 + x_ref.abs())).max().item()
                    assert err <= 1e-10, f"update {it}: {net} layer {i} {what} off by {err:.3g}"
        gp_steps.append("gp" in want)
    # The setting exercises what it claims to pin
    assert flags["warmup_steps"] < UPDATES  # steps before and after the warm-up
    assert ref.log["sd_clipped"] > 0 and ref.log["z_clipped"] > 0
    if flags["gp_lambda"] > 0:
        assert gp_steps == [it % flags["gp_every"] == 0 for it in range(1, UPDATES + 1)]
        norms = torch.cat(ref.log["gp_norms"])
        assert (norms > flags["gp_k"]).any() and (norms < flags["gp_k"]).any(), "||grad_a Q|| must straddle k"
    else:
        assert not any(gp_steps)
    if name.startswith("log-alpha"):
        assert ref.log["alpha_clipped"] > 0, "the log-alpha clip must bind in this setting"


def uniform_in(x, bound):
    """Whether x looks drawn from U(-bound, bound): no entry outside, and (with enough entries to
    tell: >= 500, the sample std then within ~2 % of its value) the std of a uniform, bound/sqrt(3)."""
    x = x.detach().double().flatten()
    if x.abs().max() > bound:
        return False
    return x.numel() < 500 or abs(x.std().item() / (bound / math.sqrt(3)) - 1) < 0.1


def test_rlkit_initialisation_is_the_default():
    """--init rlkit (the default) is rail-berkeley/d4rl_evaluations' BEAR: the actor and critics are
    rlkit Mlps (bear/rlkit/torch/networks.py): hidden weights U(+-1/sqrt(weight.size(0))) (fanin_init,
    bear/rlkit/torch/pytorch_util.py), hidden biases 0.1, last layers U(+-3e-3) (critics) and
    U(+-1e-3) (actor's mean and log-std heads, TanhGaussianPolicy). rlkit's VAEPolicy computes only
    with plain torch.nn.Linear layers, so every VAE layer keeps PyTorch's default init:
    kaiming_uniform(a=sqrt(5)), i.e. weight and bias U(+-1/sqrt(fan_in)), fan_in = weight.size(1)."""
    torch.manual_seed(0)
    assert BP.parse_args([]).init == "rlkit"
    nets, log_alpha = BP.make_nets(17, 6, 1.0, "rlkit", torch.device("cpu"))
    assert log_alpha.item() == 0.0
    for name, net, last in (("actor", nets["actor"].net, 1e-3), ("critic.q1", nets["critic"].q1, 3e-3),
                            ("critic.q2", nets["critic"].q2, 3e-3)):
        linears = [m for m in net if isinstance(m, torch.nn.Linear)]
        for i, layer in enumerate(linears[:-1]):
            assert uniform_in(layer.weight, 1 / math.sqrt(layer.weight.shape[0])), f"{name} layer {i} weight"
            assert torch.equal(layer.bias, torch.full_like(layer.bias, 0.1)), f"{name} layer {i} bias"
        assert uniform_in(linears[-1].weight, last) and linears[-1].weight.abs().max() > 0.9 * last, name
        assert uniform_in(linears[-1].bias, last), name
    for key in ("q1", "q2"):  # the target critics start equal to the online ones
        for p, q in zip(getattr(nets["critic"], key).parameters(), getattr(nets["critic_t"], key).parameters()):
            assert torch.equal(p, q)
    torch_nets, _ = BP.make_nets(17, 6, 1.0, "torch", torch.device("cpu"))
    assert torch_nets["critic"].q1[-1].weight.abs().max() > 0.01  # PyTorch's bound 1/16 for 256 inputs
    for init, all_nets in (("rlkit", nets), ("torch", torch_nets)):
        vae = all_nets["vae"]
        for name, net in (("encoder", vae.encoder), ("decoder", vae.decoder)):
            for i, layer in enumerate(m for m in net if isinstance(m, torch.nn.Linear)):
                bound = 1 / math.sqrt(layer.weight.shape[1])
                where = f"--init {init}: VAE {name} layer {i}"
                assert uniform_in(layer.weight, bound) and layer.weight.abs().max() > 0.9 * bound, f"{where} weight"
                assert uniform_in(layer.bias, bound) and layer.bias.std() > 0, f"{where} bias"
