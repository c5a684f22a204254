"""td3bc_pp.update() against an independent float64 reference of the whole TD3BC++ step.

Specification (Gao et al. 2022, arXiv 2210.10469; TD3+BC of Fujimoto & Gu 2021), one update `it`
(counting from 1) on a batch (s, a, r, s', not_done):

  TD3 target      eps ~ N(0, I);  a' = clip(pi'(s') + clip(sigma*m*eps, -c*m, c*m), -m, m)
                  y = r + gamma * not_done * min(Q1'(s', a'), Q2'(s', a'))      (m = max_action)
  critic loss     L_Q = mean (Q1(s, a) - y)^2 + mean (Q2(s, a) - y)^2
  GP (Eq. 10)     only where it % gp_every == 0: every batch state repeated `gp_repeats` times,
                  each with an action u ~ U([-m, m]^A);
                  GP = mean over the pairs of sum_{i=1,2} ReLU(||grad_a Q_i(s, u)||_2 - k)^2;
                  the critics descend L_Q + lambda_GP * GP (one Adam step).
  actor (Eq. 14)  only where it % policy_freq == 0, with the critic after its step:
                  lambda = alpha / mean |Q1(s, pi(s))|  (no gradient)
                  W (Eq. 12) = min-max normalised (Q1 + Q2)/2 at the dataset (s, a) over the batch,
                  from the critic pass BEFORE this step's critic update, no gradient;
                  L_pi = -lambda mean Q1(s, pi(s)) + mean_b W_b * mean_d (pi(s_b)_d - a_b,d)^2
                  (W = 1 without CR: Eq. 4, TD3+BC), one Adam step, then the soft target updates
                  theta' <- tau theta + (1 - tau) theta' of actor and both critics.

The reference below is written from these equations with explicit weight tensors and its own
Adam; it never calls the script's math. Both sides start from the same weights and see the same
batches and the same random draws (the script's draws are recorded and replayed into the
reference), and every loss and every parameter (online and target) must agree to ~1e-10.
"""
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

# ==============================================================================================
# ADAPTER: the only code in this file that touches td3bc_pp's internals (constructing the nets
# and optimisers, the flags Namespace, calling update(), reading its metrics, intercepting its
# random draws). Re-point these few functions when the script's API changes.
# ==============================================================================================
import td3bc_pp as T  # noqa: E402

NETS = ("actor", "critic.q1", "critic.q2", "actor_t", "critic_t.q1", "critic_t.q2")
# our metric name -> the script's stats key
METRICS = {"critic": "losses/critic", "q_mean": "values/q_mean", "gp": "losses/gp",
           "gp_norm_mean": "gp/grad_norm_mean", "gp_norm_max": "gp/grad_norm_max",
           "actor": "losses/actor", "bc": "losses/bc", "w_mean": "cr/weight_mean"}


def make_args(**flags):
    """The script's flags Namespace with the given values (names as in td3bc_pp.parse_args)."""
    args = T.parse_args([])
    for key, value in flags.items():
        assert hasattr(args, key), key
        setattr(args, key, value)
    return args


def make_system(obs_dim, act_dim, max_action, args):
    """The script's networks and optimisers, built as its main() builds them (float64 default dtype)."""
    actor, critic = T.Actor(obs_dim, act_dim, max_action), T.Critic(obs_dim, act_dim)
    actor_t, critic_t = T.Actor(obs_dim, act_dim, max_action), T.Critic(obs_dim, act_dim)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    opts = {"actor": torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
            "critic": torch.optim.Adam(critic.parameters(), lr=args.lr_critic)}
    nets = {"actor": actor, "critic": critic, "actor_t": actor_t, "critic_t": critic_t}
    return {"nets": nets, "opts": opts, "max_action": max_action}


def _linears(system, name):
    actor, critic, actor_t, critic_t = (system["nets"][k] for k in ("actor", "critic", "actor_t", "critic_t"))
    module = {"actor": actor.net, "critic.q1": critic.q1, "critic.q2": critic.q2, "actor_t": actor_t.net,
              "critic_t.q1": critic_t.q1, "critic_t.q2": critic_t.q2}[name]
    return [m for m in module if isinstance(m, torch.nn.Linear)]


def get_layers(system, name):
    """[(W, b), ...] of one network, input layer first (y = x W^T + b), as detached copies."""
    return [(m.weight.detach().clone(), m.bias.detach().clone()) for m in _linears(system, name)]


def set_layers(system, name, layers):
    with torch.no_grad():
        for m, (w, b) in zip(_linears(system, name), layers):
            m.weight.copy_(w)
            m.bias.copy_(b)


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
        out = T.update(it, batch, system["nets"], system["opts"], args, system["max_action"])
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
        assert self.draws, f"the reference needs a {kind}{shape} draw the script did not make"
        got_kind, got_shape, value = self.draws.pop(0)
        assert (got_kind, got_shape) == (kind, tuple(shape)), \
            f"the script drew {got_kind}{got_shape} where the reference draws {kind}{tuple(shape)}"
        return value

    def done(self):
        assert not self.draws, f"the script made draws the reference does not: {[d[:2] for d in self.draws]}"


def mlp(layers, x):
    """ReLU MLP with explicit weights: x -> relu(x W1^T + b1) -> ... -> x WL^T + bL."""
    for i, (w, b) in enumerate(layers):
        x = x @ w.T + b
        if i < len(layers) - 1:
            x = torch.clamp(x, min=0.0)
    return x


def q_value(layers, s, a):
    return mlp(layers, torch.cat([s, a], -1))[:, 0]


def policy(layers, s, m):
    return m * torch.tanh(mlp(layers, s))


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


class Reference:
    """TD3BC++ from the equations of the module docstring, state as explicit tensors."""

    def __init__(self, params, cfg):
        self.p = {name: [(w.clone(), b.clone()) for w, b in layers] for name, layers in params.items()}
        self.cfg = cfg
        self.adam_actor = Adam(flat(self.p["actor"]), cfg["lr_actor"])
        self.adam_critic = Adam(flat(self.p["critic.q1"]) + flat(self.p["critic.q2"]), cfg["lr_critic"])
        self.log = {"gp_norms": [], "noise_clipped": 0, "action_clipped": 0}

    def step(self, it, batch, draws):
        c, p, m = self.cfg, self.p, self.cfg["max_action"]
        s, a, r, s2, not_done = batch
        out = {}
        # TD3 target with target policy smoothing (no gradient: plain tensors, nothing requires grad)
        eps = draws.take("randn", a.shape)
        raw = c["policy_noise"] * m * eps
        noise = torch.clamp(raw, -c["noise_clip"] * m, c["noise_clip"] * m)
        a2_raw = policy(p["actor_t"], s2, m) + noise
        a2 = torch.clamp(a2_raw, -m, m)
        self.log["noise_clipped"] += int((raw != noise).sum())
        self.log["action_clipped"] += int((a2_raw != a2).sum())
        y = r + c["discount"] * not_done * torch.minimum(q_value(p["critic_t.q1"], s2, a2),
                                                          q_value(p["critic_t.q2"], s2, a2))
        # Critic loss on leaf copies of the online critics
        q1_layers = unflat([t.clone().requires_grad_(True) for t in flat(p["critic.q1"])])
        q2_layers = unflat([t.clone().requires_grad_(True) for t in flat(p["critic.q2"])])
        q1, q2 = q_value(q1_layers, s, a), q_value(q2_layers, s, a)
        mse = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        out["critic"], out["q_mean"] = mse.item(), ((q1 + q2) / 2).mean().item()
        loss = mse
        # Gradient penalty, Eq. 10, every gp_every updates
        if c["gp_lambda"] > 0 and it % c["gp_every"] == 0:
            n = c["gp_repeats"]
            u = draws.take("rand", (n * s.shape[0], a.shape[1]))
            s_gp = torch.cat([s] * n, 0)  # the batch tiled n times: row j holds state j mod B
            a_gp = m * (2 * u - 1)  # uniform in [-m, m]^A
            norms = []
            for layers in (q1_layers, q2_layers):
                a_leaf = a_gp.clone().requires_grad_(True)
                (g,) = torch.autograd.grad(q_value(layers, s_gp, a_leaf).sum(), a_leaf, create_graph=True)
                norms.append(torch.sqrt((g ** 2).sum(-1)))
            terms = sum(torch.clamp(nrm - c["gp_k"], min=0.0) ** 2 for nrm in norms)
            gp = terms.mean()
            loss = loss + c["gp_lambda"] * gp
            allnorms = torch.cat(norms)
            out.update(gp=gp.item(), gp_norm_mean=allnorms.mean().item(), gp_norm_max=allnorms.max().item())
            self.log["gp_norms"].append(allnorms.detach())
        critic_leaves = flat(q1_layers) + flat(q2_layers)
        grads = torch.autograd.grad(loss, critic_leaves)
        new = self.adam_critic.step([t.detach() for t in critic_leaves], grads)
        k = len(flat(q1_layers))
        p["critic.q1"], p["critic.q2"] = unflat(new[:k]), unflat(new[k:])
        # Delayed actor update (Eq. 14) and soft target updates
        if it % c["policy_freq"] == 0:
            q_bar = ((q1 + q2) / 2).detach()  # BEFORE the critic step
            w = (q_bar - q_bar.min()) / (q_bar.max() - q_bar.min()) if c["cr"] else torch.ones_like(q_bar)
            actor_layers = unflat([t.clone().requires_grad_(True) for t in flat(p["actor"])])
            pi = policy(actor_layers, s, m)
            q_pi = q_value(p["critic.q1"], s, pi)  # critic AFTER its step
            lam = c["alpha"] / q_pi.abs().mean().detach()
            bc = ((pi - a) ** 2).mean(-1)
            actor_loss = -lam * q_pi.mean() + (w * bc).mean()
            out.update(actor=actor_loss.item(), bc=bc.mean().item(), w_mean=w.mean().item())
            grads = torch.autograd.grad(actor_loss, flat(actor_layers))
            p["actor"] = unflat(self.adam_actor.step([t.detach() for t in flat(actor_layers)], grads))
            tau = c["tau"]
            for online, target in (("actor", "actor_t"), ("critic.q1", "critic_t.q1"), ("critic.q2", "critic_t.q2")):
                p[target] = [(tau * w_ + (1 - tau) * wt, tau * b_ + (1 - tau) * bt)
                             for (w_, b_), (wt, bt) in zip(p[online], p[target])]
        draws.done()
        return out


# ---------------------------------------------------------------------------------------------
# The test setting: tiny batch, max_action 2, every hyperparameter away from its default so
# that a hard-coded constant in the script cannot pass, target nets that differ from the online
# ones, critics scaled so that ||grad_a Q|| straddles k (with default init the GP is exactly 0).
# ---------------------------------------------------------------------------------------------
OBS, ACT, B, MAX_ACTION, UPDATES = 5, 3, 8, 2.0, 10
BASE = dict(discount=0.9, tau=0.05, lr_actor=1e-3, lr_critic=2e-3, policy_noise=0.6, noise_clip=0.5,
            policy_freq=2, alpha=1.7, gp_lambda=0.7, gp_k=0.8, gp_every=3, gp_repeats=16,
            gp_actions="random", gp_closed_form=False, cr=True)
CONFIGS = {
    "td3bc++-double-backward": {},
    "td3bc++-closed-form": dict(gp_closed_form=True),
    "td3bc++-3-repeats": dict(gp_repeats=3),
    "td3+bc-baseline": dict(gp_lambda=0.0, cr=False),
}


def perturbed(layers, gen, scale):
    return [(w + scale * torch.randn(w.shape, generator=gen), b + scale * torch.randn(b.shape, generator=gen))
            for w, b in layers]


def scaled_last_layer(layers, factor):
    return layers[:-1] + [(layers[-1][0] * factor, layers[-1][1] * factor)]


def batches(gen, n):
    for _ in range(n):
        s = torch.randn(B, OBS, generator=gen)
        a = MAX_ACTION * (2 * torch.rand(B, ACT, generator=gen) - 1)
        r = torch.randn(B, generator=gen)
        s2 = torch.randn(B, OBS, generator=gen)
        not_done = (torch.arange(B) % 3 != 0).double()  # some terminal transitions in every batch
        yield s, a, r, s2, not_done


def setup(flags):
    torch.manual_seed(0)
    args = make_args(**flags)
    system = make_system(OBS, ACT, MAX_ACTION, args)
    gen = torch.Generator().manual_seed(1)
    for q in ("critic.q1", "critic.q2"):  # ||grad_a Q|| around k: the GP is active on some pairs
        set_layers(system, q, scaled_last_layer(get_layers(system, q), 12.0))
    for online, target in (("actor", "actor_t"), ("critic.q1", "critic_t.q1"), ("critic.q2", "critic_t.q2")):
        set_layers(system, target, perturbed(get_layers(system, online), gen, 0.05))
    params = {name: get_layers(system, name) for name in NETS}
    cfg = dict(flags, max_action=MAX_ACTION)
    return args, system, Reference(params, cfg), gen


def close(x, y, tol=1e-10):
    return abs(x - y) <= tol * (1 + abs(y))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_update_matches_the_reference_step(name):
    """TD3 target, critic loss, GP (Eq. 10, every gp_every, states repeated gp_repeats times, random
    actions in the box, k, lambda_GP), the delayed actor step with the CR-weighted BC term
    (Eq. 12, 14; W from the pre-step critics) and the soft target updates: 10 consecutive
    update() calls equal the reference in every loss and every parameter to 1e-10."""
    flags = dict(BASE, **CONFIGS[name])
    args, system, ref, gen = setup(flags)
    gp_steps, actor_steps = [], []
    for it, batch in enumerate(batches(gen, UPDATES), start=1):
        got, draws = run_update(system, it, batch, args)
        want = ref.step(it, batch, Draws(draws))
        assert set(got) == set(want), f"update {it}: the script logged {sorted(got)}, reference {sorted(want)}"
        for key in want:
            assert close(got[key], want[key]), f"update {it}: {key} = {got[key]!r}, reference {want[key]!r}"
        for net in NETS:
            for i, ((w, b), (w_ref, b_ref)) in enumerate(zip(get_layers(system, net), ref.p[net])):
                for what, x, x_ref in (("weight", w, w_ref), ("bias", b, b_ref)):
                    err = ((x - x_ref).abs() / (1 + x_ref.abs())).max().item()
                    assert err <= 1e-10, f"update {it}: {net} layer {i} {what} off by {err:.3g}"
        gp_steps += ["gp" in want]
        actor_steps += ["actor" in want]
    # The setting exercises what it claims to pin
    assert any(actor_steps) and not all(actor_steps)
    assert ref.log["noise_clipped"] > 0 and ref.log["action_clipped"] > 0
    if flags["gp_lambda"] > 0:
        assert gp_steps == [it % flags["gp_every"] == 0 for it in range(1, UPDATES + 1)]
        norms = torch.cat(ref.log["gp_norms"])
        assert (norms > flags["gp_k"]).any() and (norms < flags["gp_k"]).any(), "||grad_a Q|| must straddle k"
    else:
        assert not any(gp_steps)


def test_reference_gp_is_nonzero_and_straddles_k():
    """Eq. 10 in the test setting: with the scaled critics the penalty is non-zero (the default
    initialisation gives ||grad_a Q|| < k everywhere and GP = 0), and the script's logged GP
    equals the reference's."""
    flags = dict(BASE, gp_every=1)
    args, system, ref, gen = setup(flags)
    batch = next(batches(gen, 1))
    got, draws = run_update(system, 1, batch, args)
    want = ref.step(1, batch, Draws(draws))
    assert want["gp"] > 1e-3 and close(got["gp"], want["gp"])
    assert want["gp_norm_max"] > flags["gp_k"] > 0
