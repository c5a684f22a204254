"""Where a td3bc_pp.py run's episodes go: each one's return, length, how it ended, how far it walked, and
which training data lies near the states it visits.

    python investigations/episodes.py RUN [--checkpoint PATH] [--episodes 10]
        [--expert experts/walker2d_expert.pt [--expert-steps N]]

RUN is a td3bc_pp.py run folder (any TD3 variant). The actor comes from RUN/checkpoint.pt (or --checkpoint,
e.g. a committed one), the state normalisation from the run's own training split of the dataset its
config.json names, and episode i starts from env seed seed + 100 + i: the episodes of the run's own
evaluations, so the returns equal progress.csv's eval/episode_returns at that update. At the steps of --at,
it prints the share of expert transitions among the --k nearest training states (in normalised units) and the
distance to the k-th: whether the episode is where the expert's data is, or where only the random data is.
With --expert, also the mean ‖π(s) − expert(s)‖² along the episode, ‖π(s)‖² against ‖expert(s)‖² over its
first 10 steps, and the run's critic Q1 of the policy's and of the expert's first action; with --expert-steps N,
the expert acts for each episode's first N steps and the policy after them (does the policy walk once it is
past the start?). It also prints what the dataset holds at its episodes' first states: the expert's and the
other transitions there, their mean ‖a‖², the run's critic's Q1 of them, and ‖mean action‖². --json writes
all of it.
"""
import dataclasses
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import make_contaminated as M  # noqa: E402
import td3bc_pp as T  # noqa: E402


def nearest_share(X, is_expert, z, k):
    """(share of expert rows among the k rows of X nearest to z, Euclidean distance to the k-th)."""
    d = ((X - z) ** 2).sum(1)
    idx = np.argpartition(d, k - 1)[:k]
    return float(is_expert[idx].mean()), float(np.sqrt(d[idx].max()))


def episode_steps(data):
    """Each transition's step in its episode. An episode starts where a transition's observation is not the
    previous transition's next observation."""
    o, o2 = data["observations"], data["next_observations"]
    start = np.ones(len(o), bool)
    start[1:] = np.any(o[1:] != o2[:-1], axis=1)
    return np.arange(len(o)) - np.flatnonzero(start)[np.cumsum(start) - 1]


def early_expert_share(data, steps):
    """({T: share of expert transitions among the dataset's transitions at episode steps < T}, episode counts)."""
    e, pos = data["is_expert"], episode_steps(data)
    shares = {t: float(e[pos < t].mean()) for t in steps}
    first = np.flatnonzero(pos == 0)
    lengths = np.diff(np.append(first, len(pos)))
    counts = {"expert_episodes": int(e[first].sum()), "other_episodes": int((~e[first]).sum()),
              "other_mean_length": float(lengths[~e[first]].mean()) if (~e[first]).any() else None}
    return shares, counts


def start_actions(data, critic, mean, std):
    """What the dataset teaches at its episodes' first states (step 0), for the expert's and the other
    transitions: how many, the mean squared action ‖a‖², and the run's critic's mean Q1(s, a) of the dataset's
    own actions there; and ‖ā‖² of the mean action over all of them, the action that behaviour cloning alone
    pulls the start state toward (the start pose varies little)."""
    first = episode_steps(data) == 0
    s, a = data["observations"][first], data["actions"][first]
    with torch.no_grad():
        q1 = critic((torch.as_tensor(s) - mean) / std, torch.as_tensor(a))[0].numpy()
    a, e, out = a.astype(np.float64), data["is_expert"][first], {}
    for part, m in (("expert", e), ("other", ~e)):
        out[part] = {"transitions": int(m.sum()), "action_sq": float((a[m] ** 2).sum(1).mean()) if m.any() else None,
                     "q1": float(q1[m].mean()) if m.any() else None}
    return {**out, "mean_action_sq": float((a.mean(0) ** 2).sum())}


@dataclasses.dataclass
class Run:
    """What a replay needs of a run: its config, env, actor and critic at the checkpoint's update, the state
    normalisation, the normalised training states with their expert labels, and the dataset's early shares."""
    cfg: dict
    env: object
    actor: torch.nn.Module
    critic: torch.nn.Module
    mean: torch.Tensor
    std: torch.Tensor
    X: np.ndarray
    is_expert: np.ndarray
    step: int
    early: tuple  # early_expert_share's (shares, counts)
    starts: dict  # start_actions'


def load_run(run, checkpoint):
    try:
        with open(os.path.join(run, "config.json")) as f:
            cfg = json.load(f)
    except (OSError, ValueError):
        raise T.UsageError(f"no readable config.json in {run}; pass a td3bc_pp.py run folder")
    if not isinstance(cfg, dict) or "policy_freq" not in cfg or "diag_size" not in cfg:
        raise T.UsageError(f"{run} is not a td3bc_pp.py run (its config.json has no policy_freq/diag_size); "
                           f"pass a run folder that td3bc_pp.py wrote")
    data, meta = T.load_dataset(cfg["dataset"])
    train, _ = T.split_data(data, cfg["diag_size"], cfg["top_percent"], cfg["seed"])
    obs = torch.as_tensor(train["observations"])
    mean, std = ((obs.mean(0), obs.std(0, correction=0) + 1e-3) if cfg.get("normalize_states", True)
                 else (torch.zeros(obs.shape[1]), torch.ones(obs.shape[1])))  # as td3bc_pp.py's main
    env, max_action = T.make_env(data, meta)
    actor = T.Actor(obs.shape[1], train["actions"].shape[1], max_action)
    critic = T.Critic(obs.shape[1], train["actions"].shape[1])
    path = checkpoint or os.path.join(run, "checkpoint.pt")
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")
        actor.load_state_dict(ckpt["actor"])
        critic.load_state_dict(ckpt["critic"])
    except Exception as e:
        raise T.UsageError(f"cannot load an actor and critic from '{path}' ({type(e).__name__}); pass --checkpoint "
                           f"with a td3bc_pp.py checkpoint.pt of this run")
    X = ((obs - mean) / std).numpy()
    return Run(cfg, env, actor, critic, mean, std, X, train["is_expert"], int(ckpt["step"]),
               early_expert_share(data, (10, 50)), start_actions(data, critic, mean, std))


def episodes(run, checkpoint=None, n=10, at=(5, 50, 300, 900), k=20, expert=None, expert_steps=0):
    if expert_steps and not expert:
        raise T.UsageError("--expert-steps needs --expert: pass the policy file that acts for the first steps")
    r = load_run(run, checkpoint)
    act_expert = M.load_policy(expert)[1] if expert else None
    out = {"run": run, "update": r.step, "expert_steps": expert_steps, "train_transitions": len(r.X),
           "train_expert_share": float(r.is_expert.mean()), "expert_share_before_step": r.early[0],
           "dataset_episodes": r.early[1], "dataset_starts": r.starts, "episodes": []}
    env = r.env
    for i in range(n):
        o, _ = env.reset(seed=r.cfg["seed"] + 100 + i)
        data = getattr(env.unwrapped, "data", None)
        x0 = float(data.qpos[0]) if data is not None else None
        ret, ret_policy, t, gaps, near, done, early_a, early_e, q_first = 0.0, 0.0, 0, [], {}, False, [], [], None
        while not done:
            z = (torch.as_tensor(o, dtype=torch.float32) - r.mean) / r.std
            with torch.no_grad():
                a = r.actor(z).numpy()
            if t in at:
                near[t] = nearest_share(r.X, r.is_expert, z.numpy(), k)
            if t < 10:
                early_a.append(float(np.sum(a ** 2)))
            if act_expert:
                e = act_expert(o)
                if t == 0:  # does the critic rank the expert's first action above the policy's own?
                    with torch.no_grad():
                        q_first = [float(r.critic(z, torch.as_tensor(b, dtype=torch.float32))[0]) for b in (a, e)]
                gaps += [float(np.sum((a - e) ** 2))] if t >= expert_steps else []  # on the policy's own steps
                early_e += [float(np.sum(e ** 2))] if t < 10 else []
                a = e if t < expert_steps else a
            o, reward, terminated, truncated, _ = env.step(a)
            ret_policy += float(reward) if t >= expert_steps else 0.0
            ret, t, done = ret + float(reward), t + 1, terminated or truncated
        out["episodes"].append({"return": ret, "return_policy_steps": ret_policy, "length": t,
                                "ended": "fell" if terminated else "time limit",
                                "forward": None if x0 is None else float(data.qpos[0]) - x0,
                                "expert_share_near": {str(s): v[0] for s, v in near.items()},
                                "distance_kth": {str(s): v[1] for s, v in near.items()},
                                "gap_to_expert": float(np.mean(gaps)) if gaps else None,
                                "action_sq_first10": float(np.mean(early_a)),
                                "expert_action_sq_first10": float(np.mean(early_e)) if early_e else None,
                                "q1_first_action": None if q_first is None else dict(zip(("policy", "expert"), q_first))})
    return out


def main(argv=None):
    p = T.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="a td3bc_pp.py run folder")
    p.add_argument("--checkpoint", type=str, default=None, help="a checkpoint.pt of that run (default RUN/checkpoint.pt)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--at", type=int, nargs="+", default=[5, 50, 300, 900], help="steps at which to look at the data nearby")
    p.add_argument("--k", type=int, default=20, help="nearest training states to count")
    p.add_argument("--expert", type=str, default=None, help="a policy-v1 file: also the gap to its actions")
    p.add_argument("--expert-steps", type=int, default=0, metavar="N",
                   help="the --expert policy acts for each episode's first N steps, the run's policy after them")
    p.add_argument("--json", type=str, default=None, help="write the numbers here")
    args = p.parse_args(argv)
    if args.episodes < 1 or args.k < 1 or args.expert_steps < 0:
        raise T.UsageError("--episodes and --k must be >= 1, --expert-steps >= 0")
    res = episodes(args.run, args.checkpoint, args.episodes, tuple(args.at), args.k, args.expert, args.expert_steps)
    print(f"{args.run}, update {res['update']}: {args.episodes} episodes (env seeds from its seed + 100)"
          + (f", the expert acting for the first {args.expert_steps} step{'s' * (args.expert_steps > 1)}"
             if args.expert_steps else ""))
    print(f"  training data: {res['train_transitions']:,} transitions, {100 * res['train_expert_share']:.1f} % expert; "
          + ", ".join(f"at episode steps < {t}: {100 * v:.1f} % expert" for t, v in res["expert_share_before_step"].items()))
    c = res["dataset_episodes"]
    print(f"  dataset episodes: {c['expert_episodes']:,} expert, {c['other_episodes']:,} others"
          + (f" of {c['other_mean_length']:.1f} steps on average" if c["other_mean_length"] else ""))
    st = res["dataset_starts"]
    print("  dataset at its episodes' first states: " + ", ".join(
        f"{st[k]['transitions']:,} {k}" + (f" (mean ‖a‖² {st[k]['action_sq']:.2f}, critic's Q1 {st[k]['q1']:.1f})"
                                          if st[k]["transitions"] else "") for k in ("expert", "other"))
          + f"; ‖mean action‖² {st['mean_action_sq']:.3f}, the action behaviour cloning pulls the start toward")
    for i, e in enumerate(res["episodes"]):
        near = "; ".join(f"t={s}: {v:.2f} expert (k-th at {e['distance_kth'][s]:.2f})"
                         for s, v in e["expert_share_near"].items())
        fwd = "" if e["forward"] is None else f", forward {e['forward']:6.2f}"
        gap = "" if e["gap_to_expert"] is None else (f", gap to expert {e['gap_to_expert']:.2f}, ‖a‖² in steps 0-9 "
                                                     f"{e['action_sq_first10']:.2f} (expert's {e['expert_action_sq_first10']:.2f})")
        print(f"  episode {i}: return {e['return']:8.1f}, {e['length']:4d} steps, {e['ended']}{fwd}{gap}; "
              f"nearest {args.k}: {near}")
    for t in args.at:
        got = [e for e in res["episodes"] if str(t) in e["expert_share_near"]]
        there = [e for e in got if e["expert_share_near"][str(t)] >= 0.5]
        print(f"  at step {t}: {len(there)} of {len(got)} episodes still running are among the expert's data "
              f"(at least half of the nearest {args.k})" + (f", their mean return {np.mean([e['return'] for e in there]):.1f}"
                                                             if there else ""))
    q = [e["q1_first_action"] for e in res["episodes"] if e["q1_first_action"]]
    if q:
        print(f"  the run's critic at each episode's first state: Q1 of the policy's action "
              f"{np.mean([v['policy'] for v in q]):.1f}, of the expert's {np.mean([v['expert'] for v in q]):.1f} "
              f"(means); the expert's action ranked higher in {sum(v['expert'] > v['policy'] for v in q)} of {len(q)}")
    if args.json:
        T.atomic_write(args.json, lambda tmp: Path(tmp).write_text(json.dumps(res, indent=1) + "\n"))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except T.UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
