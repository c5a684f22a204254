"""TD3BC++: TD3+BC with a gradient penalty (GP) and critic-weighted constraint relaxation (CR).

Gao et al., "Robust Offline Reinforcement Learning with Gradient Penalty and Constraint Relaxation"
(arXiv 2210.10469), on top of TD3+BC (Fujimoto & Gu 2021). The file reads like the paper:
flags, networks, the update (equations in order), evaluation, main loop; the infrastructure a
reader can skip (checks, files, checkpoints, logging) is below main(), behind a banner that says
which of its names the method calls (copy the whole file to run it).

    TD3BC++   python td3bc_pp.py --dataset runs/data/walker2d-ER7.npz
    TD3+BC    ... --gp-lambda 0 --no-cr        +GP only  ... --no-cr     +CR only  ... --gp-lambda 0
    BC        ... --alpha 0 --gp-lambda 0 --no-cr     %BC / %TD3+BC  add --top-percent X

Equation numbers count the paper's numbered equations in order of appearance: Eq. 4 is TD3+BC,
Eq. 10 the gradient penalty, Eq. 12 the min-max weight W, Eq. 14 TD3+BC with constraint relaxation.
"""
import argparse
import csv
import io
import json
import math
import os
import shlex
import shutil
import signal
import sys
import threading
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# Paper Table 7 (alpha, lambda_GP) by task, used by `--preset paper`.
PAPER_PRESETS = {"walker2d": (2.5, 1.0), "hopper": (2.5, 1.0), "halfcheetah": (2.5, 1.0),
                 "door": (0.5, 1.0), "hammer": (0.2, 1.0), "pen": (0.5, 1.0), "relocate": (0.02, 0.1)}


# ----------------------------------------------------------------------------------------------
# 1. Flags (the paper's defaults; docs/td3bc_pp.md lists them with their sources)
# ----------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = ArgumentParser(description="TD3BC++ (TD3+BC + gradient penalty + constraint relaxation)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("data and run")
    g.add_argument("--dataset", type=str, default=None, help="contaminated-v1 .npz (make_contaminated.py)")
    g.add_argument("--env-id", type=str, default=None, help="evaluation env; default: the dataset's metadata")
    g.add_argument("--allow-env-mismatch", action="store_true",
                   help="evaluate in an --env-id other than the dataset's (scores use that env's D4RL refs)")
    g.add_argument("--run-name", type=str, default=None, help="default: <setting>__td3bc_pp__<seed>__<time>")
    g.add_argument("--runs-dir", type=str, default="runs")
    g.add_argument("--resume", type=str, default=None, help="RUN_DIR: continue it with its saved flags")
    g.add_argument("--overwrite", action="store_true", help="start an existing --run-name again from scratch")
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
                   help="Eq. 4 alpha; 0 = entire BC; unset: 2.5, or Table 7 with --preset paper")
    g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=True)
    g = p.add_argument_group("TD3BC++ (Gao et al. 2022)")
    g.add_argument("--gp-lambda", type=float, default=None,
                   help="lambda_GP of Eq. 10; 0 = no GP; unset: 1, or Table 7 with --preset paper")
    g.add_argument("--gp-k", type=float, default=1.0, help="gradient-norm threshold k of Eq. 10")
    g.add_argument("--gp-every", type=int, default=5, help="GP every N critic updates (paper: N = 5)")
    g.add_argument("--gp-repeats", type=int, default=16, help="batch states repeated N times for GP")
    g.add_argument("--gp-actions", type=str, default="random", choices=["random", "policy", "dataset"],
                   help="GP actions: uniform in the action box (paper), pi(s), or the dataset action")
    g.add_argument("--gp-closed-form", action=argparse.BooleanOptionalAction, default=True,
                   help="grad_a Q of the ReLU critic in closed form; --no-gp-closed-form: by double backward "
                        "(the same values up to float rounding, slower)")
    g.add_argument("--cr", action=argparse.BooleanOptionalAction, default=True,
                   help="critic-weighted constraint relaxation of the BC term (Eq. 14)")
    g.add_argument("--preset", type=str, default="none", choices=["none", "paper"],
                   help="paper: alpha and lambda_GP from paper Table 7 by task; explicit flags win")
    g = p.add_argument_group("evaluation and logging")
    g.add_argument("--eval-every", type=int, default=5000)
    g.add_argument("--eval-episodes", type=int, default=10)
    g.add_argument("--save-every", type=int, default=50_000, help="checkpoint every N updates (0: never)")
    g.add_argument("--tensorboard", action=argparse.BooleanOptionalAction, default=False)
    g.add_argument("--track", action=argparse.BooleanOptionalAction, default=False, help="log to wandb")
    g.add_argument("--wandb-project", type=str, default="td3bc-pp")
    return p.parse_args(argv)


def resolve_preset(args, env_id):
    """--preset paper fills alpha and lambda_GP from Table 7 unless given explicitly."""
    alpha, gp_lambda = 2.5, 1.0
    if args.preset == "paper":
        if task_of(env_id) not in PAPER_PRESETS:
            raise UsageError(f"--preset paper has no values for task '{task_of(env_id)}' ({env_id}); "
                             f"known: {', '.join(PAPER_PRESETS)}; set --alpha and --gp-lambda instead")
        alpha, gp_lambda = PAPER_PRESETS[task_of(env_id)]
    args.alpha = alpha if args.alpha is None else args.alpha
    args.gp_lambda = gp_lambda if args.gp_lambda is None else args.gp_lambda


def algo_name(args):
    if args.alpha == 0:
        name = "BC"
    else:
        name = {(True, True): "TD3BC++", (True, False): "TD3+BC+GP", (False, True): "TD3+BC+CR",
                (False, False): "TD3+BC"}[(args.gp_lambda > 0, args.cr)]
    return ("%" + name) if args.top_percent is not None else name


# ----------------------------------------------------------------------------------------------
# 2. Networks (TD3+BC: 256-256 ReLU actor with max_action * tanh, two 256-256 critics on (s, a))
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

    def forward(self, s, a):
        """(Q1(s, a), Q2(s, a)), each of shape (B,)."""
        sa = torch.cat([s, a], -1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# 3. The update, equations in the paper's order
# ----------------------------------------------------------------------------------------------
def td3_target(critic_t, actor_t, r, s2, not_done, discount, policy_noise, noise_clip, max_action):
    """TD3 target y = r + gamma (1 - d) min_i Q'_i(s', a'), a' = clip(pi'(s') + clip(eps, -c, c)),
    eps ~ N(0, sigma^2); sigma and c are fractions of max_action (TD3+BC)."""
    noise = (torch.randn(s2.shape[0], actor_t.net[-1].out_features, device=s2.device)
             * policy_noise * max_action).clamp(-noise_clip * max_action, noise_clip * max_action)
    next_action = (actor_t(s2) + noise).clamp(-max_action, max_action)
    return r + not_done * discount * torch.min(*critic_t(s2, next_action))


# ---- shared: the gradient penalty (Eq. 10), the CR weight (Eq. 12), soft target updates -------
def gp_pairs(kind, s, a, actor, repeats, max_action):
    """The (s, a) pairs of the GP. Paper: the batch states repeated 16x, each with an action drawn
    uniformly in the action box. 'policy' (the deterministic pi(s)) and 'dataset' are fixed given s,
    so repeating would only duplicate pairs and leave the mean unchanged: they use the batch once."""
    if kind == "random":
        s = s.repeat(repeats, 1)
        return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action
    if kind == "policy":
        with torch.no_grad():
            return s, actor(s)
    return s, a


def action_gradients(critic, s, a, closed_form=False):
    """(grad_a Q1(s, a), grad_a Q2(s, a)), differentiable w.r.t. the critic's weights, by one of two paths:
    closed_form=True (the trainer's default, --gp-closed-form): relu_mlp_input_grad, for ReLU MLP critics;
    closed_form=False (--no-gp-closed-form; any critic): double backward (create_graph=True), each critic
    on its own leaf copy of the actions. Both give the same values up to float rounding (tested)."""
    if closed_form:
        return tuple(relu_mlp_input_grad(q, torch.cat([s, a], -1))[:, s.shape[1]:] for q in (critic.q1, critic.q2))
    a1, a2 = a.detach().clone().requires_grad_(True), a.detach().clone().requires_grad_(True)
    q_sum = critic.q1(torch.cat([s, a1], -1)).sum() + critic.q2(torch.cat([s, a2], -1)).sum()
    return torch.autograd.grad(q_sum, (a1, a2), create_graph=True)


def relu_mlp_input_grad(net, x):
    """Input gradient of a scalar ReLU MLP in closed form: W_0^T D_1 W_1^T D_2 ... W_L^T, with D_i
    the diagonal 0/1 ReLU masks at x. The masks are piecewise constant (zero derivative), so the
    result is differentiable w.r.t. the weights exactly as double backward makes it, without a
    second pass through the forward graph (docs/performance.md)."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    masks = []
    with torch.no_grad():
        for layer in linears[:-1]:
            x = layer(x)
            masks.append(x > 0)
            x = x.relu()
    v = masks[-1].to(x.dtype) @ (linears[-1].weight.T * linears[-2].weight)  # (m_L w_L^T) W_{L-1}
    for layer, mask in zip(reversed(linears[:-2]), reversed(masks[:-1])):
        v = (v * mask) @ layer.weight
    return v


def gradient_penalty(critic, s, a, k, closed_form=False):
    """Eq. 10 without lambda_GP: mean over (s, a) of sum_i ReLU(||grad_a Q_i(s, a)||_2 - k)^2.
    Returns (penalty, per-pair gradient norms of shape (2, B)) for logging."""
    norms = torch.stack([g.norm(dim=-1) for g in action_gradients(critic, s, a, closed_form)])
    return F.relu(norms - k).pow(2).sum(0).mean(), norms.detach()


def cr_weights(q):
    """Eq. 12: W = (Q - Q_min) / (Q_max - Q_min) over the minibatch, with no gradient.
    Where all Q are equal (max == min) W = 1: no evidence to relax, the unweighted constraint."""
    q = q.detach()
    q_min, q_max = q.min(), q.max()
    span = q_max - q_min
    return torch.where(span > 0, (q - q_min) / span.clamp_min(torch.finfo(q.dtype).tiny), torch.ones_like(q))


def soft_update(target, net, tau):
    """theta' <- tau theta + (1 - tau) theta'."""
    with torch.no_grad():
        for p_t, p in zip(target.parameters(), net.parameters()):
            p_t.lerp_(p, tau)
# ---- end shared -------------------------------------------------------------------------------


def actor_loss_fn(actor, critic, s, a, alpha, w):
    """Eq. 4 / Eq. 14: -lambda mean Q1(s, pi(s)) + mean(W * per-sample MSE(pi(s), a)),
    lambda = alpha / mean|Q1(s, pi(s))| (detached), as the TD3+BC code computes it; the paper writes
    the mean |Q(s, a)| (docs/td3bc_pp.md, deviations). W = 1 gives TD3+BC; alpha = 0 gives BC."""
    pi = actor(s)
    q = critic.q1(torch.cat([s, pi], -1)).squeeze(-1)
    lmbda = alpha / q.abs().mean().detach().clamp_min(1e-8)  # guard only for Q == 0 exactly
    bc = (pi - a).pow(2).mean(-1)  # per sample, averaged over action dims (F.mse_loss when W = 1)
    return -lmbda * q.mean() + (w * bc).mean(), bc.mean()


def update(it, batch, nets, opts, args, max_action):
    """One TD3BC++ training step (it counts from 1); returns this step's metrics as tensors
    (no host synchronisation)."""
    actor, critic, actor_t, critic_t = nets["actor"], nets["critic"], nets["actor_t"], nets["critic_t"]
    s, a, r, s2, not_done = batch
    # TD3 critic loss: sum_i E[(Q_i(s, a) - y)^2]
    with torch.no_grad():
        y = td3_target(critic_t, actor_t, r, s2, not_done, args.discount, args.policy_noise,
                       args.noise_clip, max_action)
    q1, q2 = critic(s, a)
    td_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
    log = {"losses/critic": td_loss, "values/q_mean": (q1 + q2).mean() / 2}
    # + lambda_GP * GP (Eq. 10), every gp_every critic updates
    critic_loss = td_loss
    if args.gp_lambda > 0 and it % args.gp_every == 0:
        s_gp, a_gp = gp_pairs(args.gp_actions, s, a, actor, args.gp_repeats, max_action)
        gp, norms = gradient_penalty(critic, s_gp, a_gp, args.gp_k, args.gp_closed_form)
        critic_loss = td_loss + args.gp_lambda * gp
        log.update({"losses/gp": gp, "gp/grad_norm_mean": norms.mean(), "gp/grad_norm_max": norms.max()})
    opts["critic"].zero_grad(set_to_none=True)
    critic_loss.backward()
    opts["critic"].step()
    # Delayed actor step with the CR-weighted BC term (Eq. 14), then soft target updates
    if it % args.policy_freq == 0:
        # W (Eq. 12) from the mean of both critics at the dataset (s, a), computed in the critic
        # pass before this step's critic update, as in the authors' code.
        w = cr_weights((q1 + q2) / 2) if args.cr else torch.ones_like(q1)
        actor_loss, bc = actor_loss_fn(actor, critic, s, a, args.alpha, w)
        opts["actor"].zero_grad(set_to_none=True)
        actor_loss.backward()
        opts["actor"].step()
        soft_update(actor_t, actor, args.tau)
        soft_update(critic_t, critic, args.tau)
        log.update({"losses/actor": actor_loss, "losses/bc": bc, "cr/weight_mean": w.mean()})
    return {k: v.detach() for k, v in log.items()}


# ----------------------------------------------------------------------------------------------
# 4. Evaluation and the paper's diagnostics (Fig. 3, 4, 6)
# ----------------------------------------------------------------------------------------------
def evaluate(actor, env, episodes, seed, obs_mean, obs_std, device):
    """Returns of deterministic episodes; episode i of every evaluation starts from env seed seed + i."""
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
    return returns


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
# 5. Main loop
# ----------------------------------------------------------------------------------------------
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


def main(argv=None):
    run = open_run(parse_args(argv), "td3bc_pp")  # flags, dataset, env and run folder (infrastructure)
    args, device, max_action = run.args, run.device, run.max_action
    torch.manual_seed(args.seed)
    train, held = split_data(run.data, args.diag_size, args.top_percent, args.seed)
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
    nets = {"actor": actor, "critic": critic, "actor_t": actor_t, "critic_t": critic_t}
    opts = {"actor": torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
            "critic": torch.optim.Adam(critic.parameters(), lr=args.lr_critic)}
    state = load_checkpoint(run, nets, opts)  # step 0 and empty logs for a new run

    log = Logger(run, state["step"])
    with StopOnSignal() as stop:
        for it in range(state["step"] + 1, args.total_updates + 1):
            idx = torch.randint(0, n, (args.batch_size,), device=device)
            metrics = update(it, (S[idx], A[idx], R[idx], S2[idx], ND[idx]), nets, opts, args, max_action)
            accumulate(state["stats"], metrics)
            if it % args.eval_every == 0 or it == args.total_updates:
                returns = evaluate(actor, run.env, args.eval_episodes, args.seed + 100, obs_mean, obs_std, device)
                diag, qs = diagnostics(actor, critic, held)
                row = log.evaluation(state, it, returns, diag, qs)  # progress.csv; columns: docs/formats.md
                print(f"update {it:>8}  return {row['eval/return']:9.1f}  normalized {row['eval/normalized_score']:6.1f}"
                      f"  critic {row['losses/critic']:8.3f}  |grad_a Q1(pi)| {diag['diag/grad_norm_policy_nonexpert']:7.3f}"
                      f"  gp {row.get('losses/gp', 0.0):.4f}  SPS {log.sps:.0f}", flush=True)
            if stop.requested or (args.save_every and (it % args.save_every == 0 or it == args.total_updates)):
                save_checkpoint(run, it, nets, opts, state)  # at the end too, so a run can be extended
            if stop.requested:
                return stop.exit(run, it)
    save_policy(run, actor, obs_mean, obs_std, state)
    log.close()
    return 0


# ==============================================================================================
# Infrastructure a reader can skip: errors, flag checks, the dataset, the run folder, checkpoints,
# logging and signals. Skip it to read the method, but keep it in a copy that is to run: the parts
# above call ten names defined below (ArgumentParser, UsageError, task_of, open_run, load_checkpoint,
# save_checkpoint, save_policy, Logger, accumulate, StopOnSignal), and `python td3bc_pp.py` starts at
# cli(), the last function. Sections 2-4 alone (networks, the update, evaluation) need only torch and
# numpy. The blocks between "shared:" markers are identical in td3bc_pp.py and bear_pp.py
# (tests/test_shared_blocks.py checks it); the rest is this script's own.
# ==============================================================================================
def check_flags(args):
    positive = ["total_updates", "batch_size", "policy_freq", "gp_every", "gp_repeats", "eval_every", "threads",
                "eval_episodes"]
    non_negative = ["alpha", "gp_lambda", "gp_k", "policy_noise", "noise_clip", "lr_actor", "lr_critic",
                    "save_every", "diag_size"]
    check_numbers(args, positive, non_negative)
    if args.top_percent is not None and not 0 < args.top_percent <= 100:
        raise UsageError(f"--top-percent must be in (0, 100], got {args.top_percent}")


CSV_FIELDS = ["step", "eval/return", "eval/return_std", "eval/normalized_score",
              "losses/critic", "losses/actor", "losses/gp", "losses/bc", "values/q_mean",
              "gp/grad_norm_mean", "gp/grad_norm_max", "cr/weight_mean",
              "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
              "diag/q_expert_mean", "diag/q_nonexpert_mean",
              "diag/grad_norm_policy_expert", "diag/grad_norm_policy_nonexpert", "eval/episode_returns"]
POLICY_OUTPUT, POLICY_HEADS = "tanh", 1  # policy.pt: act_dim outputs; action = max_action * tanh(output)
# Flags whose default differs from what runs made before the flag (or the default) existed did: those runs
# resume with these values. --gp-closed-form became the default later; runs before it used double backward.
LEGACY_DEFAULTS = {"gp_closed_form": False}


# ---- shared: errors and checks ----------------------------------------------------------------
class UsageError(Exception):
    """A problem the user can fix; the script prints it as one line and exits with code 2."""


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the usage block first; keep errors to one line
        raise UsageError(f"{message}; see --help")


def check_numbers(args, positive, non_negative):
    for name in positive + non_negative:
        value, low = getattr(args, name), 1 if name in positive else 0
        if value is not None and not (value >= low and math.isfinite(value)):
            raise UsageError(f"--{name.replace('_', '-')} must be a finite number >= {low}, got {value}")
    if not (0 < args.tau <= 1 and 0 <= args.discount < 1):
        raise UsageError(f"--tau must be in (0, 1] and --discount in [0, 1), got {args.tau} and {args.discount}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda was asked for but CUDA is not available; use --device cpu")


def task_of(env_id):
    """'Walker2d-v5' -> 'walker2d', 'AdroitHandDoor-v1' -> 'door'."""
    name = env_id.split("-")[0].lower()
    return name[len("adroithand"):] if name.startswith("adroithand") else name
# ---- end shared -------------------------------------------------------------------------------


# ---- shared: the dataset and the evaluation env -----------------------------------------------
DATASET_KEYS = {"observations": np.float32, "actions": np.float32, "rewards": np.float32,
                "next_observations": np.float32, "terminals": np.bool_, "timeouts": np.bool_,
                "is_expert": np.bool_}
# D4RL's reference scores, normalised score = 100 (R - min) / (max - min): make_contaminated.py writes
# them into each dataset's metadata; this table serves an --env-id other than the dataset's.
D4RL_REF_SCORES = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0),
                   "walker2d": (1.629008, 4592.3), "door": (-56.512833, 2880.5693087298737),
                   "hammer": (-274.856578, 12794.134825156867), "pen": (96.262799, 3076.8331017826877),
                   "relocate": (-6.425911, 4233.877797728884)}


def load_dataset(path):
    """A contaminated-v1 .npz (docs/datasets.md) as (arrays, metadata). make_contaminated.py writes
    valid files; these checks turn any other file into one line saying what is wrong."""
    if not path or not os.path.isfile(path):
        raise UsageError(f"dataset file '{path}' not found; build one with make_contaminated.py (README)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta = json.loads(str(data.pop("metadata")[()])) if "metadata" in data else None
    except Exception as e:  # zip, pickle, format or JSON errors all mean: not a readable dataset
        raise UsageError(f"cannot read '{path}' as an .npz with a JSON 'metadata' string ({type(e).__name__}: "
                         f"{e}); rebuild it with make_contaminated.py")
    missing = [k for k in DATASET_KEYS if k not in data] + ([] if meta is not None else ["metadata"])
    if missing:
        raise UsageError(f"'{path}' lacks the keys {missing}; see docs/datasets.md for the format")
    obs = data["observations"]
    n = obs.shape[0] if obs.ndim else 0
    for key, dtype in DATASET_KEYS.items():
        arr, ndim = data[key], 2 if key in ("observations", "actions", "next_observations") else 1
        if arr.dtype != dtype:
            raise UsageError(f"'{key}' in '{path}' has dtype {arr.dtype}, expected {np.dtype(dtype)}; "
                             f"convert it with .astype(np.{np.dtype(dtype).name})")
        if arr.ndim != ndim or len(arr) != n or (key == "next_observations" and arr.shape != obs.shape):
            raise UsageError(f"'{key}' in '{path}' has shape {arr.shape}, expected ({n}{', dim' if ndim == 2 else ''})"
                             f" with the rows of observations {obs.shape}")
        if dtype == np.float32 and not np.isfinite(arr).all():
            raise UsageError(f"'{key}' in '{path}' holds NaN or inf values; clean or rebuild the dataset")
    if n == 0:
        raise UsageError(f"'{path}' holds no transitions")
    if not (isinstance(meta, dict) and meta.get("format") == "contaminated-v1" and
            all(k in meta for k in ("env_id", "ref_min_score", "ref_max_score"))):
        raise UsageError(f"'{path}' has metadata {str(meta)[:60]!r}, expected format 'contaminated-v1' with "
                         f"env_id, ref_min_score and ref_max_score; see docs/datasets.md")
    return data, meta


def make_env(env_id):
    import gymnasium as gym
    if env_id.startswith("AdroitHand"):
        try:
            import gymnasium_robotics  # noqa: F401  (registers the Adroit envs)
        except ImportError:
            raise UsageError(f"{env_id} needs gymnasium-robotics: pip install -r requirements-extra.txt")
    try:
        return gym.make(env_id)
    except Exception as e:
        raise UsageError(f"cannot make env '{env_id}' ({type(e).__name__}: {e}); pass a gymnasium id "
                         f"such as Walker2d-v5 with --env-id")


def eval_env(args, data, meta):
    """The evaluation env, its max_action and the reference scores of the env actually evaluated
    (the dataset's metadata in the dataset's env, D4RL's table in another), with their source."""
    env_id = args.env_id or meta["env_id"]
    if env_id != meta["env_id"] and not args.allow_env_mismatch:
        raise UsageError(f"the dataset was recorded in {meta['env_id']} but --env-id is {env_id}; drop --env-id "
                         f"to evaluate in the dataset's env, or add --allow-env-mismatch")
    env = make_env(env_id)
    for name, space in (("observations", env.observation_space), ("actions", env.action_space)):
        if space.shape != data[name].shape[1:]:
            raise UsageError(f"dataset {name} have dim {data[name].shape[1]} but {env_id} has {space.shape}; "
                             f"pass the matching --env-id")
    high = env.action_space.high
    if not (np.allclose(env.action_space.low, -high) and np.allclose(high, high[0])):
        raise UsageError(f"{env_id}'s action box is not [-h, h] with one h for every dimension, "
                         f"which this script assumes (max_action * tanh); rescale the env's actions")
    if np.abs(data["actions"]).max() > high.max() + 1e-4:
        raise UsageError(f"dataset actions reach {np.abs(data['actions']).max():.3f}, outside the action "
                         f"bound {high.max()} of {env_id}; clip them with np.clip")
    if env_id == meta["env_id"]:
        return env, env_id, float(high[0]), (float(meta["ref_min_score"]), float(meta["ref_max_score"])), \
            "the dataset's metadata"
    ref = D4RL_REF_SCORES.get(task_of(env_id), (math.nan, math.nan))
    return env, env_id, float(high[0]), ref, (f"D4RL's table for {env_id}" if task_of(env_id) in D4RL_REF_SCORES
                                              else f"nowhere (none known for {env_id}): they are nan")
# ---- end shared -------------------------------------------------------------------------------


# ---- shared: the run folder, checkpoints and the policy file ----------------------------------
LOCK_FILE = "run.lock"  # in each run folder: the pid of the process writing it (lock_run)
HELD_LOCKS = {}  # path -> open file of each run.lock this process holds (the flock lasts while it is open)


def open_run(args, script):
    """Resolve the flags (--resume: the saved ones), read the dataset, make the env, and create or
    reopen the run folder with its config.json. Returns what main() needs as a namespace. Nothing is
    written before every check has passed, nor in a folder a live process holds (lock_run; for
    --resume in load_checkpoint, after its checks of the run's files)."""
    longer = False
    if args.resume:
        config_path = os.path.join(args.resume, "config.json")
        if not os.path.isfile(config_path):
            raise UsageError(f"'{args.resume}' is not a run folder (no config.json); pass the folder "
                             f"printed by the run you want to continue")
        saved = read_config(config_path)
        longer = args.total_updates not in (None, saved["total_updates"])
        if longer:  # continue to another length; load_checkpoint records it in config.json
            saved["total_updates"] = args.total_updates
        # A flag added after the run started takes the value that versions before it used.
        args = argparse.Namespace(**{**vars(parse_args([])), **LEGACY_DEFAULTS, **saved, "resume": args.resume,
                                     "device": args.device})
    elif args.dataset is None:
        raise UsageError("--dataset PATH is required (or --resume RUN_DIR); build one with make_contaminated.py")
    args.total_updates = 1_000_000 if args.total_updates is None else args.total_updates
    check_flags(args)
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and
                                                             torch.cuda.is_available()) else "cpu")
    data, meta = load_dataset(args.dataset)
    if args.resume:  # the same path may hold another build (docs/datasets.md: builds of tool 1.0 differ by CPU)
        then = saved.get("dataset_metadata") or {}
        if any(then[k] != meta.get(k) for k in ("counts", "average_reward") if k in then):
            raise UsageError(f"'{args.dataset}' is not the dataset this run started with (average reward "
                             f"{meta.get('average_reward')}, the run's {then.get('average_reward')}); rebuild the "
                             f"run's dataset (docs/datasets.md) or start a new run")
    resolve_preset(args, args.env_id or meta["env_id"])
    env, env_id, max_action, ref, ref_source = eval_env(args, data, meta)
    name = args.run_name or f"{meta.get('setting', 'dataset')}__{script}__{args.seed}__{int(time.time())}"
    run_dir = args.resume or os.path.join(args.runs_dir, name)
    if args.resume:
        config = saved
    else:
        make_run_dir(run_dir, script, args.overwrite)
        args.run_name, args.env_id = name, env_id
        config = dict(vars(args), algo=algo_name(args), dataset_metadata=meta)
        atomic_write(os.path.join(run_dir, "config.json"), lambda p: write_text(p, json.dumps(config, indent=2)))
    print(f"{algo_name(args)} on {meta.get('setting', args.dataset)} ({len(data['rewards'])} transitions, env "
          f"{env_id}, device {device}) -> {run_dir}; normalized scores use reference scores from {ref_source}")
    return argparse.Namespace(args=args, script=script, device=device, data=data, env=env, max_action=max_action,
                              ref=ref, dir=run_dir, config=config, ckpt_path=os.path.join(run_dir, "checkpoint.pt"),
                              longer=longer)


def read_config(path):
    """A run folder's config.json for --resume, checked: a JSON object with the keys every run writes,
    holding each flag as the parser gives it. A damaged file is refused, never used or rewritten."""
    try:
        with open(path) as f:
            saved = json.load(f)
        if not isinstance(saved, dict):
            raise ValueError(f"it holds a JSON {type(saved).__name__}, not an object")
        missing = [k for k in ("dataset", "total_updates", "run_name", "env_id", "algo") if k not in saved]
        if missing or not isinstance(saved.get("dataset_metadata", {}), dict):
            raise ValueError(f"no {', '.join(missing)}" if missing else "dataset_metadata is not an object")
        defaults, argv = vars(parse_args([])), []
        for key, value in saved.items():  # each flag that is not at its default, as a command line gives it
            if key in defaults and not (value == defaults[key] and type(value) is type(defaults[key])):
                flag = "--" + key.replace("_", "-")
                if isinstance(value, bool):
                    argv.append(flag if value else "--no-" + flag[2:])
                else:
                    argv.append(f"{flag}={'' if value is None else value}")
        parsed = vars(parse_args(argv))
        wrong = [k for k in saved if k in defaults and parsed[k] != saved[k]]
        if wrong:
            raise ValueError(f"{', '.join(wrong)} hold no flag values")
    except (OSError, ValueError, UsageError) as e:  # JSON and encoding errors are ValueErrors
        raise UsageError(f"'{path}' is damaged ({str(e).removesuffix('; see --help')}); repair it by hand "
                         f"(docs/formats.md) or start the run again under another --run-name")
    return saved


def lock_run(run_dir):
    """Hold run_dir/run.lock until the run ends (unlock_run): an exclusive flock, which the system also
    frees when the process ends, however it ends; the file holds the pid. A folder another live
    process holds is refused. (No flock on Windows: there folders are not guarded.)"""
    try:
        import fcntl
    except ImportError:
        return
    path = os.path.realpath(os.path.join(run_dir, LOCK_FILE))
    try:
        f = open(path, "a+")
    except OSError as e:
        raise UsageError(f"cannot write in the run folder '{run_dir}' ({e.strerror or e}); pass a --runs-dir "
                         f"(or --resume a copy of the folder) you can write to")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip() or "?"
        f.close()
        if pid == str(os.getpid()):  # this process holds it already (main() called again, or the other trainer's)
            return
        raise UsageError(f"run folder '{run_dir}' is being written by process {pid}, which is still running; "
                         f"leave it to finish or stop it (kill -INT {pid}), or pick another --run-name")
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    HELD_LOCKS[path] = f


def unlock_run(run_dir):
    """The run has ended: give its folder's lock back (a process that ends gives it back anyway)."""
    f = HELD_LOCKS.pop(os.path.realpath(os.path.join(run_dir, LOCK_FILE)), None)
    if f:
        f.close()


def make_run_dir(run_dir, script, overwrite):
    """Create the run folder and lock it; an existing one only with --overwrite (emptied, lock kept), and
    never a folder that is no run folder or that a live process holds."""
    exists = os.path.exists(run_dir)
    if exists and not os.path.isfile(os.path.join(run_dir, "config.json")):
        raise UsageError(f"'{run_dir}' exists and is not a run folder (no config.json), so it is left alone; "
                         f"pick another --run-name")
    try:
        os.makedirs(run_dir, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create the run folder '{run_dir}' ({e.strerror or e}); pass a --runs-dir "
                         f"you can write to")
    lock_run(run_dir)
    if exists and not overwrite:
        unlock_run(run_dir)
        raise UsageError(f"run folder '{run_dir}' exists; " + (
            f"continue it with: python {script}.py --resume {shlex.quote(run_dir)}"
            if os.path.isfile(os.path.join(run_dir, "checkpoint.pt"))
            else "it has no checkpoint to resume: start it again in place with --overwrite")
            + ", or pick another --run-name")
    for entry in os.listdir(run_dir) if exists else []:  # --overwrite: all but the lock this process holds
        path = os.path.join(run_dir, entry)
        if entry == LOCK_FILE:
            continue
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path)
        else:
            os.remove(path)


def load_checkpoint(run, nets, opts, tensors=None):
    """For --resume: lock the folder, load nets, optimisers, named tensors, the RNG and the logs from
    checkpoint.pt in place, check progress.csv against them, then record a new --total-updates in
    config.json. Returns the training state (step 0 and empty logs for a new run)."""
    state = {"step": 0, "rows": [], "q_history": {"step": [], "expert": [], "nonexpert": []}, "stats": {}}
    if not run.args.resume:
        return state
    lock_run(run.dir)
    try:
        read_checkpoint(run, nets, opts, tensors, state)
    except UsageError:
        unlock_run(run.dir)
        raise
    if run.longer:
        atomic_write(os.path.join(run.dir, "config.json"), lambda p: write_text(p, json.dumps(run.config, indent=2)))
    print(f"resumed {run.dir} at update {state['step']}")
    return state


def read_checkpoint(run, nets, opts, tensors, state):
    """load_checkpoint's reading and checks: a damaged checkpoint.pt or progress.csv is refused."""
    again = f"start it again in place: its first command (flags in {run.dir}/config.json) with --overwrite"
    if not os.path.isfile(run.ckpt_path):
        raise UsageError(f"'{run.dir}' has no checkpoint.pt (it stopped before its first save); {again}")
    try:
        ckpt = torch.load(run.ckpt_path, weights_only=True, map_location=run.device)
        for key, module in [*nets.items(), *(("opt_" + k, o) for k, o in opts.items())]:
            module.load_state_dict(ckpt[key])
        with torch.no_grad():
            for key, tensor in (tensors or {}).items():
                tensor.copy_(ckpt[key])
        torch.set_rng_state(ckpt["rng_cpu"].cpu())  # map_location moved it
        if run.device.type == "cuda" and "rng_cuda" in ckpt:
            torch.cuda.set_rng_state(ckpt["rng_cuda"].cpu())
        state.update(step=int(ckpt["step"]), stats=dict(ckpt["stats"]), rows=json.loads(ckpt["rows"]),
                     q_history=json.loads(ckpt["q_history"]))
    except Exception as e:
        raise UsageError(f"cannot load '{run.ckpt_path}' ({type(e).__name__}: {e}); it is damaged or from "
                         f"another version: {again}")
    if state["step"] > run.args.total_updates:
        raise UsageError(f"'{run.ckpt_path}' is at update {state['step']}, past --total-updates "
                         f"{run.args.total_updates}; pass --total-updates {state['step']} or more")
    check_progress(os.path.join(run.dir, "progress.csv"), state["rows"], state["step"])


def check_progress(path, rows, step):
    """--resume: progress.csv must be the file this run wrote: the checkpoint's rows, then at most rows
    past its update (evaluations after the checkpoint, made again). Missing, it is rebuilt."""
    if not os.path.exists(path):
        return
    head = csv_text(rows)
    try:
        with open(path, newline="") as f:
            text = f.read()
        later = list(csv.reader(io.StringIO(text[len(head):]))) if text.startswith(head) else None
        ok = later is not None and all(len(r) == len(CSV_FIELDS) and int(r[0]) > step for r in later)
    except (OSError, ValueError, csv.Error):
        ok = False
    if not ok:
        raise UsageError(f"'{path}' is not the progress.csv of this run's checkpoint at update {step} (damaged, "
                         f"edited or another run's); move it away and resume again: its rows up to update {step} "
                         f"are rebuilt from the checkpoint")


def save_checkpoint(run, step, nets, opts, state, tensors=None):
    ckpt = {"step": step, "rows": json.dumps(state["rows"]), "q_history": json.dumps(state["q_history"]),
            "stats": state["stats"], "rng_cpu": torch.get_rng_state(),
            **{key: t.detach().clone() for key, t in (tensors or {}).items()},
            **{key: m.state_dict() for key, m in nets.items()},
            **{"opt_" + key: o.state_dict() for key, o in opts.items()}}
    if run.device.type == "cuda":
        ckpt["rng_cuda"] = torch.cuda.get_rng_state()
    atomic_write(run.ckpt_path, lambda p: torch.save(ckpt, p))


def save_policy(run, actor, obs_mean, obs_std, state):
    """policy.pt (docs/formats.md): everything needed to act, loadable with weights_only=True; and
    q_values.npz, the held-out Q values of every evaluation (Fig. 6)."""
    policy = {"format": "policy-v1", "algo": run.config["algo"], "env_id": run.args.env_id,
              "obs_dim": actor.net[0].in_features, "act_dim": actor.net[-1].out_features // POLICY_HEADS,
              "max_action": float(actor.max_action), "hidden": [256, 256], "output": POLICY_OUTPUT,
              "obs_mean": obs_mean.cpu().clone(), "obs_std": obs_std.cpu().clone(),
              "actor": {k: v.cpu().clone() for k, v in actor.net.state_dict().items()},
              "config": json.dumps(run.config)}
    atomic_write(os.path.join(run.dir, "policy.pt"), lambda p: torch.save(policy, p))
    q = {f"q_{k}": np.array(state["q_history"][k], dtype=np.float32) for k in ("expert", "nonexpert")}
    atomic_write(os.path.join(run.dir, "q_values.npz"),
                 lambda p: save_npz(p, step=np.array(state["q_history"]["step"]), **q))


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
# ---- end shared -------------------------------------------------------------------------------


# ---- shared: metrics, logging and signals -----------------------------------------------------
def accumulate(stats, metrics):
    """Add one update's metrics to the running sums in `stats` (maximum for *_max), on the device."""
    for key, value in metrics.items():
        value = value.detach()
        if key not in stats:
            stats[key] = value.clone()
        else:
            stats[key] = torch.maximum(stats[key], value) if key.endswith("_max") else stats[key] + value
        stats["n/" + key] = stats.get("n/" + key, 0) + 1


class Logger:
    """progress.csv (CSV_FIELDS), optional TensorBoard and wandb, and the stdout line (docs/formats.md)."""

    def __init__(self, run, start):
        self.run, self.writer, self.t_last, self.it_last = run, None, time.time(), start
        if run.args.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.writer = SummaryWriter(run.dir)
            except ImportError:
                print("warning: --tensorboard needs `pip install tensorboard`; logging to CSV only", file=sys.stderr)
        if run.args.track:
            import wandb
            wandb.init(project=run.args.wandb_project, name=run.config["run_name"], config=run.config, resume="allow")

    def evaluation(self, state, it, returns, diag, qs):
        """Append one row: the evaluation, the means of the update metrics since the last row, diag/."""
        ref_min, ref_max = self.run.ref
        stats, ret = state["stats"], float(np.mean(returns))
        row = {"step": it, "eval/return": ret, "eval/return_std": float(np.std(returns)),
               "eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min), **diag,
               **{k: float(v) / (1 if k.endswith("_max") else stats["n/" + k])
                  for k, v in stats.items() if not k.startswith("n/")},
               "eval/episode_returns": " ".join(f"{r:.1f}" for r in returns)}  # episode i: env seed seed+100+i
        stats.clear()
        state["rows"].append(row)
        atomic_write(os.path.join(self.run.dir, "progress.csv"), lambda p: write_csv(p, state["rows"]))
        state["q_history"]["step"].append(it)
        for k in ("expert", "nonexpert"):
            state["q_history"][k].append(qs.get(k, np.zeros(0, np.float32)).tolist())
        now = time.time()
        self.sps, self.t_last, self.it_last = (it - self.it_last) / max(now - self.t_last, 1e-9), now, it
        numbers = {**{k: v for k, v in row.items() if not isinstance(v, str)}, "charts/SPS": self.sps}
        if self.writer:
            for k, v in numbers.items():
                self.writer.add_scalar(k, v, it)
        if self.run.args.track:
            import wandb
            wandb.log(numbers, step=it)
        return row

    def close(self):
        if self.writer:
            self.writer.close()
        unlock_run(self.run.dir)
        print(f"done: {self.run.dir}/policy.pt, progress.csv")


def csv_text(rows):
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def write_csv(path, rows):
    with open(path, "w", newline="") as f:
        f.write(csv_text(rows))


class StopOnSignal:
    """Within `with StopOnSignal() as stop:`, Ctrl-C (SIGINT) or SIGTERM set stop.requested: the loop
    finishes the current update, saves a checkpoint and exits 130. A second signal stops at once
    (the last checkpoint stays). Handlers are installed in the main thread only."""

    def __enter__(self):
        self.requested, self.saved = False, {}
        if threading.current_thread() is threading.main_thread():
            self.saved = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"{signal.Signals(signum).name}: finishing the current update, then saving a checkpoint "
              f"(again to stop at once)", file=sys.stderr, flush=True)

    def exit(self, run, it):
        unlock_run(run.dir)
        print(f"interrupted at update {it}; checkpoint saved; continue with: python {run.script}.py --resume "
              f"{shlex.quote(run.dir)}", flush=True)
        return 130


def cli():
    try:
        sys.exit(main())
    except UsageError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # one line, even around a library's message
        sys.exit(2)
    except KeyboardInterrupt:
        print("stopped at once; the run folder keeps its last checkpoint (continue with --resume)", file=sys.stderr)
        sys.exit(130)
    except BrokenPipeError:  # stdout was closed (piped into head, say): the run's files are written already
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)
# ---- end shared -------------------------------------------------------------------------------


if __name__ == "__main__":
    cli()
