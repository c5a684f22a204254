"""TD3BC++: TD3+BC with a gradient penalty (GP) and critic-weighted constraint relaxation (CR).

Gao et al., "Robust Offline Reinforcement Learning with Gradient Penalty and Constraint Relaxation"
(arXiv 2210.10469). One standalone file in the paper's order:

    1. flags (paper defaults)              4. the update: TD3 target, critic loss + GP (Eq. 10),
    2. the dataset (contaminated-v1 .npz)     actor loss with the CR-weighted BC term (Eq. 4, 14)
    3. networks (TD3+BC's)                  5. evaluation and diagnostics   6. main loop

Baselines are one flag away (README, "Baselines"):
    TD3BC++   python td3bc_pp.py --dataset data/walker2d-er30.npz
    TD3+BC    ... --gp-lambda 0 --no-cr        +GP only  ... --no-cr     +CR only  ... --gp-lambda 0
    BC        ... --alpha 0 --gp-lambda 0 --no-cr     %BC / %TD3+BC  add --top-percent X

Equation numbers count the paper's numbered equations in order of appearance (the Fisher-BRC one
is unnumbered): Eq. 4 is TD3+BC, Eq. 10 the gradient penalty (label euqation:gradient_penalty),
Eq. 12 the min-max weight W, Eq. 14 TD3+BC with constraint relaxation.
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

# Paper Table 6 (alpha, lambda_GP) by task, used by `--preset paper`.
PAPER_PRESETS = {"walker2d": (2.5, 1.0), "hopper": (2.5, 1.0), "halfcheetah": (2.5, 1.0),
                 "door": (0.5, 1.0), "hammer": (0.2, 1.0), "pen": (0.5, 1.0), "relocate": (0.02, 0.1)}
DATASET_KEYS = {"observations": np.float32, "actions": np.float32, "rewards": np.float32,
                "next_observations": np.float32, "terminals": np.bool_, "timeouts": np.bool_,
                "is_expert": np.bool_}
CSV_FIELDS = ["step", "eval/return", "eval/return_std", "eval/normalized_score",
              "losses/critic", "losses/actor", "losses/gp", "losses/bc", "values/q_mean",
              "gp/grad_norm_mean", "gp/grad_norm_max", "cr/weight_mean",
              "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
              "diag/q_expert_mean", "diag/q_nonexpert_mean",
              "diag/grad_norm_policy_expert", "diag/grad_norm_policy_nonexpert", "eval/episode_returns"]


CKPT_MODULES = ("actor", "critic", "actor_t", "critic_t", "opt_actor", "opt_critic")  # nets + optimisers


class UsageError(Exception):
    """A problem the user can fix; main() prints it as one line and exits with code 2."""


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the usage block first; keep errors to one line
        raise UsageError(f"{message}; see --help")


# ----------------------------------------------------------------------------------------------
# 1. Flags
# ----------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = ArgumentParser(description="TD3BC++ (TD3+BC + gradient penalty + constraint relaxation)",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("data and run")
    g.add_argument("--dataset", type=str, default=None, help="contaminated-v1 .npz (make_contaminated.py)")
    g.add_argument("--env-id", type=str, default=None, help="evaluation env; default: the dataset's metadata")
    g.add_argument("--run-name", type=str, default=None, help="default: <setting>__td3bc_pp__<seed>__<time>")
    g.add_argument("--runs-dir", type=str, default="runs")
    g.add_argument("--resume", type=str, default=None, help="RUN_DIR: continue it with its saved flags")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--device", type=str, default="auto", choices=["auto", "cpu", "cuda"])
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--top-percent", type=float, default=None,
                   help="train on the X %% of transitions with the highest reward (%%BC, %%TD3+BC)")
    g.add_argument("--diag-size", type=int, default=1000,
                   help="held-out expert and non-expert transitions each, for the diag/ metrics")
    g = p.add_argument_group("TD3+BC (Fujimoto & Gu 2021)")
    g.add_argument("--total-updates", type=int, default=None,
                   help="default 1,000,000 (paper); with --resume: continue the run up to N updates")
    g.add_argument("--batch-size", type=int, default=256)
    g.add_argument("--discount", type=float, default=0.99)
    g.add_argument("--tau", type=float, default=0.005)
    g.add_argument("--lr-actor", type=float, default=3e-4)
    g.add_argument("--lr-critic", type=float, default=3e-4)
    g.add_argument("--policy-noise", type=float, default=0.2, help="target smoothing noise, x max_action")
    g.add_argument("--noise-clip", type=float, default=0.5, help="x max_action")
    g.add_argument("--policy-freq", type=int, default=2, help="actor and target update every N critic steps")
    g.add_argument("--alpha", type=float, default=None,
                   help="Eq. 4 alpha; 0 = entire BC; unset: 2.5, or Table 6 with --preset paper")
    g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=True)
    g = p.add_argument_group("TD3BC++ (Gao et al. 2022)")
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
                   help="critic-weighted constraint relaxation of the BC term (Eq. 14)")
    g.add_argument("--preset", type=str, default="none", choices=["none", "paper"],
                   help="paper: alpha and lambda_GP from paper Table 6 by task; explicit flags win")
    g = p.add_argument_group("evaluation and logging")
    g.add_argument("--eval-every", type=int, default=5000)
    g.add_argument("--eval-episodes", type=int, default=10)
    g.add_argument("--save-every", type=int, default=50_000, help="checkpoint every N updates (0: never)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=False)
    g.add_argument("--track", action=argparse.BooleanOptionalAction, default=False, help="log to wandb")
    g.add_argument("--wandb-project", type=str, default="td3bc-pp")
    return p.parse_args(argv)


def check_flags(args):
    positive = ["total_updates", "batch_size", "policy_freq", "gp_every", "gp_repeats", "eval_every", "threads",
                "eval_episodes"]
    for name in positive:
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    non_negative = ["alpha", "gp_lambda", "gp_k", "policy_noise", "noise_clip", "lr_actor", "lr_critic",
                    "save_every", "diag_size"]
    for name in non_negative:
        value = getattr(args, name)
        if value is not None and not (value >= 0 and math.isfinite(value)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {value}")
    if not 0 < args.tau <= 1:
        raise UsageError(f"--tau must be in (0, 1], got {args.tau}")
    if not 0 <= args.discount < 1:
        raise UsageError(f"--discount must be in [0, 1), got {args.discount}")
    if args.top_percent is not None and not 0 < args.top_percent <= 100:
        raise UsageError(f"--top-percent must be in (0, 100], got {args.top_percent}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but CUDA is not available; use --device cpu")


def task_of(env_id):
    """'Walker2d-v5' -> 'walker2d', 'AdroitHandDoor-v1' -> 'door'."""
    name = env_id.split("-")[0].lower()
    return name[len("adroithand"):] if name.startswith("adroithand") else name


def resolve_preset(args, env_id):
    """--preset paper fills alpha and lambda_GP from Table 6 unless given explicitly."""
    alpha, gp_lambda = 2.5, 1.0
    if args.preset == "paper":
        if task_of(env_id) not in PAPER_PRESETS:
            raise UsageError(f"--preset paper has no values for task '{task_of(env_id)}' ({env_id}); "
                             f"known: {', '.join(PAPER_PRESETS)}; set --alpha and --gp-lambda instead")
        alpha, gp_lambda = PAPER_PRESETS[task_of(env_id)]
    args.alpha = alpha if args.alpha is None else args.alpha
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
    if meta.get("format") != "contaminated-v1":
        raise UsageError(f"'{path}' has format {meta.get('format')!r}, expected 'contaminated-v1'")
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


def split_data(data, diag_size, top_percent, seed):
    """Hold out `diag_size` expert and non-expert transitions for the diag/ metrics (they are not
    trained on), then keep the top X % by reward when --top-percent is given (paper's %BC)."""
    rng = np.random.default_rng(seed)
    held = {}
    keep = np.ones(len(data["rewards"]), dtype=bool)
    for name, mask in (("expert", data["is_expert"]), ("nonexpert", ~data["is_expert"])):
        idx = np.flatnonzero(mask)
        # Hold out at most a tenth of a class, so tiny datasets keep most of their data.
        idx = rng.choice(idx, size=min(diag_size, len(idx) // 10), replace=False) if len(idx) else idx
        held[name] = {k: data[k][idx] for k in ("observations", "actions")}
        keep[idx] = False
    train = {k: v[keep] for k, v in data.items()}
    if top_percent is not None:
        n_top = max(1, int(round(len(train["rewards"]) * top_percent / 100)))
        top = np.sort(np.argsort(-train["rewards"], kind="stable")[:n_top])
        train = {k: v[top] for k, v in train.items()}
    return train, held


# ----------------------------------------------------------------------------------------------
# 3. Networks (TD3+BC: 256-256 ReLU actor with max_action * tanh, two 256-256 critics on (s, a))
# ----------------------------------------------------------------------------------------------
def mlp(inp, out, hidden=(256, 256)):
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    return nn.Sequential(*layers, nn.Linear(d, out))


class Actor(nn.Module):
    def __init__(self, obs_dim, act_dim, max_action):
        super().__init__()
        self.net, self.max_action = mlp(obs_dim, act_dim), max_action

    def forward(self, s):
        return self.max_action * torch.tanh(self.net(s))


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, s, a, a2=None):
        """(Q1(s, a), Q2(s, a2 or a)), each of shape (B,)."""
        return (self.q1(torch.cat([s, a], -1)).squeeze(-1),
                self.q2(torch.cat([s, a if a2 is None else a2], -1)).squeeze(-1))


# ----------------------------------------------------------------------------------------------
# 4. The update, equations in the paper's order
# ----------------------------------------------------------------------------------------------
def td3_target(critic_target, actor_target, r, s2, not_done, discount, policy_noise, noise_clip, max_action):
    """TD3 target y = r + gamma (1 - d) min_i Q'_i(s', clip(pi'(s') + clip(eps)))."""
    noise = (torch.randn(s2.shape[0], actor_target.net[-1].out_features, device=s2.device)
             * policy_noise * max_action).clamp(-noise_clip * max_action, noise_clip * max_action)
    a2 = (actor_target(s2) + noise).clamp(-max_action, max_action)
    q1, q2 = critic_target(s2, a2)
    return r + not_done * discount * torch.min(q1, q2)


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
    'policy' and 'dataset' are deterministic given s, so repeating would only duplicate pairs and
    leave the mean unchanged: they use the batch once."""
    if kind == "random":
        s = s.repeat(repeats, 1)
        return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action
    if kind == "policy":
        with torch.no_grad():
            return s, actor(s)
    return s, a


def cr_weights(q):
    """Eq. 12: W = (Q - Q_min) / (Q_max - Q_min) over the minibatch, with no gradient.
    Where all Q are equal (max == min) W = 1: no evidence to relax, so plain TD3+BC's BC term."""
    q = q.detach()
    q_min, q_max = q.min(), q.max()
    span = q_max - q_min
    return torch.where(span > 0, (q - q_min) / span.clamp_min(torch.finfo(q.dtype).tiny), torch.ones_like(q))


def actor_loss_fn(actor, critic, s, a, alpha, w):
    """Eq. 4 / Eq. 14: -lambda mean Q1(s, pi(s)) + mean(W * per-sample MSE(pi(s), a)),
    lambda = alpha / mean|Q1(s, pi(s))| (detached). W = 1 gives TD3+BC; alpha = 0 gives BC."""
    pi = actor(s)
    q = critic.q1(torch.cat([s, pi], -1)).squeeze(-1)
    lmbda = alpha / q.abs().mean().detach().clamp_min(1e-8)  # guard only for Q == 0 exactly
    bc = (pi - a).pow(2).mean(-1)  # per sample, averaged over action dims (F.mse_loss when W = 1)
    return -lmbda * q.mean() + (w * bc).mean(), bc.mean()


def update(it, batch, nets, opts, args, max_action, stats):
    """One TD3BC++ training step (it counts from 1). Statistics accumulate in `stats` on the
    device, so the step needs no host synchronisation."""
    actor, critic, actor_t, critic_t = nets
    s, a, r, s2, not_done = batch
    # TD3 critic target and loss
    with torch.no_grad():
        y = td3_target(critic_t, actor_t, r, s2, not_done, args.discount,
                       args.policy_noise, args.noise_clip, max_action)
    q1, q2 = critic(s, a)
    critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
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
    opts[1].zero_grad(set_to_none=True)
    critic_loss.backward()
    opts[1].step()
    # Delayed actor update with the (CR-weighted) BC term, then soft target updates
    if it % args.policy_freq == 0:
        # + CR (Eq. 12, 14): W from the mean of both critics at the dataset (s, a), computed in the
        # critic pass before this step's critic update, as in the authors' code.
        w = cr_weights((q1 + q2) / 2) if args.cr else torch.ones_like(q1)
        actor_loss, bc = actor_loss_fn(actor, critic, s, a, args.alpha, w)
        opts[0].zero_grad(set_to_none=True)
        actor_loss.backward()
        opts[0].step()
        with torch.no_grad():
            for net, target in ((actor, actor_t), (critic, critic_t)):
                torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), args.tau)
        accumulate(stats, "losses/actor", actor_loss)
        accumulate(stats, "losses/bc", bc)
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
def evaluate(actor, env, episodes, seed, obs_mean, obs_std, device):
    """Deterministic episodes; episode i of every evaluation starts from env seed `seed + i`."""
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad():
                s = (torch.as_tensor(obs, dtype=torch.float32, device=device) - obs_mean) / obs_std
                action = actor(s).cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            ret += float(reward)
            done = terminated or truncated
        returns.append(ret)
    return float(np.mean(returns)), float(np.std(returns)), returns


def diagnostics(actor, critic, held):
    """On held-out transitions: divergence p75 = 75th percentile of ||pi(s) - a||^2 (Fig. 4),
    mean Q of the dataset actions (Fig. 6) and ||grad_a Q1|| at the policy's actions (Fig. 3).
    Returns the metrics and the Q values (for histograms)."""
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
        grad = torch.autograd.grad(critic.q1(torch.cat([s, pa], -1)).sum(), pa)[0]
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
    """The documented policy.pt (README): everything needed to act, loadable with weights_only=True."""
    return {"format": "policy-v1", "algo": algo, "env_id": env_id,
            "obs_dim": actor.net[0].in_features, "act_dim": actor.net[-1].out_features,
            "max_action": float(actor.max_action), "hidden": [256, 256], "output": "tanh",
            "obs_mean": obs_mean.cpu().clone(), "obs_std": obs_std.cpu().clone(),
            "actor": {k: v.cpu().clone() for k, v in actor.net.state_dict().items()},
            "config": json.dumps(config)}


def algo_name(args):
    if args.alpha == 0:
        name = "BC"
    else:
        name = {(True, True): "TD3BC++", (True, False): "TD3+BC+GP", (False, True): "TD3+BC+CR",
                (False, False): "TD3+BC"}[(args.gp_lambda > 0, args.cr)]
    return ("%" + name) if args.top_percent is not None else name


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
        name = args.run_name or f"{meta.get('setting', 'dataset')}__td3bc_pp__{args.seed}__{int(time.time())}"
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
    train, held = split_data(data, args.diag_size, args.top_percent, args.seed)
    # TD3+BC state normalisation with the training data's mean and std (+1e-3)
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
    actor_t, critic_t = Actor(obs_dim, act_dim, max_action).to(device), Critic(obs_dim, act_dim).to(device)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    opts = (torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
            torch.optim.Adam(critic.parameters(), lr=args.lr_critic))
    nets = (actor, critic, actor_t, critic_t)

    rows, q_history, start, stats = [], {"step": [], "expert": [], "nonexpert": []}, 0, {}
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    if args.resume:
        if not os.path.isfile(ckpt_path):
            raise UsageError(f"'{run_dir}' has no checkpoint.pt yet; start it again without --resume")
        try:
            ckpt = torch.load(ckpt_path, weights_only=True, map_location=device)
            for module, key in zip(nets + opts, CKPT_MODULES):
                module.load_state_dict(ckpt[key])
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

    print(f"{algo} on {meta.get('setting', args.dataset)} ({n} transitions, env {env_id}, device {device}) "
          f"-> {run_dir}")
    ref_min, ref_max = float(meta["ref_min_score"]), float(meta["ref_max_score"])
    t0, t_last, it_last = time.time(), time.time(), start
    for it in range(start + 1, args.total_updates + 1):
        idx = torch.randint(0, n, (args.batch_size,), device=device)
        update(it, (S[idx], A[idx], R[idx], S2[idx], ND[idx]), nets, opts, args, max_action, stats)

        if it % args.eval_every == 0 or it == args.total_updates:
            ret, ret_std, returns = evaluate(actor, env, args.eval_episodes, args.seed + 100, obs_mean, obs_std,
                                             device)
            diag, qs = diagnostics(actor, critic, held)
            row = {"step": it, "eval/return": ret, "eval/return_std": ret_std,
                   "eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min),
                   **read_stats(stats), **diag,
                   "eval/episode_returns": " ".join(f"{r:.1f}" for r in returns)}  # episode i: env seed+100+i
            rows.append(row)
            write_csv(os.path.join(run_dir, "progress.csv"), rows)
            q_history["step"].append(it)
            for k in ("expert", "nonexpert"):
                q_history[k].append(qs.get(k, np.zeros(0, np.float32)).tolist())
            sps = (it - it_last) / (time.time() - t_last)
            t_last, it_last = time.time(), it
            if writer:
                for k, v in row.items():
                    if not isinstance(v, str):
                        writer.add_scalar(k, v, it)
                writer.add_scalar("charts/SPS", sps, it)
            if args.track:
                wandb.log({**row, "charts/SPS": sps}, step=it)
            print(f"update {it:>8}  return {ret:9.1f}  normalized {row['eval/normalized_score']:6.1f}  "
                  f"critic {row.get('losses/critic', float('nan')):8.3f}  gp {row.get('losses/gp', 0):.4f}  "
                  f"|grad_a Q| {row.get('gp/grad_norm_mean', float('nan')):.3f}  SPS {sps:.0f}", flush=True)

        if args.save_every and (it % args.save_every == 0 or it == args.total_updates):  # end too: extendable
            ckpt = {"step": it, "rows": json.dumps(rows), "q_history": json.dumps(q_history), "stats": stats,
                    "rng_cpu": torch.get_rng_state(),
                    **{key: m.state_dict() for key, m in zip(CKPT_MODULES, nets + opts)}}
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
