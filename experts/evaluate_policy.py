"""Evaluate a policy.pt (docs/formats.md, "The policy.pt format") with and without rollout noise.

    python experts/evaluate_policy.py experts/walker2d_expert.pt --episodes 50 --noise 0 0.1

For each noise level (Gaussian std as a fraction of max_action, clipped to the action box, as
`make_contaminated.py --policy-noise` rolls out), prints the return mean ± std over the episodes and
the D4RL-normalised score, so one can check that a rolled-out dataset's returns stay close to the
deterministic policy's. Episode i starts from env seed `--seed + i`; the default seeds
(20,000 + i) are train_expert.py's held-out ones, disjoint from the seeds its picks were chosen on
(10,000 + the run's seed + i).

This module owns what both scripts in experts/ use to read and roll out a policy file (the actor MLP,
the reference scores, the held-out seeds); train_expert.py imports them from here.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch
import torch.nn as nn

# D4RL reference returns (random, expert) used for the normalised score of the MuJoCo tasks.
REF_SCORES = {"hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3),
              "halfcheetah": (-280.178953, 12135.0)}
HELDOUT_SEED = 20_000  # train_expert.py's held-out measurement of a pick: env seeds 20,000 + i


def mlp(inp, out, hidden=(256, 256)):
    """The actor (and critic) network of experts/: Linear-ReLU layers of `hidden` widths, then Linear."""
    layers, d = [], inp
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, out))
    return nn.Sequential(*layers)


def net_of(pol):
    """The actor network of a policy-v1 dict."""
    out = pol["act_dim"] * (2 if pol["output"] == "tanh_gaussian" else 1)
    net = mlp(pol["obs_dim"], out, tuple(pol["hidden"]))
    net.load_state_dict(pol["actor"])
    return net


def load(path):
    if not os.path.isfile(path):
        sys.exit(f"error: no such policy file: {path}")
    try:
        pol = torch.load(path, weights_only=True)
    except Exception as e:  # pickle / zip errors
        sys.exit(f"error: cannot read {path} as a policy.pt file ({str(e).splitlines()[0] if str(e) else type(e).__name__})")
    if not isinstance(pol, dict) or pol.get("format") != "policy-v1":
        sys.exit(f"error: {path} is not a policy-v1 file")
    return pol, net_of(pol)


def episode_returns(pol, net, episodes, noise, seed):
    import gymnasium as gym
    env = gym.make(pol["env_id"])
    rng = np.random.default_rng(seed)
    m, act_dim = pol["max_action"], pol["act_dim"]
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad():
                x = (torch.as_tensor(obs, dtype=torch.float32) - pol["obs_mean"]) / pol["obs_std"]
                a = (m * torch.tanh(net(x)[:act_dim])).numpy()
            if noise > 0:
                a = np.clip(a + rng.normal(0, noise * m, act_dim), -m, m)
            obs, r, term, trunc, _ = env.step(a.astype(np.float32))
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    return np.array(returns)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("policy", type=str)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1])
    p.add_argument("--seed", type=int, default=HELDOUT_SEED,
                   help="env seed of the first episode (default %(default)s: train_expert.py's held-out seeds, "
                        "disjoint from the ones its picks were chosen on)")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    torch.set_num_threads(1)
    pol, net = load(args.policy)
    lo, hi = REF_SCORES[pol["env_id"].split("-")[0].lower()]
    for noise in args.noise:
        r = episode_returns(pol, net, args.episodes, noise, args.seed)
        print(json.dumps({"policy": args.policy, "env_id": pol["env_id"], "noise": noise, "episodes": args.episodes,
                          "return_mean": round(float(r.mean()), 1), "return_std": round(float(r.std()), 1),
                          "normalized": round(100 * (float(r.mean()) - lo) / (hi - lo), 1)}))


if __name__ == "__main__":
    main()
