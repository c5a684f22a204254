"""Online TD3 (Fujimoto et al. 2018) for the project's bundled behaviour policies.

A CleanRL-style single file. It trains a deterministic actor on a gymnasium MuJoCo v5 env and writes
snapshots in the project's documented `policy.pt` format (docs/formats.md, "The policy.pt format"), so that
`make_contaminated.py --expert policy:PATH` can roll them out. The "expert" policy is the best
evaluated snapshot; a "medium" policy (D4RL: about one third of the expert's return) is an earlier
snapshot of the same run, picked with `--pick-medium` once training is done.

Why TD3 and not SAC: TD3 is the backbone of TD3+BC, costs fewer operations per update than SAC on
2 CPU cores, and reaches expert level on the three MuJoCo tasks within 1M steps (Fujimoto et al. 2018).

    python experts/train_expert.py --env-id Walker2d-v5 --total-steps 1000000 --seed 1
    python experts/train_expert.py --pick-expert runs/expert-Walker2d-v5-s1 --out experts/walker2d_expert.pt
    python experts/train_expert.py --pick-medium runs/expert-Walker2d-v5-s1 --out experts/walker2d_medium.pt

Picking and reporting use disjoint env seeds (`eval_seeds`): the evaluations during training, which
the picks choose from, run episodes from env seed 10,000 + seed; a pick is then measured again on
`--heldout-episodes` (50) episodes from env seed 20,000, and that held-out score (`eval_heldout` in
the file) is the one to report. `--add-heldout FILE` adds it to a policy file picked before.

Ctrl-C (SIGINT) or SIGTERM ends the current step, writes a checkpoint and prints how to continue;
`--resume RUN_DIR` (same flags) continues exactly where it stopped. A run resumed from an older
checkpoint (one without the random-number and env states, such as those of experts/training/, kept in
git: experts/README.md) continues from the checkpoint with reseeded random numbers; without buffer.npz
it first refills the buffer.
"""
import argparse
import copy
import csv
import hashlib
import json
import os
import shlex
import signal
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
# The policy file's network, rollout and reference scores: evaluate_policy.py (this folder) owns them.
from evaluate_policy import HELDOUT_SEED, REF_SCORES, episode_returns, mlp, net_of

PICK_SEED_BASE = 10_000  # evaluations during training (the picks choose from them): seeds 10,000 + seed + i
HELDOUT_EPISODES = 50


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
    p.add_argument("--eval-episodes", type=int, default=10,
                   help="episodes of each evaluation during training (the picking evaluation; env seeds "
                        f"{PICK_SEED_BASE:,} + seed + i); with --add-heldout: how many the file's picking "
                        "evaluation had")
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
    p.add_argument("--heldout-episodes", type=int, default=HELDOUT_EPISODES,
                   help="with --pick-* / --add-heldout: episodes of the held-out measurement, env seeds "
                        f"from {HELDOUT_SEED:,}, disjoint from the picking seeds (default %(default)s)")
    p.add_argument("--add-heldout", type=str, nargs="+", default=None, metavar="POLICY_PT",
                   help="measure already picked policy files on held-out seeds and add eval_pick / "
                        "eval_heldout / previous_sha256 to them (the actor and everything else unchanged)")
    return p.parse_args(argv)


def die(msg):
    """A user error: one line on stderr, exit 2."""
    print(f"error: {msg}", file=sys.stderr)
    sys.exit(2)


class Critic(nn.Module):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.q1, self.q2 = mlp(obs_dim + act_dim, 1), mlp(obs_dim + act_dim, 1)

    def forward(self, s, a):
        sa = torch.cat([s, a], -1)
        return self.q1(sa), self.q2(sa)


def policy_file(actor, env_id, obs_dim, act_dim, max_action, extra):
    """The project's policy.pt dict (docs/formats.md): plain tensors, strings and numbers only."""
    return {"format": "policy-v1", "algo": "TD3", "env_id": env_id, "obs_dim": obs_dim,
            "act_dim": act_dim, "max_action": float(max_action), "hidden": [256, 256],
            "output": "tanh", "obs_mean": torch.zeros(obs_dim), "obs_std": torch.ones(obs_dim),
            "actor": {k: v.detach().cpu().clone() for k, v in actor.state_dict().items()},
            **extra}


def atomic_save(obj, path):
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def eval_seeds(seed, pick_episodes, heldout_episodes):
    """The env seeds of the picking evaluation and of the held-out one, as inclusive [first, last]
    ranges (episode i of an evaluation starts from env seed first + i). They never overlap: the
    held-out range starts at HELDOUT_SEED, or right after the picking range if that reaches it."""
    pick = [PICK_SEED_BASE + seed, PICK_SEED_BASE + seed + pick_episodes - 1]
    first = HELDOUT_SEED
    if first <= pick[1] and first + heldout_episodes - 1 >= pick[0]:  # would overlap: start after it
        first = pick[1] + 1
    return pick, [first, first + heldout_episodes - 1]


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


def eval_record(env_id, mean, std, episodes, seeds):
    """The eval_pick / eval_heldout entry of a policy file."""
    return {"normalized": float(normalized(env_id, mean)), "return_mean": float(mean), "return_std": float(std),
            "episodes": int(episodes), "seeds": [int(seeds[0]), int(seeds[1])]}


def heldout(pol, seeds):
    """The deterministic policy of a policy-v1 dict over the held-out episodes (evaluate_policy.py's
    rollout: obs normalisation, then max_action * tanh)."""
    r = episode_returns(pol, net_of(pol), seeds[1] - seeds[0] + 1, 0.0, seeds[0])
    return eval_record(pol["env_id"], r.mean(), r.std(), len(r), seeds)


def describe(name, rec):
    return (f"{name} {rec['return_mean']:.1f} ± {rec['return_std']:.1f} normalized {rec['normalized']:.1f} "
            f"({rec['episodes']} episodes, env seeds {rec['seeds'][0]}..{rec['seeds'][1]})")


def pick(run_dir, out, medium_fraction=None, rollout_noise=None, reference_return=None, step=None,
         heldout_episodes=HELDOUT_EPISODES):
    if not os.path.isfile(os.path.join(run_dir, "progress.csv")):
        die(f"{run_dir} has no progress.csv: not a train_expert.py run folder")
    rows = list(csv.DictReader(open(os.path.join(run_dir, "progress.csv"))))
    rows = [r for r in rows if os.path.exists(os.path.join(run_dir, "snapshots", f"policy_{int(r['step'])}.pt"))]
    if not rows:
        die(f"{run_dir} has no evaluated snapshot yet; train longer or check the folder")
    best = max(rows, key=lambda r: float(r["return_mean"]))
    if step is not None:
        chosen = next((r for r in rows if int(r["step"]) == step), None)
        if chosen is None:
            die(f"{run_dir} has no evaluated snapshot at step {step}; "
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
    # The picking evaluation is the run's own (config.json: seed, eval_episodes); the pick is then
    # measured again on held-out seeds, and that is the score to report.
    cfg_path = os.path.join(run_dir, "config.json")
    cfg = json.load(open(cfg_path)) if os.path.exists(cfg_path) else {}
    seed, pick_eps = int(cfg.get("seed", obj.get("seed", 1))), int(cfg.get("eval_episodes", 10))
    pick_seeds, heldout_seeds = eval_seeds(seed, pick_eps, heldout_episodes)
    obj["eval_pick"] = eval_record(obj["env_id"], obj["eval_return_mean"], obj["eval_return_std"], pick_eps,
                                   pick_seeds)
    obj["eval_heldout"] = heldout(obj, heldout_seeds)
    atomic_save(obj, out)
    print(f"{out}: step {chosen['step']}")
    print("  " + describe("picked on", obj["eval_pick"]))
    print("  " + describe("held out ", obj["eval_heldout"]) + "  <- the score to report")


def add_heldout(path, pick_episodes, heldout_episodes):
    """Add eval_pick / eval_heldout / previous_sha256 to a policy file picked before they existed.
    Only new keys are written: the actor, obs normalisation and every other key stay as they are
    (checked after the write)."""
    if not os.path.isfile(path):
        die(f"no such policy file: {path}")
    before_sha = sha256(path)
    try:
        obj = torch.load(path, weights_only=True)
    except Exception as e:  # pickle / zip errors
        die(f"cannot read {path} as a policy.pt file ({type(e).__name__})")
    if not isinstance(obj, dict) or obj.get("format") != "policy-v1":
        die(f"{path} is not a policy-v1 file")
    if "eval_heldout" in obj:
        die(f"{path} already carries eval_heldout ({describe('held out', obj['eval_heldout'])}); "
                 "nothing to add")
    for k in ("seed", "eval_return_mean", "eval_return_std"):
        if k not in obj:
            die(f"{path} has no {k!r}: not a file picked by train_expert.py; measure it with "
                     "experts/evaluate_policy.py")
    pick_seeds, heldout_seeds = eval_seeds(int(obj["seed"]), pick_episodes, heldout_episodes)
    # The recorded picking evaluation, measured again here: the rollout is the same, so it should agree.
    again = episode_returns(obj, net_of(obj), pick_episodes, 0.0, pick_seeds[0])
    agrees = abs(float(again.mean()) - obj["eval_return_mean"]) < 1e-6 * max(1.0, abs(obj["eval_return_mean"]))
    new = dict(obj)
    new["eval_pick"] = eval_record(obj["env_id"], obj["eval_return_mean"], obj["eval_return_std"], pick_episodes,
                                   pick_seeds)
    new["eval_heldout"] = heldout(obj, heldout_seeds)
    new["previous_sha256"] = before_sha
    atomic_save(new, path)
    check = torch.load(path, weights_only=True)
    same = set(obj) <= set(check) and all(
        (torch.equal(v, check[k]) if isinstance(v, torch.Tensor) else
         all(torch.equal(t, check[k][n]) for n, t in v.items()) and list(v) == list(check[k])
         if isinstance(v, dict) else v == check[k])
        for k, v in obj.items())
    if not same:
        die(f"{path} was rewritten but a key of the old file changed; the old file had sha256 "
                 f"{before_sha}")
    print(f"{path}: sha256 {before_sha} -> {sha256(path)} (only eval_pick, eval_heldout, previous_sha256 added)")
    print("  " + describe("picked on", new["eval_pick"]) +
          ("" if agrees else f"  (measured again here: {float(again.mean()):.1f}; not the recorded figure)"))
    print("  " + describe("held out ", new["eval_heldout"]))


class Interrupt:
    """SIGINT / SIGTERM set a flag; the training loop checks it once per step, so the step in
    progress (env step, update, evaluation, save) always finishes."""

    def __init__(self):
        self.signal, self.old = None, {}

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, self.handle)
        return self

    def handle(self, signum, frame):
        self.signal = signum

    def __exit__(self, *exc):
        for s, h in self.old.items():
            signal.signal(s, h)


def continue_command(args, run_dir):
    """The command that continues this run: its non-default flags and --resume RUN_DIR."""
    default = vars(parse_args([]))
    parts = ["python", "experts/train_expert.py"]
    for k, v in vars(args).items():
        if k not in ("run_dir", "resume") and v != default[k]:
            parts += [f"--{k.replace('_', '-')}", str(v)]
    return shlex.join(parts + ["--resume", run_dir])


def timelimit(env):
    import gymnasium as gym
    e = env
    while not isinstance(e, gym.wrappers.TimeLimit):
        e = e.env
    return e


def env_state(env):
    """The simulator's full integration state and the time-limit counter (the episode in progress)."""
    import mujoco
    u = env.unwrapped
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    st = np.empty(mujoco.mj_stateSize(u.model, spec), np.float64)
    mujoco.mj_getState(u.model, u.data, st, spec)
    return {"mj_state": torch.from_numpy(st), "elapsed_steps": int(timelimit(env)._elapsed_steps)}


def set_env_state(env, st):
    import mujoco
    u = env.unwrapped
    mujoco.mj_setState(u.model, u.data, st["mj_state"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
    timelimit(env)._elapsed_steps = st["elapsed_steps"]


def main(argv=None):
    args = parse_args(argv)
    torch.set_num_threads(args.threads)  # one thread: as the training loop's evaluations ran
    if args.add_heldout:
        if args.heldout_episodes < 1 or args.eval_episodes < 1:
            die("--heldout-episodes and --eval-episodes must be >= 1")
        try:
            for path in args.add_heldout:
                add_heldout(path, args.eval_episodes, args.heldout_episodes)
        except KeyboardInterrupt:
            print("interrupted; the file being measured is unchanged", file=sys.stderr)
            sys.exit(130)
        return
    if args.pick_medium or args.pick_expert:
        if not args.out:
            die("--pick-medium/--pick-expert need --out PATH")
        if args.rollout_noise is not None and not args.rollout_noise >= 0:
            die(f"--rollout-noise must be >= 0 (a std), got {args.rollout_noise}")
        if args.reference_return is not None and not args.pick_medium:
            die("--reference-return is for --pick-medium; drop it with --pick-expert")
        if args.step is not None and not args.pick_expert:
            die("--step is for --pick-expert; drop it with --pick-medium")
        if args.heldout_episodes < 1:
            die(f"--heldout-episodes must be >= 1 (the documented scores use {HELDOUT_EPISODES})")
        try:
            pick(args.pick_medium or args.pick_expert, args.out, args.medium_fraction if args.pick_medium else None,
                 args.rollout_noise, args.reference_return, args.step, args.heldout_episodes)
        except KeyboardInterrupt:
            print(f"interrupted; {args.out} not written", file=sys.stderr)
            sys.exit(130)
        return
    with Interrupt() as stop:
        train(args, stop)


def train(args, stop):
    import gymnasium as gym
    run_dir = args.resume or args.run_dir or f"runs/expert-{args.env_id}-s{args.seed}"
    if args.resume and not os.path.isdir(args.resume):
        die(f"--resume {args.resume}: no such run folder; start a run with --run-dir {args.resume}")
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
    obs = None
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, weights_only=True)
        for m, k in ((actor, "actor"), (critic, "critic"), (actor_t, "actor_t"), (critic_t, "critic_t"),
                     (opt_a, "opt_a"), (opt_c, "opt_c")):
            m.load_state_dict(ck[k])
        step, episode = ck["step"], ck["episode"]
        buffer_path = os.path.join(run_dir, "buffer.npz")
        exact = "rng" in ck and os.path.exists(buffer_path)
        if os.path.exists(buffer_path):
            with np.load(buffer_path, allow_pickle=False) as z:
                size = min(len(z["s"]), cap, ck.get("size", cap))
                for k in buf:
                    buf[k][:size] = z[k][:size]
        else:  # e.g. a committed checkpoint on a new machine: refill with the current policy first
            refill_until = step + args.refill_steps
            print(f"no buffer.npz: collecting {args.refill_steps} steps with the current policy before updating")
        if exact:  # the random numbers and the episode in progress, as they were
            rng.bit_generator.state = ck["rng"]
            torch.set_rng_state(ck["torch_rng"])
            refill_until = ck.get("refill_until", 0)
            env.reset(seed=args.seed + episode)
            set_env_state(env, ck["env"])
            obs = ck["obs"].numpy()
        else:
            rng = np.random.default_rng(args.seed + step)
            torch.manual_seed(args.seed + step)
        print(f"resumed at step {step}" + ("" if exact else " (episode restarted, random numbers reseeded)"))
        # Rows the interrupted run wrote after its last checkpoint are written again from there.
        prog = os.path.join(run_dir, "progress.csv")
        with open(prog) as f:
            lines = f.read().splitlines()
        kept = lines[:1] + [ln for ln in lines[1:] if ln.strip() and float(ln.split(",")[0]) <= step]
        with open(prog + ".tmp", "w") as f:
            f.write("\n".join(kept) + "\n")
        os.replace(prog + ".tmp", prog)
    else:
        if args.resume:
            print(f"{run_dir} has no checkpoint.pt yet: starting the run again in it")
        json.dump(vars(args), open(os.path.join(run_dir, "config.json"), "w"), indent=1)
        with open(os.path.join(run_dir, "progress.csv"), "w") as f:
            f.write("step,return_mean,return_std,normalized,sps\n")

    def save_checkpoint():
        tmp = os.path.join(run_dir, "buffer.tmp.npz")
        np.savez(tmp, **{k: v[:size] for k, v in buf.items()})
        os.replace(tmp, os.path.join(run_dir, "buffer.npz"))
        atomic_save({"actor": actor.state_dict(), "critic": critic.state_dict(),
                     "actor_t": actor_t.state_dict(), "critic_t": critic_t.state_dict(),
                     "opt_a": opt_a.state_dict(), "opt_c": opt_c.state_dict(),
                     "step": step, "episode": episode, "size": size, "refill_until": refill_until,
                     "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                     "obs": torch.from_numpy(np.array(obs, np.float64)), "env": env_state(env)}, ckpt_path)

    if obs is None:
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
            mean, std = evaluate(actor, args.env_id, args.eval_episodes, PICK_SEED_BASE + args.seed, max_action)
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
        saved = step % args.save_every == 0 or step == args.total_steps
        if saved:
            save_checkpoint()
        if stop.signal is not None and step < args.total_steps:
            if not saved:
                save_checkpoint()
            print(f"interrupted at step {step}; checkpoint saved; continue with: "
                  f"{continue_command(args, run_dir)}", file=sys.stderr, flush=True)
            sys.exit(130)


if __name__ == "__main__":
    main()
