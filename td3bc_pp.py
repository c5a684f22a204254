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
import json
import math
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from importlib.metadata import version
from pathlib import Path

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
    g = p.add_argument_group("TD3+BC (Fujimoto & Gu 2021)")
    g.add_argument("--total-updates", type=int, default=None,
                   help="default 1,000,000 (paper); with --resume: continue the run up to N updates")
    g.add_argument("--batch-size", type=int, default=256, help="transitions per update (minibatch)")
    g.add_argument("--discount", type=float, default=0.99, help="discount gamma of the TD target")
    g.add_argument("--tau", type=float, default=0.005, help="soft target update rate")
    g.add_argument("--lr-actor", type=float, default=3e-4, help="Adam learning rate of the actor")
    g.add_argument("--lr-critic", type=float, default=3e-4, help="Adam learning rate of the critics")
    g.add_argument("--policy-noise", type=float, default=0.2, help="target smoothing noise, x max_action")
    g.add_argument("--noise-clip", type=float, default=0.5, help="x max_action")
    g.add_argument("--policy-freq", type=int, default=2, help="actor and target update every N critic steps")
    g.add_argument("--alpha", type=float, default=None,
                   help="Eq. 4 alpha; 0 = entire BC; unset: 2.5, or Table 7 with --preset paper")
    g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=True,
                   help="standardise states by the dataset's mean and std (TD3+BC)")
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
    g = p.add_argument_group("data and run")
    g.add_argument("--dataset", type=str, default=None, help="contaminated-v1 .npz (make_contaminated.py); none: "
                   "data/hopper-ER5-50k.npz, docs/lab.md's, built once from the bundled experts")
    g.add_argument("--run-name", type=str, default=None, help="default: <setting>__td3bc_pp__<seed>__<time>")
    g.add_argument("--runs-dir", type=str, default="runs", help="where run folders are created")
    g.add_argument("--resume", type=str, default=None, help="RUN_DIR: continue it with the flags in its checkpoint")
    g.add_argument("--overwrite", action="store_true", help="start an existing --run-name again from scratch")
    g.add_argument("--seed", type=int, default=0,
                   help="seeds torch (networks, minibatches), the held-out split and the evaluation episodes")
    g.add_argument("--device", type=str, default="auto", choices=["auto", "cpu", "cuda"],
                   help="auto: cuda if available")
    g.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    g.add_argument("--top-percent", type=float, default=None,
                   help="train on the X %% of transitions with the highest reward (%%BC, %%TD3+BC)")
    g.add_argument("--diag-size", type=int, default=1000,
                   help="held-out expert and non-expert transitions each, for the diag/ metrics")
    g = p.add_argument_group("evaluation and logging")
    g.add_argument("--eval-every", type=int, default=5000, help="evaluate every N updates")
    g.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    g.add_argument("--save-every", type=int, default=50_000, help="checkpoint every N updates (0: never)")
    return p.parse_args(argv)


def check_flags(args):
    positive = ["total_updates", "batch_size", "policy_freq", "gp_every", "gp_repeats", "eval_every", "threads",
                "eval_episodes"]
    non_negative = ["alpha", "gp_lambda", "gp_k", "policy_noise", "noise_clip", "lr_actor", "lr_critic",
                    "save_every", "diag_size"]
    check_numbers(args, positive, non_negative)
    if args.top_percent is not None and not 0 < args.top_percent <= 100:
        raise UsageError(f"--top-percent must be in (0, 100], got {args.top_percent}")


def resolve_preset(args, env_id):
    """--preset paper fills alpha and lambda_GP from Table 7 unless given explicitly."""
    alpha, gp_lambda = 2.5, 1.0
    task = env_id.split("-")[0].lower().removeprefix("adroithand")  # 'Walker2d-v5': walker2d; 'AdroitHandDoor-v1': door
    if args.preset == "paper":
        if task not in PAPER_PRESETS:
            raise UsageError(f"--preset paper has no values for task '{task}' ({env_id}); "
                             f"known: {', '.join(PAPER_PRESETS)}; set --alpha and --gp-lambda instead")
        alpha, gp_lambda = PAPER_PRESETS[task]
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


# policy.pt: act_dim outputs; action = max_action * tanh(output)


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
CSV_FIELDS = ["step", "eval/return", "eval/return_std", "eval/normalized_score",
              "losses/critic", "losses/actor", "losses/gp", "losses/bc", "values/q_mean",
              "gp/grad_norm_mean", "gp/grad_norm_max", "cr/weight_mean",
              "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
              "diag/q_expert_mean", "diag/q_nonexpert_mean",
              "diag/grad_norm_policy_expert", "diag/grad_norm_policy_nonexpert", "eval/episode_returns"]
POLICY_OUTPUT, POLICY_HEADS = "tanh", 1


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
    saved = {**nets, **{"opt_" + k: o for k, o in opts.items()}}  # what a checkpoint holds, with the RNG and logs
    state = load_checkpoint(run, saved)  # step 0 and empty logs for a new run
    with StopOnSignal() as stop:
        for it in range(state["step"] + 1, args.total_updates + 1):
            idx = torch.randint(0, n, (args.batch_size,), device=device)
            metrics = update(it, (S[idx], A[idx], R[idx], S2[idx], ND[idx]), nets, opts, args, max_action)
            accumulate(state["stats"], metrics)
            if it % args.eval_every == 0 or it == args.total_updates:
                returns = evaluate(actor, run.env, args.eval_episodes, args.seed + 100, obs_mean, obs_std, device)
                diag, qs = diagnostics(actor, critic, held)
                row = log_evaluation(run, state, it, returns, diag, qs)  # progress.csv; columns: docs/formats.md
                print(f"update {it:>8}  return {row['eval/return']:9.1f}  normalized {row['eval/normalized_score']:6.1f}"
                      f"  critic {row['losses/critic']:8.3f}  |grad_a Q1(pi)| {diag['diag/grad_norm_policy_nonexpert']:7.3f}"
                      f"  gp {row.get('losses/gp', 0.0):.4f}  SPS {run.sps:.0f}", flush=True)
            if stop.requested or (args.save_every and (it % args.save_every == 0 or it == args.total_updates)):
                save_checkpoint(run, it, saved, state)  # at the end too, so a run can be extended
            if stop.requested:
                return stop.exit(run, it)
    save_policy(run, actor, obs_mean, obs_std, state)  # and release the run folder
    return 0


# ==============================================================================================
# Infrastructure a reader can skip: the dataset file and its checks, the env, the run folder, checkpoints,
# logging and signals. The method above calls ArgumentParser, UsageError, check_numbers, open_run,
# load_checkpoint, save_checkpoint, log_evaluation, accumulate, save_policy and StopOnSignal; `python
# td3bc_pp.py` starts at cli(), the last function. Sections 2-4 alone need only torch.
# ==============================================================================================
# ---- shared: checks, the dataset, the run folder, checkpoints, logging, signals ---------------
class UsageError(Exception):
    """A problem the user can fix: cli() prints it as one line and exits with code 2."""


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


LOCK_FILE = "run.lock"  # in each run folder, under an flock while a process writes the folder; holds its pid
DEFAULT_DATASET = ("hopper", "ER5", 50_000)  # with no --dataset: docs/lab.md Part 1's, built once under data/
DATASET_KEYS = {"observations": (np.float32, 2), "actions": (np.float32, 2), "rewards": (np.float32, 1),
                "next_observations": (np.float32, 2), "terminals": (np.bool_, 1), "timeouts": (np.bool_, 1),
                "is_expert": (np.bool_, 1)}  # (dtype, dims), N rows each: docs/datasets.md


def default_dataset():
    """No --dataset: data/hopper-ER5-50k.npz, built once by make_contaminated.py (beside this file), then reused."""
    (task, setting, size), tool = DEFAULT_DATASET, os.path.join(os.path.dirname(__file__), "make_contaminated.py")
    path = f"data/{task}-{setting}-{size // 1000}k.npz"
    built = os.path.isfile(path)
    if not built and not os.path.isfile(tool):
        raise UsageError("pass --dataset PATH (a contaminated-v1 .npz, docs/datasets.md): without it this script "
                         "builds one with make_contaminated.py, which is not beside it")
    print(f"no --dataset: using {path}, built before" if built else f"no --dataset: building {path} ({task} {setting}, "
          f"{size} transitions from the bundled experts) once; later runs reuse it", flush=True)
    cmd = [sys.executable, tool, "--paper", task, setting, "--local", "--size", str(size), "--out", path]
    if not built and (build := subprocess.run(cmd, capture_output=True, text=True)).returncode != 0:
        raise UsageError(f"building {path} failed ({(build.stderr.strip() or '?').splitlines()[-1]})")
    return path


def load_dataset(path):
    """A contaminated-v1 .npz (docs/datasets.md) as (arrays, metadata). make_contaminated.py writes valid files;
    any other file (or none) ends in one line saying what is wrong with it."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        meta, n = json.loads(str(data.pop("metadata")[()])), len(data["observations"])
        if not (isinstance(meta, dict) and meta.get("format") == "contaminated-v1" and n > 0 and
                {"env_id", "ref_min_score", "ref_max_score"} <= set(meta)):
            raise ValueError(f"{n} rows, metadata {str(meta)[:60]!r}")
        for key, (dtype, ndim) in DATASET_KEYS.items():
            arr, finite = data[key], np.isfinite(data[key]).all()
            if arr.dtype != dtype or arr.ndim != ndim or len(arr) != n or not finite:
                raise ValueError(f"'{key}' is {arr.dtype} of shape {arr.shape}{'' if finite else ' with NaN or inf'}; "
                                 f"expected finite {np.dtype(dtype)}, {ndim} dims, {n} rows")
    except Exception as e:  # a missing file or key, not a zip, no JSON, wrong arrays: not a dataset of this format
        raise UsageError(f"cannot read '{path}' as a contaminated-v1 dataset with transitions, env_id and reference "
                         f"scores ({type(e).__name__}: {e}); build one with make_contaminated.py (docs/datasets.md)")
    return data, meta


def make_env(data, meta):
    """The dataset's env (its metadata's env_id) and its action bound h, checked against the data."""
    import gymnasium as gym
    try:
        if meta["env_id"].startswith("AdroitHand"):
            import gymnasium_robotics  # noqa: F401  (registers the Adroit envs; requirements-extra.txt)
        env = gym.make(meta["env_id"])
    except Exception as e:
        raise UsageError(f"cannot make the dataset's env '{meta['env_id']}' ({type(e).__name__}: {e}); install the "
                         f"package that registers it (requirements-extra.txt for Adroit)")
    space, high, reach = env.action_space, env.action_space.high, np.abs(data["actions"]).max()
    dims = [data[k].shape[1:] for k in ("observations", "next_observations", "actions")]
    if dims != [env.observation_space.shape] * 2 + [space.shape] or not np.allclose([-space.low, high], high[0]):
        raise UsageError(f"the dataset's observation, next-observation and action dims {dims} do not fit "
                         f"{meta['env_id']}'s {env.observation_space} and {space} (this script needs one box [-h, h])")
    if reach > high[0] + 1e-4:
        raise UsageError(f"dataset actions reach {reach:.3f}, outside the action bound {high[0]} of {meta['env_id']}; "
                         f"clip them with np.clip")
    return env, float(high[0])


def machine(device):
    """What a run repeats exactly only on: the CPU (GPU) model and the versions of Python and the libraries.
    On Linux the CPU's model name and whether it has AVX-512 (one model name covers CPUs with and without)."""
    cpu, lines = platform.processor() or platform.machine(), []
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            lines = f.read().splitlines()
    cpu = next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), cpu)
    flags = next((line.split(":", 1)[1].split() for line in lines if line.startswith("flags")), None)
    return {"cpu": cpu, "cpu_avx512": None if flags is None else "avx512f" in flags,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "python": platform.python_version(), **{k: version(k) for k in ("torch", "numpy", "gymnasium", "mujoco")}}


def open_run(args, script):
    """Resolve the flags (--resume: the run's own, from its checkpoint), read the dataset, make the env and create
    or reopen the run folder, locked; a new run's config.json records the flags, the algorithm, the env, the
    dataset's metadata and the machine. Nothing is written before every check has passed."""
    device = torch.device("cuda" if args.device == "cuda" or (args.device == "auto" and
                                                             torch.cuda.is_available()) else "cpu")
    run, given = argparse.Namespace(script=script, device=device, dir=args.resume, ckpt=None), args
    if args.resume:
        claim_run_dir(run, new=False)
        path, again = os.path.join(run.dir, "checkpoint.pt"), "start it again in place with its first command and --overwrite"
        if not os.path.isfile(path):
            raise UsageError(f"'{run.dir}' has no checkpoint.pt (it stopped before its first save); {again}")
        try:
            run.ckpt = torch.load(path, weights_only=True, map_location=device)
            run.ckpt.update(step=int(run.ckpt["step"]), rng_cpu=run.ckpt["rng_cpu"].cpu())  # map_location moved it
            args = argparse.Namespace(**{k: run.ckpt["config"][k] for k in vars(given)})
        except Exception as e:
            raise UsageError(f"cannot load '{path}' ({type(e).__name__}: {e}); it is damaged or from another version: "
                             f"{again}")
        args.resume, args.device = run.dir, given.device
        args.total_updates = args.total_updates if given.total_updates is None else given.total_updates  # extends
        if run.ckpt["step"] > args.total_updates:
            raise UsageError(f"'{path}' is at update {run.ckpt['step']}, past --total-updates {args.total_updates}; "
                             f"pass --total-updates {run.ckpt['step']} or more")
    args.total_updates = 1_000_000 if args.total_updates is None else args.total_updates
    check_flags(args)
    torch.set_num_threads(args.threads)
    args.dataset = args.dataset or default_dataset()
    run.data, meta = load_dataset(args.dataset)
    then = run.ckpt["config"]["dataset_metadata"] if run.ckpt else meta
    if any(then.get(k) != meta.get(k) for k in ("counts", "average_reward")):
        raise UsageError(f"'{args.dataset}' is not the dataset this run started with (average reward "
                         f"{meta.get('average_reward')}, the run's {then.get('average_reward')}); rebuild the run's "
                         f"dataset (docs/datasets.md) or start a new run")
    resolve_preset(args, meta["env_id"])
    run.env, run.max_action = make_env(run.data, meta)
    run.ref = (meta["ref_min_score"], meta["ref_max_score"])  # D4RL's, from make_contaminated.py
    if not run.ckpt:
        args.run_name = args.run_name or f"{meta.get('setting', 'dataset')}__{script}__{args.seed}__{int(time.time())}"
        run.dir = os.path.join(args.runs_dir, args.run_name)
        claim_run_dir(run, new=True, overwrite=args.overwrite)
    run.args, run.config = args, {**(run.ckpt["config"] if run.ckpt else {"algo": algo_name(args), "env_id": meta[
        "env_id"], "dataset_metadata": meta, "machine": machine(device)}), **vars(args)}
    if not run.ckpt:  # a resumed run's is written again once its checkpoint has loaded
        write_config(run)
    print(f"{algo_name(args)} on {meta.get('setting', args.dataset)} ({len(run.data['rewards'])} transitions, env "
          f"{meta['env_id']}, device {device}) -> {run.dir}")
    return run


def claim_run_dir(run, new, overwrite=False):
    """Create (new) or reopen the run folder and hold an exclusive flock on its run.lock, which the system frees
    when the process ends, however it ends. Refused: a folder that is no run folder (no config.json), one that
    another live process holds, and an existing run folder for a new run unless --overwrite (which empties it)."""
    exists = os.path.exists(run.dir)
    if (exists or not new) and not os.path.isfile(os.path.join(run.dir, "config.json")):
        raise UsageError(f"'{run.dir}' {'exists and ' if exists else ''}is not a run folder (no config.json), so "
                         f"it is left alone; " + ("pick another --run-name" if new else "pass the folder of a run"))
    try:
        os.makedirs(run.dir, exist_ok=True)
        run.lock = open(os.path.join(run.dir, LOCK_FILE), "a+")
        if os.name != "nt":  # no flock on Windows: folders are not guarded there
            import fcntl
            fcntl.flock(run.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        run.lock.seek(0)
        if (pid := run.lock.read().strip()) != str(os.getpid()):  # (this process: main() called again)
            raise UsageError(f"run folder '{run.dir}' is being written by process {pid}, which is still running; "
                             f"leave it to finish or stop it (kill -INT {pid}), or pick another --run-name")
    except OSError as e:
        raise UsageError(f"cannot write the run folder '{run.dir}' ({e.strerror or e}); pass a --runs-dir (or "
                         f"--resume a copy of the folder) you can write to")
    run.lock.truncate(0)
    run.lock.write(f"{os.getpid()}\n")
    run.lock.flush()
    if new and exists and not overwrite:
        raise UsageError(f"run folder '{run.dir}' exists; " + (
            f"continue it with: python {run.script}.py --resume {shlex.quote(run.dir)}"
            if os.path.isfile(os.path.join(run.dir, "checkpoint.pt"))
            else "it has no checkpoint to resume: start it again in place with --overwrite") + ", or pick another --run-name")
    for entry in set(os.listdir(run.dir)) - {LOCK_FILE} if new and exists else ():
        path = os.path.join(run.dir, entry)
        shutil.rmtree(path) if os.path.isdir(path) and not os.path.islink(path) else os.remove(path)


def load_checkpoint(run, modules):
    """The training state: step 0 and empty logs for a new run; for --resume the checkpoint's logs, its modules'
    weights (networks, optimisers, tensors) and the RNG, then config.json and progress.csv are written again."""
    if not run.ckpt:
        run.clock = (0, time.time())  # for the updates per second
        return {"step": 0, "rows": [], "q_history": {"step": [], "expert": [], "nonexpert": []}, "stats": {}}
    try:
        for key, m in modules.items():
            m.load_state_dict(run.ckpt[key]) if hasattr(m, "load_state_dict") else m.data.copy_(run.ckpt[key])
        torch.set_rng_state(run.ckpt["rng_cpu"])
        if run.device.type == "cuda" and "rng_cuda" in run.ckpt:
            torch.cuda.set_rng_state(run.ckpt["rng_cuda"].cpu())
        state = {k: run.ckpt[k] for k in ("step", "rows", "q_history", "stats")}
        atomic_write(os.path.join(run.dir, "progress.csv"), lambda p: write_csv(p, state["rows"]))
    except Exception as e:
        raise UsageError(f"cannot load '{run.dir}/checkpoint.pt' ({type(e).__name__}: {e}); it is damaged")
    write_config(run)
    print(f"resumed {run.dir} at update {state['step']}")
    run.clock = (state["step"], time.time())
    return state


def save_checkpoint(run, step, modules, state):
    ckpt = {**state, "step": step, "config": run.config, "rng_cpu": torch.get_rng_state(),
            **{k: m.state_dict() if hasattr(m, "state_dict") else m.detach().clone() for k, m in modules.items()}}
    if run.device.type == "cuda":
        ckpt["rng_cuda"] = torch.cuda.get_rng_state()
    atomic_write(os.path.join(run.dir, "checkpoint.pt"), lambda p: torch.save(ckpt, p))


def log_evaluation(run, state, it, returns, diag, qs):
    """Append one row to progress.csv (CSV_FIELDS; docs/formats.md): the evaluation, the means of the update
    metrics since the last row (maxima for *_max) and diag/; keep the held-out Q values (Fig. 6)."""
    (ref_min, ref_max), stats, ret = run.ref, state["stats"], float(np.mean(returns))
    row = {"step": it, "eval/return": ret, "eval/return_std": float(np.std(returns)),
           "eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min), **diag,
           **{k: float(v) / (1 if k.endswith("_max") else stats["n/" + k]) for k, v in stats.items() if k[:2] != "n/"},
           "eval/episode_returns": " ".join(f"{r:.1f}" for r in returns)}  # episode i: env seed seed+100+i
    stats.clear()
    state["rows"].append(row)
    atomic_write(os.path.join(run.dir, "progress.csv"), lambda p: write_csv(p, state["rows"]))
    for k, v in (("step", it), *((k, qs.get(k, np.zeros(0, np.float32)).tolist()) for k in ("expert", "nonexpert"))):
        state["q_history"][k].append(v)
    (last, then), now = run.clock, time.time()
    run.sps, run.clock = (it - last) / max(now - then, 1e-9), (it, now)
    return row


def accumulate(stats, metrics):
    """Add one update's metrics to the running sums in `stats` (maximum for *_max), on the device."""
    for key, value in metrics.items():
        old = stats.get(key)
        stats[key] = value.clone() if old is None else torch.maximum(old, value) if key.endswith("_max") else old + value
        stats["n/" + key] = stats.get("n/" + key, 0) + 1


def save_policy(run, actor, obs_mean, obs_std, state):
    """policy.pt (docs/formats.md): all it takes to act, loadable with weights_only=True; q_values.npz: the
    held-out Q values of every evaluation (Fig. 6). Then the run folder is released."""
    policy = {"format": "policy-v1", "algo": run.config["algo"], "env_id": run.config["env_id"],
              "obs_dim": actor.net[0].in_features, "act_dim": actor.net[-1].out_features // POLICY_HEADS,
              "max_action": float(actor.max_action), "hidden": [256, 256], "output": POLICY_OUTPUT,
              "obs_mean": obs_mean.cpu().clone(), "obs_std": obs_std.cpu().clone(),
              "actor": {k: v.cpu().clone() for k, v in actor.net.state_dict().items()}, "config": json.dumps(run.config)}
    atomic_write(os.path.join(run.dir, "policy.pt"), lambda p: torch.save(policy, p))
    q = {f"q_{k}": np.array(state["q_history"][k], dtype=np.float32) for k in ("expert", "nonexpert")}
    atomic_write(os.path.join(run.dir, "q_values.npz"),
                 lambda p: np.savez_compressed(p, step=np.array(state["q_history"]["step"]), **q))
    run.lock.close()
    print(f"done: {run.dir}/policy.pt, progress.csv")


def atomic_write(path, write):
    """write(tmp), tmp a temporary name in the same folder with the same extension, then rename it: never a
    half-written file."""
    tmp = "{}.{}.tmp{}".format(os.path.splitext(path)[0], os.getpid(), os.path.splitext(path)[1])
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_config(run):
    atomic_write(os.path.join(run.dir, "config.json"), lambda p: Path(p).write_text(json.dumps(run.config, indent=2)))


def write_csv(path, rows):
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


class StopOnSignal:
    """Within `with StopOnSignal() as stop:`, Ctrl-C (SIGINT) or SIGTERM sets stop.requested: the loop finishes
    the update, saves a checkpoint and exits 130; a second signal stops at once (the last checkpoint stays)."""

    def __enter__(self):  # (signals reach the main thread only)
        self.requested, main = False, threading.current_thread() is threading.main_thread()
        self.saved = {s: signal.signal(s, self.handle) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.saved.items():
            signal.signal(sig, handler)

    def handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"{signal.Signals(signum).name}: finishing the current update, then saving a checkpoint "
              f"(again to stop at once)", file=sys.stderr, flush=True)

    def exit(self, run, it):
        run.lock.close()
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
        print("stopped at once; the run folder keeps the checkpoint it last saved, if any (continue with --resume; "
              "with none, start it again with --overwrite)", file=sys.stderr)
        sys.exit(130)
# ---- end shared -------------------------------------------------------------------------------


if __name__ == "__main__":
    cli()
