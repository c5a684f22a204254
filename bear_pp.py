"""BEAR++: BEAR-QL with a gradient penalty (GP) and critic-weighted constraint relaxation (CR).

Gao et al., "Robust Offline Reinforcement Learning with Gradient Penalty and Constraint Relaxation"
(arXiv 2210.10469). One standalone file in the paper's order:

    1. flags (paper defaults)              4. the update: behaviour VAE, BEAR target and critic
    2. the dataset (contaminated-v1 .npz)     loss + GP (Eq. 10), actor loss with the MMD constraint
    3. networks (BEAR-QL's, as in rlkit)      weighted by CR (Eq. 5, 12, 13), Lagrange multiplier
                                           5. evaluation and diagnostics   6. main loop

Baselines are one flag away (docs/bear.md):
    BEAR++    python bear_pp.py --dataset data/walker2d-er30.npz --preset paper
    BEAR-QL   ... --gp-lambda 0 --no-cr        +GP only  ... --no-cr     +CR only  ... --gp-lambda 0

BEAR-QL follows the implementation the paper ran, rail-berkeley/d4rl_evaluations (rlkit's
BEARTrainer); comments marked "rlkit" say where, "d3rlpy" where that cross-check differs, and
docs/bear.md lists every difference.
Equation numbers count the paper's numbered equations in order of appearance (the Fisher-BRC one
is unnumbered): Eq. 5 is BEAR-QL, Eq. 10 the gradient penalty (label euqation:gradient_penalty),
Eq. 12 the min-max weight W, Eq. 13 BEAR-QL with constraint relaxation.
"""
import argparse
import csv
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# MMD kernel by task (the settings of rail-berkeley/d4rl_evaluations; Gaussian for Adroit, paper
# appendix) and lambda_GP from paper Table 6, used by `--preset paper`.
PAPER_PRESETS = {"walker2d": ("laplacian", 1.0), "hopper": ("laplacian", 1.0),
                 "halfcheetah": ("gaussian", 1.0), "door": ("gaussian", 1.0), "hammer": ("gaussian", 1.0),
                 "pen": ("gaussian", 1.0), "relocate": ("gaussian", 0.1)}
DATASET_KEYS = {"observations": np.float32, "actions": np.float32, "rewards": np.float32,
                "next_observations": np.float32, "terminals": np.bool_, "timeouts": np.bool_,
                "is_expert": np.bool_}
CSV_FIELDS = ["step", "eval/return", "eval/return_std", "eval/normalized_score",
              "losses/critic", "losses/actor", "losses/gp", "losses/vae", "values/q_mean",
              "bear/mmd", "bear/mmd_weighted", "bear/alpha",
              "gp/grad_norm_mean", "gp/grad_norm_max", "cr/weight_mean",
              "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
              "diag/q_expert_mean", "diag/q_nonexpert_mean",
              "diag/grad_norm_policy_expert", "diag/grad_norm_policy_nonexpert"]
# nets + optimisers, in the order of the checkpoint
CKPT_MODULES = ("actor", "critic", "critic_t", "vae", "opt_actor", "opt_critic", "opt_vae", "opt_alpha")


class UsageError(Exception):
    """A problem the user can fix; main() prints it as one line and exits with code 2."""


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the usage block first; keep errors to one line
        raise UsageError(f"{message}; see --help")


# ----------------------------------------------------------------------------------------------
# 1. Flags
# ----------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = ArgumentParser(description="BEAR++ (BEAR-QL + gradient penalty + constraint relaxation)",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("data and run")
    g.add_argument("--dataset", type=str, default=None, help="contaminated-v1 .npz (make_contaminated.py)")
    g.add_argument("--env-id", type=str, default=None, help="evaluation env; default: the dataset's metadata")
    g.add_argument("--run-name", type=str, default=None, help="default: <setting>__bear_pp__<seed>__<time>")
    g.add_argument("--runs-dir", type=str, default="runs")
    g.add_argument("--resume", type=str, default=None, help="RUN_DIR: continue it with its saved flags")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", type=str, default="auto", choices=["auto", "cpu", "cuda"])
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--diag-size", type=int, default=1000,
                   help="held-out expert and non-expert transitions each, for the diag/ metrics")
    g = p.add_argument_group("BEAR-QL (Kumar et al. 2019; rlkit settings of d4rl_evaluations)")
    g.add_argument("--total-updates", type=int, default=None,
                   help="default 1,000,000 (paper); with --resume: continue the run up to N updates")
    g.add_argument("--batch-size", type=int, default=256)
    g.add_argument("--discount", type=float, default=0.99)
    g.add_argument("--tau", type=float, default=0.005, help="soft target update of the critics, every step")
    g.add_argument("--lr-actor", type=float, default=1e-4)
    g.add_argument("--lr-critic", type=float, default=3e-4)
    g.add_argument("--lr-vae", type=float, default=3e-4)
    g.add_argument("--lr-alpha", type=float, default=1e-3, help="Adam on log alpha (Lagrange multiplier)")
    g.add_argument("--target-samples", type=int, default=10, help="actor samples at s' in the target")
    g.add_argument("--target-mix", type=float, default=0.75,
                   help="target mixes mix*min + (1-mix)*max of the two target critics")
    g.add_argument("--mmd-samples", type=int, default=4, help="actor and VAE samples per state for the MMD")
    g.add_argument("--kernel", type=str, default=None, choices=["laplacian", "gaussian"],
                   help="MMD kernel; unset: laplacian, or by task with --preset paper")
    g.add_argument("--mmd-sigma", type=float, default=20.0, help="MMD kernel width sigma")
    g.add_argument("--epsilon", type=float, default=0.05, help="MMD threshold epsilon of Eq. 5 / Eq. 13")
    g.add_argument("--warmup-steps", type=int, default=40_000,
                   help="first N updates train the actor on the MMD constraint only")
    g.add_argument("--eval-samples", type=int, default=100,
                   help="evaluation acts with the highest-Q1 of N actor samples; 0: max_action*tanh(mean)")
    g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=False,
                   help="normalise states with the dataset mean and std (rlkit's BEAR does not)")
    g = p.add_argument_group("BEAR++ (Gao et al. 2022)")
    g.add_argument("--gp-lambda", type=float, default=None,
                   help="lambda_GP of Eq. 10; 0 = no GP; unset: 1, or Table 6 with --preset paper")
    g.add_argument("--gp-k", type=float, default=1.0, help="gradient-norm threshold k of Eq. 10")
    g.add_argument("--gp-every", type=int, default=5, help="GP every N critic updates (paper: N = 5)")
    g.add_argument("--gp-repeats", type=int, default=16, help="batch states repeated N times for GP")
    g.add_argument("--gp-actions", type=str, default="random", choices=["random", "policy", "dataset"],
                   help="GP actions: uniform in the action box (paper), pi(s), or the dataset action")
    g.add_argument("--gp-closed-form", action=argparse.BooleanOptionalAction, default=False,
                   help="faster closed-form grad_a Q of the ReLU critic instead of double backward")
    g.add_argument("--cr", action=argparse.BooleanOptionalAction, default=True,
                   help="critic-weighted constraint relaxation of the MMD constraint (Eq. 13)")
    g.add_argument("--preset", type=str, default="none", choices=["none", "paper"],
                   help="paper: kernel by task (d4rl_evaluations) and lambda_GP (Table 6); explicit flags win")
    g = p.add_argument_group("evaluation and logging")
    g.add_argument("--eval-every", type=int, default=5000)
    g.add_argument("--eval-episodes", type=int, default=10)
    g.add_argument("--save-every", type=int, default=50_000, help="checkpoint every N updates (0: never)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=False)
    g.add_argument("--track", action=argparse.BooleanOptionalAction, default=False, help="log to wandb")
    g.add_argument("--wandb-project", type=str, default="bear-pp")
    return p.parse_args(argv)


def check_flags(args):
    positive = ["total_updates", "batch_size", "target_samples", "mmd_samples", "gp_every", "gp_repeats",
                "eval_every", "eval_episodes", "threads"]
    for name in positive:
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    non_negative = ["gp_lambda", "gp_k", "lr_actor", "lr_critic", "lr_vae", "lr_alpha", "epsilon",
                    "warmup_steps", "eval_samples", "save_every", "diag_size"]
    for name in non_negative:
        value = getattr(args, name)
        if value is not None and not (value >= 0 and math.isfinite(value)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
    if not (args.mmd_sigma > 0 and math.isfinite(args.mmd_sigma)):
        raise UsageError(f"--mmd-sigma must be a finite number > 0, got {args.mmd_sigma}")
    if not 0 <= args.target_mix <= 1:
        raise UsageError(f"--target-mix must be in [0, 1], got {args.target_mix}")
    if not 0 < args.tau <= 1:
        raise UsageError(f"--tau must be in (0, 1], got {args.tau}")
    if not 0 <= args.discount < 1:
        raise UsageError(f"--discount must be in [0, 1), got {args.discount}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but CUDA is not available; use --device cpu")


def task_of(env_id):
    """'Walker2d-v5' -> 'walker2d', 'AdroitHandDoor-v1' -> 'door'."""
    name = env_id.split("-")[0].lower()
    return name[len("adroithand"):] if name.startswith("adroithand") else name


def resolve_preset(args, env_id):
    """--preset paper fills the kernel and lambda_GP by task unless given explicitly."""
    kernel, gp_lambda = "laplacian", 1.0
    if args.preset == "paper":
        if task_of(env_id) not in PAPER_PRESETS:
            raise UsageError(f"--preset paper has no values for task '{task_of(env_id)}' ({env_id}); "
                             f"known: {', '.join(PAPER_PRESETS)}; set --kernel and --gp-lambda instead")
        kernel, gp_lambda = PAPER_PRESETS[task_of(env_id)]
    args.kernel = kernel if args.kernel is None else args.kernel
    args.gp_lambda = gp_lambda if args.gp_lambda is None else args.gp_lambda


# ----------------------------------------------------------------------------------------------
# 2. The dataset (format "contaminated-v1", see README) and the evaluation env
# ----------------------------------------------------------------------------------------------
def load_dataset(path):
    """Read and check a contaminated-v1 .npz; returns (arrays dict, metadata dict)."""
    if not path or not os.path.isfile(path):
        raise UsageError(f"dataset file '{path}' not found; build one with make_contaminated.py (README)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # zip, pickle or format errors all mean: not a readable .npz
        raise UsageError(f"cannot read '{path}' as an .npz file ({type(e).__name__}: {e}); "
                         f"rebuild it with make_contaminated.py")
    missing = [k for k in list(DATASET_KEYS) + ["metadata"] if k not in data]
    if missing:
        raise UsageError(f"'{path}' lacks the keys {missing}; see the dataset format in the README")
    n = len(data["observations"]) if data["observations"].ndim else 0
    for key, dtype in DATASET_KEYS.items():
        arr = data[key]
        if arr.dtype != dtype:
            raise UsageError(f"'{key}' in '{path}' has dtype {arr.dtype}, expected {np.dtype(dtype)}; "
                             f"convert it with .astype(np.{np.dtype(dtype).name})")
        ndim = 2 if key in ("observations", "actions", "next_observations") else 1
        if arr.ndim != ndim or len(arr) != n:
            raise UsageError(f"'{key}' in '{path}' has shape {arr.shape}, expected "
                             f"({n}{', dim' if ndim == 2 else ''}); all arrays need the same first dimension")
        if dtype == np.float32 and not np.isfinite(arr).all():
            raise UsageError(f"'{key}' in '{path}' holds NaN or inf values; clean or rebuild the dataset")
    if n == 0:
        raise UsageError(f"'{path}' holds no transitions")
    if data["next_observations"].shape != data["observations"].shape:
        raise UsageError(f"next_observations {data['next_observations'].shape} and observations "
                         f"{data['observations'].shape} in '{path}' differ in shape")
    try:
        meta = json.loads(str(data.pop("metadata")[()]))
    except (ValueError, TypeError) as e:
        raise UsageError(f"'metadata' in '{path}' is not a JSON string ({e}); see the README format")
    if not isinstance(meta, dict) or meta.get("format") != "contaminated-v1":
        raise UsageError(f"'{path}' has metadata {str(meta)[:60]!r}, expected format 'contaminated-v1'")
    for key in ("env_id", "ref_min_score", "ref_max_score"):
        if key not in meta:
            raise UsageError(f"metadata of '{path}' lacks '{key}'; see the README format")
    return data, meta


def make_env(env_id):
    import gymnasium as gym
    if env_id.startswith("AdroitHand"):
        try:
            import gymnasium_robotics  # noqa: F401  (registers the Adroit envs)
        except ImportError:
            raise UsageError(f"{env_id} needs gymnasium-robotics: pip install 'gymnasium-robotics<=1.4.2'")
    try:
        return gym.make(env_id)
    except Exception as e:
        raise UsageError(f"cannot make env '{env_id}' ({type(e).__name__}: {e}); pass a gymnasium id "
                         f"such as Walker2d-v5 with --env-id")


def check_env(env, data):
    obs_dim, act_dim = data["observations"].shape[1], data["actions"].shape[1]
    if env.observation_space.shape != (obs_dim,):
        raise UsageError(f"dataset observations have dim {obs_dim} but {env.spec.id} has "
                         f"{env.observation_space.shape}; pass the matching --env-id")
    if env.action_space.shape != (act_dim,):
        raise UsageError(f"dataset actions have dim {act_dim} but {env.spec.id} has "
                         f"{env.action_space.shape}; pass the matching --env-id")
    high = env.action_space.high
    if not (np.allclose(env.action_space.low, -high) and np.allclose(high, high[0])):
        raise UsageError(f"{env.spec.id}'s action box is not [-h, h] with one h for every dimension, "
                         f"which this script assumes (max_action * tanh); rescale the env's actions")
    if np.abs(data["actions"]).max() > high.max() + 1e-4:
        raise UsageError(f"dataset actions reach {np.abs(data['actions']).max():.3f}, outside the action "
                         f"bound {high.max()} of {env.spec.id}; clip them with np.clip")
    return float(high.max())


def split_data(data, diag_size, seed):
    """Hold out `diag_size` expert and non-expert transitions for the diag/ metrics (they are not
    trained on)."""
    rng = np.random.default_rng(seed)
    held = {}
    keep = np.ones(len(data["rewards"]), dtype=bool)
    for name, mask in (("expert", data["is_expert"]), ("nonexpert", ~data["is_expert"])):
        idx = np.flatnonzero(mask)
        # Hold out at most a tenth of a class, so tiny datasets keep most of their data.
        idx = rng.choice(idx, size=min(diag_size, len(idx) // 10), replace=False) if len(idx) else idx
        held[name] = {k: data[k][idx] for k in ("observations", "actions")}
        keep[idx] = False
    return {k: v[keep] for k, v in data.items()}, held


# ----------------------------------------------------------------------------------------------
# 3. Networks (rlkit's BEAR: tanh-Gaussian 256-256 actor, two 256-256 critics, a 750-750 VAE)
#    PyTorch's default initialisation throughout (rlkit uses fan-in init and +-1e-3 last layers).
# ----------------------------------------------------------------------------------------------
def mlp(inp, out, hidden=(256, 256)):
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, out))


def cat_sa(s, x):
    """cat([s, x], -1) with s broadcast over x's extra sample dimension: s (B, S), x (B, n, X)."""
    if x.dim() > s.dim():
        s = s.unsqueeze(-2).expand(*x.shape[:-1], s.shape[-1])
    return torch.cat([s, x], -1)


class Actor(nn.Module):
    """tanh-Gaussian policy: one layer outputs (mean, log_std) of u, log_std clamped to [-5, 2];
    a = max_action * tanh(u). No target actor (rlkit)."""

    def __init__(self, obs_dim, act_dim, max_action):
        super().__init__()
        self.net, self.max_action = mlp(obs_dim, 2 * act_dim), max_action

    def forward(self, s):
        """The deterministic action max_action * tanh(mean) (policy.pt, diagnostics, GP 'policy')."""
        return self.max_action * torch.tanh(self.net(s).chunk(2, -1)[0])

    def sample(self, s, n, generator=None):
        """n reparameterised samples per state: (actions, pre-tanh u), each of shape (B, n, A)."""
        mean, log_std = self.net(s).chunk(2, -1)
        eps = torch.randn((*mean.shape[:-1], n, mean.shape[-1]), device=s.device, generator=generator)
        u = mean.unsqueeze(-2) + log_std.clamp(-5, 2).exp().unsqueeze(-2) * eps
        return self.max_action * torch.tanh(u), u


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, s, a, a2=None):
        """(Q1(s, a), Q2(s, a2 or a)), each of shape a.shape[:-1]: (B,) or (B, n) for n samples."""
        return (self.q1(cat_sa(s, a)).squeeze(-1),
                self.q2(cat_sa(s, a if a2 is None else a2)).squeeze(-1))


class VAE(nn.Module):
    """Behaviour model beta (rlkit, from BCQ): encoder (s, a) -> 750 -> 750 -> (mean, log_std clamped
    to [-4, 15]) of a 2|A|-dim latent z; decoder (s, z) -> 750 -> 750 -> max_action * tanh."""

    def __init__(self, obs_dim, act_dim, max_action):
        super().__init__()
        self.latent_dim, self.max_action = 2 * act_dim, max_action
        self.encoder = mlp(obs_dim + act_dim, 2 * self.latent_dim, hidden=(750, 750))
        self.decoder = mlp(obs_dim + self.latent_dim, act_dim, hidden=(750, 750))

    def forward(self, s, a):
        """Reconstruction of a through z ~ q(z | s, a): (recon, mean, std)."""
        mean, log_std = self.encoder(torch.cat([s, a], -1)).chunk(2, -1)
        std = log_std.clamp(-4, 15).exp()
        return self.decode(s, mean + std * torch.randn(mean.shape, device=s.device))[0], mean, std

    def decode(self, s, z):
        """(max_action * tanh(u), pre-tanh u) of the decoder at (s, z)."""
        u = self.decoder(cat_sa(s, z))
        return self.max_action * torch.tanh(u), u

    def sample(self, s, n):
        """n behaviour actions per state, z ~ N(0, I) clipped to [-0.5, 0.5]: each of shape (B, n, A)."""
        return self.decode(s, torch.randn((s.shape[0], n, self.latent_dim), device=s.device).clamp(-0.5, 0.5))


# ----------------------------------------------------------------------------------------------
# 4. The update, equations in the paper's order
# ----------------------------------------------------------------------------------------------
def vae_loss(recon, a, mean, std):
    """Behaviour cloning of beta: MSE(recon, a) + 0.5 KL(N(mean, std^2) || N(0, I)), each a mean over
    all elements (rlkit)."""
    kl = -0.5 * (1 + std.pow(2).log() - mean.pow(2) - std.pow(2)).mean()
    return F.mse_loss(recon, a) + 0.5 * kl


def bear_target(critic_target, actor, r, s2, not_done, discount, n_samples, mix):
    """BEAR-QL target (BCQ's soft clipped double Q): with a'_j ~ pi(.|s'), j = 1..n,
    y = r + gamma (1 - d) max_j [mix min(Q1', Q2')(s', a'_j) + (1 - mix) max(Q1', Q2')(s', a'_j)]."""
    q1, q2 = critic_target(s2, actor.sample(s2, n_samples)[0])
    return r + not_done * discount * (mix * torch.min(q1, q2) + (1 - mix) * torch.max(q1, q2)).max(1).values


def action_gradients(critic, s, a, closed_form=False):
    """(grad_a Q1(s, a), grad_a Q2(s, a)), differentiable w.r.t. the critic's weights.

    Default: autograd with create_graph=True (double backward). Both critics' gradients come from
    one backward pass, each critic getting its own leaf copy of the actions.
    closed_form=True (--gp-closed-form): relu_mlp_input_grad, equal up to float rounding, faster.
    """
    if closed_form:
        return tuple(relu_mlp_input_grad(q, torch.cat([s, a], -1))[:, s.shape[1]:] for q in (critic.q1, critic.q2))
    a1 = a.detach().clone().requires_grad_(True)
    a2 = a.detach().clone().requires_grad_(True)
    q1, q2 = critic(s, a1, a2)
    return torch.autograd.grad(q1.sum() + q2.sum(), (a1, a2), create_graph=True)


def relu_mlp_input_grad(net, x):
    """Input gradient of a scalar ReLU MLP in closed form: W_0^T D_1 W_1^T D_2 ... W_L^T, with D_i
    the diagonal 0/1 ReLU masks at x. The masks are piecewise constant (zero derivative), so the
    result is differentiable w.r.t. the weights exactly as double backward makes it. It is cheaper:
    no second pass through the forward graph, and the first product is taken with the constant
    mask, (m_L * w_L) @ W_{L-1} = m_L @ (w_L^T * W_{L-1}), which needs no gradient w.r.t. m_L."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    masks = []
    with torch.no_grad():
        for layer in linears[:-1]:
            x = layer(x)
            masks.append(x > 0)
            x = x.relu()
    v = masks[-1].to(x.dtype) @ (linears[-1].weight.T * linears[-2].weight)
    for layer, mask in zip(reversed(linears[:-2]), reversed(masks[:-1])):
        v = (v * mask) @ layer.weight
    return v


def gradient_penalty(critic, s, a, k, closed_form=False):
    """Eq. 10 without lambda_GP: mean over (s, a) of sum_i ReLU(||grad_a Q_i(s, a)||_2 - k)^2.
    Returns (penalty, per-pair gradient norms of shape (2, B)) for logging."""
    norms = torch.stack([g.norm(dim=-1) for g in action_gradients(critic, s, a, closed_form)])
    return F.relu(norms - k).pow(2).sum(0).mean(), norms.detach()


def gp_actions(kind, s, a, actor, repeats, max_action):
    """The (s, a) pairs of the GP. Paper: states repeated 16x with uniform actions in the box.
    'policy' (the deterministic max_action * tanh(mean)) and 'dataset' are deterministic given s,
    so repeating would only duplicate pairs and leave the mean unchanged: they use the batch once."""
    if kind == "random":
        s = s.repeat(repeats, 1)
        return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action
    if kind == "policy":
        with torch.no_grad():
            return s, actor(s)
    return s, a


def mmd(x, y, kernel, sigma):
    """MMD between the sample sets x (B, n, A) and y (B, m, A) of each state, shape (B,):
    sqrt(mean k(x, x') + mean k(y, y') - 2 mean k(x, y) + 1e-6) with the laplacian kernel
    exp(-sum|x - y| / (2 sigma)) or the gaussian exp(-sum (x - y)^2 / (2 sigma)) (rlkit; sigma not squared)."""
    def mean_kernel(u, v):
        diff = u.unsqueeze(2) - v.unsqueeze(1)  # (B, n, m, A)
        dist = diff.abs().sum(-1) if kernel == "laplacian" else diff.pow(2).sum(-1)
        return torch.exp(-dist / (2 * sigma)).mean((1, 2))
    return (mean_kernel(x, x) + mean_kernel(y, y) - 2 * mean_kernel(x, y) + 1e-6).sqrt()


def behaviour_q(critic, s, beta_actions):
    """Q(s, beta(s)) for W: the mean over both critics and over the n behaviour samples at s, (B,)."""
    q1, q2 = critic(s, beta_actions)
    return (q1 + q2).mean(-1) / 2


def cr_weights(q):
    """Eq. 12: W = (Q - Q_min) / (Q_max - Q_min) over the minibatch, with no gradient.
    Where all Q are equal (max == min) W = 1: no evidence to relax, so plain BEAR-QL's constraint."""
    q = q.detach()
    q_min, q_max = q.min(), q.max()
    span = q_max - q_min
    return torch.where(span > 0, (q - q_min) / span.clamp_min(torch.finfo(q.dtype).tiny), torch.ones_like(q))


def lagrange_step(log_alpha, opt_alpha, constraint, epsilon):
    """Dual ascent on alpha (E[W MMD] - epsilon): Adam descends -alpha (constraint - epsilon), so
    alpha rises while the constraint exceeds epsilon and falls below it; log alpha is clamped to
    [-5, 10] (rlkit). `constraint` is detached: this step moves log alpha only."""
    opt_alpha.zero_grad(set_to_none=True)
    (-(log_alpha.exp() * (constraint.detach() - epsilon))).backward()
    opt_alpha.step()
    with torch.no_grad():
        log_alpha.clamp_(-5.0, 10.0)


def update(it, batch, nets, log_alpha, opts, args, max_action, stats):
    """One BEAR++ training step (it counts from 1). Statistics accumulate in `stats` on the device,
    so the step needs no host synchronisation.

    Order (rlkit): the VAE steps first, then the critic, actor and Lagrange losses are all built on
    the same pre-update critic and actor and all backward passes run before any of their optimiser
    steps. rlkit's own code steps the critics before the actor's backward, which current PyTorch
    rejects ("modified by an inplace operation"); d3rlpy instead updates the actor after the critic.
    """
    actor, critic, critic_t, vae = nets
    opt_actor, opt_critic, opt_vae, opt_alpha = opts
    s, a, r, s2, not_done = batch
    # Behaviour model beta: the VAE (rlkit trains it first, on the same batch)
    recon, mean, std = vae(s, a)
    loss_vae = vae_loss(recon, a, mean, std)
    opt_vae.zero_grad(set_to_none=True)
    loss_vae.backward()
    opt_vae.step()
    accumulate(stats, "losses/vae", loss_vae)
    # BEAR-QL critic target and loss; next actions come from the current actor (no target actor)
    with torch.no_grad():
        y = bear_target(critic_t, actor, r, s2, not_done, args.discount, args.target_samples, args.target_mix)
    q1, q2 = critic(s, a)
    critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)  # = rlkit's two losses and two Adams
    accumulate(stats, "losses/critic", critic_loss)
    accumulate(stats, "values/q_mean", (q1 + q2).mean() / 2)
    # + GP (Eq. 10), every gp_every critic updates
    if args.gp_lambda > 0 and it % args.gp_every == 0:
        s_gp, a_gp = gp_actions(args.gp_actions, s, a, actor, args.gp_repeats, max_action)
        gp, norms = gradient_penalty(critic, s_gp, a_gp, args.gp_k, args.gp_closed_form)
        critic_loss = critic_loss + args.gp_lambda * gp
        accumulate(stats, "losses/gp", gp)
        accumulate(stats, "gp/grad_norm_mean", norms.mean())
        accumulate(stats, "gp/grad_norm_max", norms.max(), reduce=torch.maximum)
    # Actor: MMD(beta(s), pi(.|s)) on pre-tanh actions of mmd_samples samples each (Eq. 5),
    # weighted per state by W(s, beta(s)) (Eq. 12, 13) from the same behaviour samples.
    with torch.no_grad():
        beta_actions, beta_u = vae.sample(s, args.mmd_samples)
        w = cr_weights(behaviour_q(critic, s, beta_actions)) if args.cr else torch.ones_like(r)
    pi_actions, pi_u = actor.sample(s, args.mmd_samples)
    divergence = mmd(pi_u, beta_u, args.kernel, args.mmd_sigma)
    weighted = w * divergence
    constraint = weighted.mean()  # E[W MMD], held to epsilon
    alpha = log_alpha.exp().detach()
    actor_loss = (alpha * (weighted - args.epsilon)).mean()
    if it > args.warmup_steps:  # warm-up: the constraint alone (rlkit, d3rlpy)
        actor_loss = actor_loss - torch.min(*critic(s, pi_actions[:, 0])).mean()
    opt_critic.zero_grad(set_to_none=True)
    opt_actor.zero_grad(set_to_none=True)
    critic_loss.backward()
    actor_loss.backward(inputs=list(actor.parameters()))  # the actor's Q term does not train the critic
    opt_critic.step()
    opt_actor.step()
    # Lagrange multiplier, every step as in rlkit (d3rlpy leaves alpha fixed during warm-up)
    lagrange_step(log_alpha, opt_alpha, constraint, args.epsilon)
    with torch.no_grad():
        torch._foreach_lerp_(list(critic_t.parameters()), list(critic.parameters()), args.tau)
    accumulate(stats, "losses/actor", actor_loss)
    accumulate(stats, "bear/mmd", divergence.mean())
    accumulate(stats, "bear/mmd_weighted", constraint)
    accumulate(stats, "bear/alpha", alpha)
    accumulate(stats, "cr/weight_mean", w.mean())


def accumulate(stats, key, value, reduce=torch.add):
    value = value.detach()
    stats[key] = value.clone() if key not in stats else reduce(stats[key], value)
    stats["n/" + key] = stats.get("n/" + key, 0) + 1


def read_stats(stats):
    """Means (maximum for *_max) since the last call; one host sync per evaluation."""
    out = {k: float(v) / (1 if k.endswith("_max") else stats["n/" + k])
           for k, v in stats.items() if not k.startswith("n/")}
    stats.clear()
    return out


# ----------------------------------------------------------------------------------------------
# 5. Evaluation and the paper's diagnostics (Fig. 3, 4, 6)
# ----------------------------------------------------------------------------------------------
def evaluate(actor, critic, env, episodes, seed, obs_mean, obs_std, device, n_samples):
    """Episode i of every evaluation starts from env seed `seed + i`. As in rlkit, each step acts with
    the highest-Q1 of n_samples actor samples (n_samples = 0: the deterministic max_action *
    tanh(mean) of policy.pt). The samples draw from their own generator, seeded per episode, so
    evaluating never changes the training's random stream."""
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        generator = torch.Generator(device=device).manual_seed(seed + i)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad():
                s = (torch.as_tensor(obs, dtype=torch.float32, device=device) - obs_mean) / obs_std
                if n_samples:
                    candidates = actor.sample(s, n_samples, generator)[0]
                    action = candidates[critic.q1(cat_sa(s, candidates)).argmax()]
                else:
                    action = actor(s)
            obs, reward, terminated, truncated, _ = env.step(action.cpu().numpy())
            ret += float(reward)
            done = terminated or truncated
        returns.append(ret)
    return float(np.mean(returns)), float(np.std(returns))


def diagnostics(actor, critic, held):
    """On held-out transitions: divergence p75 = 75th percentile of ||pi(s) - a||^2 (Fig. 4), with
    pi(s) the deterministic action, mean Q of the dataset actions (Fig. 6) and ||grad_a Q1|| at the
    policy's actions (Fig. 3). Returns the metrics and the Q values (for histograms)."""
    out, qs = {}, {}
    for name, part in held.items():
        keys = [f"diag/divergence_p75_{name}", f"diag/q_{name}_mean", f"diag/grad_norm_policy_{name}"]
        if len(part["observations"]) == 0:
            out.update(dict.fromkeys(keys, float("nan")))
            continue
        s, a = part["observations"], part["actions"]
        with torch.no_grad():
            pi = actor(s)
            q1, q2 = critic(s, a)
        pa = pi.clone().requires_grad_(True)
        grad = torch.autograd.grad(critic.q1(cat_sa(s, pa)).sum(), pa)[0]
        qs[name] = ((q1 + q2) / 2).cpu().numpy()
        out.update(zip(keys, [float(torch.quantile((pi - a).pow(2).sum(-1), 0.75)),
                              float(qs[name].mean()), float(grad.norm(dim=-1).mean())]))
    return out, qs


# ----------------------------------------------------------------------------------------------
# 6. Files (config, progress, checkpoints, policy.pt) and the main loop
# ----------------------------------------------------------------------------------------------
def atomic_write(path, write):
    """Write via a temporary file in the same folder, then rename: never a half-written file."""
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path, text):
    with open(path, "w") as f:
        f.write(text)


def save_npz(path, **arrays):
    with open(path, "wb") as f:  # a file object keeps numpy from appending ".npz" to the temp name
        np.savez_compressed(f, **arrays)


def write_csv(path, rows):
    def write(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
    atomic_write(path, write)


def policy_file(actor, env_id, obs_mean, obs_std, algo, config):
    """The documented policy.pt (docs/bear.md): loadable with weights_only=True. Output
    'tanh_gaussian': the last layer gives 2 * act_dim values, the first half the mean;
    the deterministic action is max_action * tanh(mean)."""
    return {"format": "policy-v1", "algo": algo, "env_id": env_id,
            "obs_dim": actor.net[0].in_features, "act_dim": actor.net[-1].out_features // 2,
            "max_action": float(actor.max_action), "hidden": [256, 256], "output": "tanh_gaussian",
            "obs_mean": obs_mean.cpu().clone(), "obs_std": obs_std.cpu().clone(),
            "actor": {k: v.cpu().clone() for k, v in actor.net.state_dict().items()},
            "config": json.dumps(config)}


def algo_name(args):
    return {(True, True): "BEAR++", (True, False): "BEAR-QL+GP", (False, True): "BEAR-QL+CR",
            (False, False): "BEAR-QL"}[(args.gp_lambda > 0, args.cr)]


def setup_run(args):
    """Resolve flags and the run folder; on --resume the saved flags are used."""
    if args.resume:
        config_path = os.path.join(args.resume, "config.json")
        if not os.path.isfile(config_path):
            raise UsageError(f"'{args.resume}' is not a run folder (no config.json); pass the folder "
                             f"printed by the run you want to continue")
        with open(config_path) as f:
            saved = json.load(f)
        if args.total_updates is not None and args.total_updates != saved["total_updates"]:
            saved["total_updates"] = args.total_updates  # continue to another length; remember it
            atomic_write(config_path, lambda p: write_text(p, json.dumps(saved, indent=2)))
        saved.update(resume=args.resume, device=args.device)
        args = argparse.Namespace(**saved)
        return args, args.resume
    if args.dataset is None:
        raise UsageError("--dataset PATH is required (or --resume RUN_DIR); build one with make_contaminated.py")
    args.total_updates = 1_000_000 if args.total_updates is None else args.total_updates
    return args, None


def main(argv=None):
    args, run_dir = setup_run(parse_args(argv))
    check_flags(args)
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and
                                                             torch.cuda.is_available()) else "cpu")
    data, meta = load_dataset(args.dataset)
    env_id = args.env_id or meta["env_id"]
    resolve_preset(args, env_id)
    env = make_env(env_id)
    max_action = check_env(env, data)
    algo = algo_name(args)
    if run_dir is None:
        name = args.run_name or f"{meta.get('setting', 'dataset')}__bear_pp__{args.seed}__{int(time.time())}"
        run_dir = os.path.join(args.runs_dir, name)
        if os.path.exists(run_dir):
            raise UsageError(f"run folder '{run_dir}' exists; pick another --run-name or --resume it")
        os.makedirs(run_dir)
        args.run_name, args.env_id = name, env_id
        config = dict(vars(args), algo=algo, dataset_metadata=meta)
        atomic_write(os.path.join(run_dir, "config.json"), lambda p: write_text(p, json.dumps(config, indent=2)))
    with open(os.path.join(run_dir, "config.json")) as f:
        config = json.load(f)

    torch.manual_seed(args.seed)
    train, held = split_data(data, args.diag_size, args.seed)
    # Optional state normalisation (TD3+BC's: training data mean and std + 1e-3); off by default
    obs = torch.as_tensor(train["observations"], device=device)
    obs_mean = obs.mean(0) if args.normalize_states else torch.zeros(obs.shape[1], device=device)
    obs_std = (obs.std(0, correction=0) + 1e-3  # population std, as numpy's in the TD3+BC reference
               if args.normalize_states else torch.ones(obs.shape[1], device=device))
    norm = lambda x: (torch.as_tensor(x, device=device) - obs_mean) / obs_std  # noqa: E731
    # The whole dataset lives on the device; indices are drawn there too.
    S, S2 = norm(train["observations"]), norm(train["next_observations"])
    A = torch.as_tensor(train["actions"], device=device)
    R = torch.as_tensor(train["rewards"], device=device)
    ND = 1.0 - torch.as_tensor(train["terminals"], device=device).float()  # timeouts do bootstrap
    held = {k: {"observations": norm(v["observations"]), "actions": torch.as_tensor(v["actions"], device=device)}
            for k, v in held.items()}
    n, obs_dim, act_dim = len(R), S.shape[1], A.shape[1]

    actor, critic = Actor(obs_dim, act_dim, max_action).to(device), Critic(obs_dim, act_dim).to(device)
    critic_t, vae = Critic(obs_dim, act_dim).to(device), VAE(obs_dim, act_dim, max_action).to(device)
    critic_t.load_state_dict(critic.state_dict())
    log_alpha = nn.Parameter(torch.zeros((), device=device))  # alpha = 1 at the start (rlkit)
    opts = (torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
            torch.optim.Adam(critic.parameters(), lr=args.lr_critic),
            torch.optim.Adam(vae.parameters(), lr=args.lr_vae),
            torch.optim.Adam([log_alpha], lr=args.lr_alpha))
    nets = (actor, critic, critic_t, vae)
    modules = dict(zip(CKPT_MODULES, nets + opts))

    rows, q_history, start, stats = [], {"step": [], "expert": [], "nonexpert": []}, 0, {}
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    if args.resume:
        if not os.path.isfile(ckpt_path):
            raise UsageError(f"'{run_dir}' has no checkpoint.pt yet; start it again without --resume")
        try:
            ckpt = torch.load(ckpt_path, weights_only=True, map_location=device)
            for key, module in modules.items():
                module.load_state_dict(ckpt[key])
            with torch.no_grad():
                log_alpha.copy_(ckpt["log_alpha"])
        except Exception as e:
            raise UsageError(f"cannot load '{ckpt_path}' ({type(e).__name__}: {e}); it is damaged or from "
                             f"another version: start the run again without --resume")
        torch.set_rng_state(ckpt["rng_cpu"].cpu())  # map_location moved it
        if device.type == "cuda" and "rng_cuda" in ckpt:
            torch.cuda.set_rng_state(ckpt["rng_cuda"].cpu())
        start, stats = ckpt["step"], ckpt["stats"]
        rows = json.loads(ckpt["rows"])
        q_history = {k: list(v) for k, v in json.loads(ckpt["q_history"]).items()}
        print(f"resumed {run_dir} at update {start}")

    writer = None
    if args.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter
            writer = SummaryWriter(run_dir)
        except ImportError:
            print("warning: --tensorboard needs `pip install tensorboard`; logging to CSV only", file=sys.stderr)
    if args.track:
        import wandb
        wandb.init(project=args.wandb_project, name=config["run_name"], config=config, resume="allow")

    print(f"{algo} on {meta.get('setting', args.dataset)} ({n} transitions, env {env_id}, kernel {args.kernel}, "
          f"device {device}) -> {run_dir}")
    ref_min, ref_max = float(meta["ref_min_score"]), float(meta["ref_max_score"])
    t0, t_last, it_last = time.time(), time.time(), start
    for it in range(start + 1, args.total_updates + 1):
        idx = torch.randint(0, n, (args.batch_size,), device=device)
        update(it, (S[idx], A[idx], R[idx], S2[idx], ND[idx]), nets, log_alpha, opts, args, max_action, stats)

        if it % args.eval_every == 0 or it == args.total_updates:
            ret, ret_std = evaluate(actor, critic, env, args.eval_episodes, args.seed + 100, obs_mean, obs_std,
                                    device, args.eval_samples)
            diag, qs = diagnostics(actor, critic, held)
            row = {"step": it, "eval/return": ret, "eval/return_std": ret_std,
                   "eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min), **read_stats(stats), **diag}
            rows.append(row)
            write_csv(os.path.join(run_dir, "progress.csv"), rows)
            q_history["step"].append(it)
            for k in ("expert", "nonexpert"):
                q_history[k].append(qs.get(k, np.zeros(0, np.float32)).tolist())
            sps = (it - it_last) / (time.time() - t_last)
            t_last, it_last = time.time(), it
            if writer:
                for k, v in row.items():
                    writer.add_scalar(k, v, it)
                writer.add_scalar("charts/SPS", sps, it)
            if args.track:
                wandb.log({**row, "charts/SPS": sps}, step=it)
            print(f"update {it:>8}  return {ret:9.1f}  normalized {row['eval/normalized_score']:6.1f}  "
                  f"critic {row.get('losses/critic', float('nan')):8.3f}  mmd {row.get('bear/mmd', float('nan')):.4f}  "
                  f"alpha {row.get('bear/alpha', float('nan')):.3g}  gp {row.get('losses/gp', 0):.4f}  "
                  f"|grad_a Q| {row.get('gp/grad_norm_mean', float('nan')):.3f}  SPS {sps:.0f}", flush=True)

        if args.save_every and (it % args.save_every == 0 or it == args.total_updates):  # end too: extendable
            ckpt = {"step": it, "rows": json.dumps(rows), "q_history": json.dumps(q_history), "stats": stats,
                    "rng_cpu": torch.get_rng_state(), "log_alpha": log_alpha.detach().clone(),
                    **{key: module.state_dict() for key, module in modules.items()}}
            if device.type == "cuda":
                ckpt["rng_cuda"] = torch.cuda.get_rng_state()
            atomic_write(ckpt_path, lambda p: torch.save(ckpt, p))

    atomic_write(os.path.join(run_dir, "policy.pt"),
                 lambda p: torch.save(policy_file(actor, env_id, obs_mean, obs_std, algo, config), p))
    q_arrays = {f"q_{k}": np.array(q_history[k], dtype=np.float32) for k in ("expert", "nonexpert")}
    atomic_write(os.path.join(run_dir, "q_values.npz"),
                 lambda p: save_npz(p, step=np.array(q_history["step"]), **q_arrays))
    if writer:
        writer.close()
    print(f"done in {time.time() - t0:.0f} s: {run_dir}/policy.pt, progress.csv")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UsageError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # one line, even around a library's message
        sys.exit(2)
