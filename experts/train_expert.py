"""Online TD3 (Fujimoto et al. 2018) for the project's bundled behaviour policies.

A CleanRL-style single file. It trains a deterministic actor on a gymnasium MuJoCo v5 env and writes
snapshots in the project's documented `policy.pt` format (see README, "The policy.pt format"), so that
`make_contaminated.py --expert policy:PATH` can roll them out. The "expert" policy is the best
evaluated snapshot; a "medium" policy (D4RL: about one third of the expert's return) is an earlier
snapshot of the same run, picked with `--pick-medium` once training is done.

Why TD3 and not SAC: TD3 is the backbone of TD3+BC, costs fewer operations per update than SAC on
2 CPU cores, and reaches expert level on the three MuJoCo tasks within 1M steps (Fujimoto et al. 2018).

    python experts/train_expert.py --env-id Walker2d-v5 --total-steps 1000000 --seed 1
    python experts/train_expert.py --pick-medium runs/expert-Walker2d-v5-s1 --out experts/walker2d_medium.pt

An interrupted run continues from its last checkpoint with `--resume RUN_DIR` (the replay buffer is
part of the checkpoint, so nothing is lost but the steps since the last save).
"""
import argparse
import copy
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

# D4RL reference returns (random, expert) used for the normalised score of the MuJoCo tasks.
REF_SCORES = {"hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3),
              "halfcheetah": (-280.178953, 12135.0)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", type=str, default="Walker2d-v5")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-steps", type=int, default=1_000_000)
    p.add_argument("--start-steps", type=int, default=25_000, help="uniform random actions first")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=0.005)
    p.add_argument("--expl-noise", type=float, default=0.1)
    p.add_argument("--policy-noise", type=float, default=0.2)
    p.add_argument("--noise-clip", type=float, default=0.5)
    p.add_argument("--policy-freq", type=int, default=2)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--snapshot-every", type=int, default=10_000, help="keep a policy file this often")
    p.add_argument("--save-every", type=int, default=50_000, help="full checkpoint (with buffer)")
    p.add_argument("--run-dir", type=str, default=None)
    p.add_argument("--resume", type=str, default=None, help="RUN_DIR of an interrupted run")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--refill-steps", type=int, default=25_000,
                   help="on --resume without buffer.npz: policy steps collected before updates restart")
    p.add_argument("--pick-medium", type=str, default=None,
                   help="RUN_DIR: copy the snapshot closest to 1/3 of the best return to --out")
    p.add_argument("--pick-expert", type=str, default=None,
                   help="RUN_DIR: copy the best-evaluated snapshot to --out")
    p.add_argument("--out", type=str, default=None)
    p.add_argument("--step", type=int, default=None,
                   help="with --pick-expert: take the snapshot of this step instead of the best-evaluated one "
                        "(e.g. one that keeps its return under rollout noise, experts/README.md)")
    p.add_argument("--medium-fraction", type=float, default=1 / 3)
    p.add_argument("--reference-return", type=float, default=None,
                   help="with --pick-medium: the expert's return the fraction is of (default: the run's best "
                        "evaluation), for a medium taken from a shorter run than the expert's")
    p.add_argument("--rollout-noise", type=float, default=None,
                   help="with --pick-*: store it in the file as make_contaminated.py's default --policy-noise "
                        "for this policy (else that default is 0.1)")
    return p.parse_args(argv)


def mlp(inp, out, hidden=(256, 256)):
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, s, a):
        sa = torch.cat([s, a], -1)
        return self.q1(sa), self.q2(sa)


def policy_file(actor, env_id, obs_dim, act_dim, max_action, extra):
    """The project's policy.pt dict (README): plain tensors, strings and numbers only."""
    return {"format": "policy-v1", "algo": "TD3", "env_id": env_id, "obs_dim": obs_dim,
            "act_dim": act_dim, "max_action": float(max_action), "hidden": [256, 256],
            "output": "tanh", "obs_mean": torch.zeros(obs_dim), "obs_std": torch.ones(obs_dim),
            "actor": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
            **extra}


def atomic_save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def evaluate(actor, env_id, episodes, seed, max_action):
    import gymnasium as gym
    env = gym.make(env_id)
    returns = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad():
                a = max_action * torch.tanh(actor(torch.as_tensor(obs, dtype=torch.float32)))
            obs, r, term, trunc, _ = env.step(a.numpy())
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def normalized(env_id, ret):
    lo, hi = REF_SCORES[env_id.split("-")[0].lower()]
    return 100.0 * (ret - lo) / (hi - lo)


def pick(run_dir, out, medium_fraction=None, rollout_noise=None, reference_return=None, step=None):
    rows = list(csv.DictReader(open(os.path.join(run_dir, "progress.csv"))))
    rows = [r for r in rows if os.path.exists(os.path.join(run_dir, "snapshots", f"policy_{int(r['step'])}.pt"))]
    best = max(rows, key=lambda r: float(r["return_mean"]))
    if step is not None:
        chosen = next((r for r in rows if int(r["step"]) == step), None)
        if chosen is None:
            sys.exit(f"error: {run_dir} has no evaluated snapshot at step {step}; "
                     f"steps with one: {', '.join(r['step'] for r in rows)}")
    elif medium_fraction is None:
        chosen = best
    else:
        target = medium_fraction * (float(best["return_mean"]) if reference_return is None else reference_return)
        chosen = min(rows, key=lambda r: abs(float(r["return_mean"]) - target))
    src = os.path.join(run_dir, "snapshots", f"policy_{int(chosen['step'])}.pt")
    obj = torch.load(src, weights_only=True)
    obj["role"] = "expert" if medium_fraction is None else "medium"
    if rollout_noise is not None:  # make_contaminated.py's default --policy-noise for this file
        obj["rollout_noise"] = float(rollout_noise)
    atomic_save(obj, out)
    print(f"{out}: step {chosen['step']} return {float(chosen['return_mean']):.1f} "
          f"± {float(chosen['return_std']):.1f} normalized {float(chosen['normalized']):.1f}")


def main(argv=None):
    args = parse_args(argv)
    if args.pick_medium or args.pick_expert:
        if not args.out:
            sys.exit("error: --pick-medium/--pick-expert need --out PATH")
        if args.rollout_noise is not None and not args.rollout_noise >= 0:
            sys.exit(f"error: --rollout-noise must be >= 0 (a std), got {args.rollout_noise}")
        if args.reference_return is not None and not args.pick_medium:
            sys.exit("error: --reference-return is for --pick-medium; drop it with --pick-expert")
        if args.step is not None and not args.pick_expert:
            sys.exit("error: --step is for --pick-expert; drop it with --pick-medium")
        pick(args.pick_medium or args.pick_expert, args.out, args.medium_fraction if args.pick_medium else None,
             args.rollout_noise, args.reference_return, args.step)
        return
    import gymnasium as gym
    torch.set_num_threads(args.threads)
    run_dir = args.resume or args.run_dir or f"runs/expert-{args.env_id}-s{args.seed}"
    os.makedirs(os.path.join(run_dir, "snapshots"), exist_ok=True)

    env = gym.make(args.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    max_action = float(env.action_space.high[0])
    rng = np.random.default_rng(args.seed)
    torch.manual_seed(args.seed)

    actor = mlp(obs_dim, act_dim)
    critic = Critic(obs_dim, act_dim)
    actor_t, critic_t = copy.deepcopy(actor), copy.deepcopy(critic)
    opt_a = torch.optim.Adam(actor.parameters(), lr=args.lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=args.lr)

    cap = args.total_steps
    buf = {"s": np.zeros((cap, obs_dim), np.float32), "a": np.zeros((cap, act_dim), np.float32),
           "r": np.zeros((cap, 1), np.float32), "s2": np.zeros((cap, obs_dim), np.float32),
           "nd": np.zeros((cap, 1), np.float32)}
    step, episode, size, refill_until = 0, 0, 0, 0  # size: transitions in the buffer
    ckpt_path = os.path.join(run_dir, "checkpoint.pt")
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, weights_only=True)
        for m, k in ((actor, "actor"), (critic, "critic"), (actor_t, "actor_t"), (critic_t, "critic_t"),
                     (opt_a, "opt_a"), (opt_c, "opt_c")):
            m.load_state_dict(ck[k])
        step, episode = ck["step"], ck["episode"]
        buffer_path = os.path.join(run_dir, "buffer.npz")
        if os.path.exists(buffer_path):
            with np.load(buffer_path, allow_pickle=False) as z:
                size = min(len(z["s"]), cap)
                for k in buf:
                    buf[k][:size] = z[k][:size]
        else:  # e.g. a committed checkpoint on a new machine: refill with the current policy first
            refill_until = step + args.refill_steps
            print(f"no buffer.npz: collecting {args.refill_steps} steps with the current policy before updating")
        rng = np.random.default_rng(args.seed + step)
        torch.manual_seed(args.seed + step)
        print(f"resumed at step {step}")
        # Rows the interrupted run wrote after its last checkpoint are written again from there.
        prog = os.path.join(run_dir, "progress.csv")
        with open(prog) as f:
            lines = f.read().splitlines()
        kept = lines[:1] + [ln for ln in lines[1:] if ln.strip() and float(ln.split(",")[0]) <= step]
        with open(prog + ".tmp", "w") as f:
            f.write("\n".join(kept) + "\n")
        os.replace(prog + ".tmp", prog)
    else:
        json.dump(vars(args), open(os.path.join(run_dir, "config.json"), "w"), indent=1)
        with open(os.path.join(run_dir, "progress.csv"), "w") as f:
            f.write("step,return_mean,return_std,normalized,sps\n")

    obs, _ = env.reset(seed=args.seed + episode)
    t0, t_step = time.time(), step
    while step < args.total_steps:
        if step < args.start_steps:
            a = rng.uniform(-max_action, max_action, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                a = max_action * torch.tanh(actor(torch.as_tensor(obs, dtype=torch.float32))).numpy()
            a = np.clip(a + rng.normal(0, args.expl_noise * max_action, act_dim), -max_action, max_action)
        obs2, r, term, trunc, _ = env.step(a)
        buf["s"][size], buf["a"][size], buf["r"][size] = obs, a, r
        buf["s2"][size], buf["nd"][size] = obs2, 0.0 if term else 1.0
        obs = obs2
        step, size = step + 1, min(size + 1, cap - 1)
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=args.seed + episode)

        if step >= max(args.start_steps, refill_until):
            idx = torch.from_numpy(rng.integers(0, size, args.batch_size))
            s, a_b, r_b, s2, nd = (torch.from_numpy(buf[k])[idx] for k in ("s", "a", "r", "s2", "nd"))
            with torch.no_grad():
                noise = (torch.randn_like(a_b) * args.policy_noise * max_action).clamp(
                    -args.noise_clip * max_action, args.noise_clip * max_action)
                a2 = (max_action * torch.tanh(actor_t(s2)) + noise).clamp(-max_action, max_action)
                tq1, tq2 = critic_t(s2, a2)
                y = r_b + nd * args.gamma * torch.min(tq1, tq2)
            q1, q2 = critic(s, a_b)
            loss_c = F.mse_loss(q1, y) + F.mse_loss(q2, y)
            opt_c.zero_grad(set_to_none=True)
            loss_c.backward()
            opt_c.step()
            if step % args.policy_freq == 0:
                loss_a = -critic.q1(torch.cat([s, max_action * torch.tanh(actor(s))], -1)).mean()
                opt_a.zero_grad(set_to_none=True)
                loss_a.backward()
                opt_a.step()
                with torch.no_grad():
                    for net, tgt in ((actor, actor_t), (critic, critic_t)):
                        tp, sp = list(tgt.parameters()), list(net.parameters())
                        torch._foreach_lerp_(tp, sp, args.tau)

        if step % args.eval_every == 0:
            sps = (step - t_step) / (time.time() - t0)
            mean, std = evaluate(actor, args.env_id, args.eval_episodes, 10_000 + args.seed, max_action)
            score = normalized(args.env_id, mean)
            with open(os.path.join(run_dir, "progress.csv"), "a") as f:
                f.write(f"{step},{mean:.2f},{std:.2f},{score:.2f},{sps:.1f}\n")
            print(f"step {step} return {mean:.1f} ± {std:.1f} normalized {score:.1f} sps {sps:.0f}", flush=True)
            if step % args.snapshot_every == 0:
                atomic_save(policy_file(actor, args.env_id, obs_dim, act_dim, max_action,
                                        {"train_steps": step, "seed": args.seed,
                                         "eval_return_mean": mean, "eval_return_std": std,
                                         "eval_normalized": score}),
                            os.path.join(run_dir, "snapshots", f"policy_{step}.pt"))
        if step % args.save_every == 0 or step == args.total_steps:
            tmp = os.path.join(run_dir, "buffer.tmp.npz")
            np.savez(tmp, **{k: v[:size] for k, v in buf.items()})
            os.replace(tmp, os.path.join(run_dir, "buffer.npz"))
            atomic_save({"actor": actor.state_dict(), "critic": critic.state_dict(),
                         "actor_t": actor_t.state_dict(), "critic_t": critic_t.state_dict(),
                         "opt_a": opt_a.state_dict(), "opt_c": opt_c.state_dict(),
                         "step": step, "episode": episode}, ckpt_path)


if __name__ == "__main__":
    main()
