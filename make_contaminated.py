"""Build the contaminated datasets of Gao et al. (2022), "Robust Offline RL with Gradient Penalty and
Constraint Relaxation" (Appendix A, Tables 3-4), and write them in the project's dataset format.

A contaminated dataset is an expert dataset whose final X % of transitions are replaced by non-expert
ones (ER: expert-random, EC: expert-cloned), or expert and medium data side by side (EM). Sources can
be D4RL HDF5 files (read with h5py, no d4rl package), the paper's D4RL v0 files by name (downloaded
once), Minari datasets, files in this format, uniform random actions or a saved policy rolled out in
a gymnasium env. The output is one .npz file described in docs/datasets.md.

    python make_contaminated.py --paper walker2d ER3 --out data/walker2d-ER3.npz
    python make_contaminated.py --paper door EC5 --out data/door-EC5.npz
    python make_contaminated.py --paper walker2d ER3 --local --out data/walker2d-ER3-local.npz
    python make_contaminated.py --expert d4rl:walker2d_expert.hdf5 --non-expert random:Walker2d-v5 \\
        --ratio 0.3 --out data/mine.npz

Reading order: the flags, the paper's rule, how the flags pick the sources, the sources, infrastructure.
"""
import argparse
import contextlib
import hashlib
import json
import math
import os
import re
import shlex
import sys
import tempfile
import time
import urllib.request
from fractions import Fraction
from typing import NamedTuple

import numpy as np

VERSION = "1.1"  # 1.1: policy rollouts in CPU-independent float64 arithmetic (load_policy)
FORMAT = "contaminated-v1"
# The arrays of the format and their dtypes (docs/datasets.md).
FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
BOOL_KEYS = ("terminals", "timeouts", "is_expert")


class Task(NamedTuple):
    env_id: str  # gymnasium id used for evaluation
    ref_min: float  # D4RL reference scores (normalised score = 100 (R - min) / (max - min))
    ref_max: float
    limit: int  # D4RL episode limit, used by the qlearning rule on files without `timeouts`
    obs_dim: int
    act_dim: int


# Every task's actions lie in [-1, 1], in D4RL and in the gymnasium envs alike.
TASKS = {
    "hopper": Task("Hopper-v5", -20.272305, 3234.3, 1000, 11, 3),
    "walker2d": Task("Walker2d-v5", 1.629008, 4592.3, 1000, 17, 6),
    "halfcheetah": Task("HalfCheetah-v5", -280.178953, 12135.0, 1000, 17, 6),
    "door": Task("AdroitHandDoor-v1", -56.512833, 2880.5693087298737, 200, 39, 28),
    "hammer": Task("AdroitHandHammer-v1", -274.856578, 12794.134825156867, 200, 46, 26),
    "pen": Task("AdroitHandPen-v1", 96.262799, 3076.8331017826877, 100, 45, 24),
    "relocate": Task("AdroitHandRelocate-v1", -6.425911, 4233.877797728884, 200, 39, 30),
}
MUJOCO = ("hopper", "walker2d", "halfcheetah")
ADROIT = ("door", "hammer", "pen", "relocate")
TASK_ALIASES = {"walker": "walker2d", "cheetah": "halfcheetah"}

# The paper's D4RL v0 files by name, relative to D4RL's server (as D4RL's own infos.py lists them).
D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl"
D4RL_V0 = {f"{t}_{k}": f"gym_mujoco/{t}_{k}.hdf5"
           for t in MUJOCO for k in ("expert", "random", "medium", "medium_expert")}
D4RL_V0.update({f"{t}_expert": f"hand_dapg/{t}-v0_expert_clipped.hdf5" for t in ADROIT})
D4RL_V0.update({f"{t}_cloned": f"hand_dapg/{t}-demos-v0-bc-combined.hdf5" for t in ADROIT})

# Paper settings (Appendix A): ER-k / EC-k replace the final k*10 % of the expert data with the first
# random (ER) or the last cloned (EC) transitions; EM puts expert and medium data side by side.
SETTINGS = {f"E{c}{k}": (kind, Fraction(k, 10), part) for c, kind, part in
            (("R", "random", "first"), ("C", "cloned", "last")) for k in (1, 3, 5, 7)}
SETTINGS["EM"] = ("medium", None, None)

# A D4RL v0 medium-expert file is two 1M-row files one after the other (D4RL issue #19 shows rows
# [0, 1e6) of hopper-medium-expert-v0 equal hopper-expert-v0); the file itself says nothing about it.
MEDIUM_EXPERT_SPLIT = 1_000_000
GENERATED_SIZE = 1_000_000  # N of a generated expert source when --size is not given (the paper's datasets)
DEFAULT_POLICY_NOISE = 0.1  # see docs/datasets.md, "Rollout noise"
ACTION_TOLERANCE = 1e-4  # actions this far outside the action box are clipped, further out refused (as the trainers)
SOURCE_TYPES = "d4rl:PATH, d4rl-v0:NAME, minari:ID, npz:PATH, random:ENV_ID or policy:PATH"
START_STEPS = 10  # "the start": an episode's first 10 transitions
DISCOUNT = 0.99  # TD3+BC's and BEAR's gamma: --describe's default for the value of an episode at its first state


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog=f"Sources: {SOURCE_TYPES.replace(' or', ',')} (docs/datasets.md)")
    p.add_argument("--expert", type=str, default=None, help="the expert source SRC")
    p.add_argument("--non-expert", type=str, default=None, help="the non-expert source SRC")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--setting", type=str.upper, choices=sorted(SETTINGS), default=None,
                      help="ER1/3/5/7 expert-random, EC1/3/5/7 expert-cloned, EM expert-medium")
    mode.add_argument("--ratio", type=Fraction, default=None,
                      help="fraction of the expert's transitions to replace (0..1; 0: convert one source)")
    p.add_argument("--paper", nargs=2, metavar=("TASK", "SETTING"), default=None,
                   help="the paper's exact recipe, e.g. --paper walker2d ER3, --paper door EC5, --paper hopper EM")
    p.add_argument("--local", action=argparse.BooleanOptionalAction, default=False,
                   help="with --paper: bundled policies (experts/) and random: rollouts instead of D4RL files")
    p.add_argument("--out", type=str, default=None, help="output .npz file (required unless --describe)")
    p.add_argument("--describe", type=str, default=None, metavar="FILE",
                   help="print what a dataset file holds (per part: episodes, returns, action spread; the expert's "
                        "share of the episodes' first steps) and build nothing")
    p.add_argument("--discount", type=float, default=DISCOUNT,
                   help="with --describe: the gamma of each part's value at the start (default %(default)s, the "
                        "trainers' discount)")
    p.add_argument("--force", action=argparse.BooleanOptionalAction, default=False,
                   help="overwrite --out if it exists")
    p.add_argument("--seed", type=int, default=0, help="seed of random:/policy: rollouts (default %(default)s)")
    p.add_argument("--env-id", type=str, default=None, help="gymnasium id for evaluation (default: from the task)")
    p.add_argument("--task", type=str, default=None, choices=sorted(TASKS),
                   help="task (default: inferred from the source names)")
    p.add_argument("--size", type=int, default=None,
                   help="N, the expert data's size before contamination: the transitions rolled out for a generated "
                        "(random:/policy:) expert (default 1,000,000), or the first N of a file's (default: all)")
    p.add_argument("--non-expert-size", type=int, default=None,
                   help="transitions rolled out for a generated non-expert source (default: as many as needed)")
    p.add_argument("--policy-noise", type=float, default=None,
                   help="std of the Gaussian action noise of policy: rollouts, as a fraction of max_action "
                        f"(default: the policy file's rollout_noise, else {DEFAULT_POLICY_NOISE})")
    p.add_argument("--clip-actions", action=argparse.BooleanOptionalAction, default=False,
                   help=f"clip actions more than {ACTION_TOLERANCE:g} outside the env's action box (counted in "
                        "clipped_actions) instead of refusing them")
    p.add_argument("--non-expert-part", type=str, choices=("first", "last"), default=None,
                   help="take the first or last n non-expert transitions (default: last for cloned data)")
    p.add_argument("--medium-expert-split", type=int, default=MEDIUM_EXPERT_SPLIT,
                   help="row where the two halves of a D4RL medium-expert file meet (default %(default)s)")
    p.add_argument("--d4rl-mirror", type=str, default=os.environ.get("D4RL_MIRROR"),
                   help=f"base URL replacing {D4RL_URL} for d4rl-v0: downloads (env D4RL_MIRROR)")
    p.add_argument("--experts-dir", type=str, default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "experts"),
                   help="folder of the bundled policies used by --local")
    return p.parse_args(argv)


# ===================================================================================================
# THE PAPER'S RULE (Appendix A, Tables 3-4): which rows are kept, in what order, with what labels.
#
#   N     the expert source's transitions: a D4RL file's after D4RL's rule          qlearning_transitions
#         (a generated random:/policy: expert: N = --size, and only its N - n kept rows are rolled out)
#   n     = floor(r N) non-expert transitions, N - n expert ones, computed exactly   split_counts
#         (r: SETTINGS above, the paper's 10/30/50/70 %, or --ratio)
#   ER/EC the expert's FIRST N - n transitions, then the non-expert's FIRST n (random, ER)
#         or LAST n (cloned, EC: D4RL cloned-v0 files hold the BC rollouts last)    mix_replace
#   EM    all expert transitions, then all medium ones                              mix_concat
#         (one D4RL medium-expert file: its two halves, the higher-reward half first
#          and labelled expert; D4RL stores no label, this is our rule)             medium_expert_halves
#   labels is_expert = True on the expert's rows, False on the others'; the last transition of each
#         part is a cut (timeouts = True unless it is terminal)                     closed, labelled
#   --ratio 0 converts one source: all its rows, labelled expert unless the source labels itself
# ===================================================================================================


def split_counts(total, ratio):
    """(n_expert, n_non_expert) with n_non_expert = floor(ratio * total), computed exactly: the paper's
    counts (Tables 3-4) come out, e.g. hopper 999,034 at 0.3 -> 299,710. A float ratio is read by its
    decimal repr (0.3 -> 3/10), so floor(0.29 * 100) is 29, not float's 28."""
    n = math.floor((ratio if isinstance(ratio, Fraction) else Fraction(str(ratio))) * total)
    return total - n, n


def mix_replace(expert, non_expert, ratio, part="first", total=None):
    """ER, EC: keep the expert's first N - n transitions and append the non-expert's first n (random,
    as in the paper) or last n (cloned, as the authors' code does). `total` gives N where the expert
    holds only the N - n transitions kept (a rollout need not make the rest)."""
    n_exp, n_non = split_counts(n_rows(expert) if total is None else total, ratio)
    have = 0 if non_expert is None else n_rows(non_expert)
    if have < n_non:
        raise UsageError(f"the non-expert source has {have:,} transitions, {n_non:,} are needed; "
                         "use a larger non-expert source or a smaller ratio")
    rows = slice(have - n_non, have) if part == "last" else slice(0, n_non)
    parts = [labelled(closed({k: v[:n_exp] for k, v in expert.items()}), True)]
    if n_non:
        parts.append(labelled(closed({k: v[rows] for k, v in non_expert.items()}), False))
    return concat(parts)


def mix_concat(expert, non_expert):
    """EM: all expert transitions, then all non-expert (medium) ones."""
    return concat([labelled(closed(expert), True), labelled(closed(non_expert), False)])


def medium_expert_halves(rewards, split):
    """A D4RL medium-expert file's (expert rows, medium rows): the two files it was made of, split at
    row `split`; the half with the higher mean reward is the expert half."""
    halves = [slice(0, split), slice(split, len(rewards))]
    return sorted(halves, key=lambda rows: -float(np.mean(rewards[rows])))


def closed(data):
    """The arrays with the last transition marked as a trajectory end (a cut) unless it is terminal."""
    data = dict(data, timeouts=np.array(data["timeouts"], bool))
    if len(data["timeouts"]):
        data["timeouts"][-1] = not data["terminals"][-1]
    return data


def labelled(data, expert):
    return dict(data, is_expert=np.full(n_rows(data), expert, bool))


def qlearning_transitions(observations, actions, rewards, terminals, timeouts=None,
                          next_observations=None, max_episode_steps=None):
    """D4RL's `qlearning_dataset` rule (d4rl/__init__.py), which gives the paper's N (Tables 3-4):
    for i in 0..N-2 the transition is (obs[i], a[i], r[i], obs[i+1]), and rows where the episode hit
    its time limit are skipped: `timeouts[i]`, or, for files without `timeouts`, D4RL's step counter
    reaching `max_episode_steps - 1`. As in D4RL the counter restarts at 0 on a terminal row and that
    row still counts one step. Where the file has `next_observations` they are used (as current D4RL
    does); the counts are the same. Output `timeouts[k]` is True where the trajectory stops after
    transition k without termination (the next kept row is not i+1, or k is the last one)."""
    n = len(rewards)
    if n < 2:
        raise UsageError(f"a D4RL file needs at least 2 rows, this one has {n}; check the file")
    terminals = np.asarray(terminals).reshape(-1).astype(bool)
    if timeouts is not None:
        keep = ~np.asarray(timeouts).reshape(-1).astype(bool)[: n - 1]
    else:
        if not max_episode_steps:
            raise UsageError("the file has no 'timeouts' and the episode limit is unknown; pass --task")
        keep = np.ones(n - 1, dtype=bool)
        step, term = 0, terminals.tolist()
        for i in range(n - 1):
            if step == max_episode_steps - 1:
                keep[i], step = False, 0
                continue
            if term[i]:
                step = 0
            step += 1
    idx = np.flatnonzero(keep)
    nxt = next_observations[idx] if next_observations is not None else observations[idx + 1]
    done = terminals[idx]
    stops = np.append(idx[1:] != idx[:-1] + 1, True) if len(idx) else np.zeros(0, bool)
    return {"observations": np.asarray(observations[idx], np.float32),
            "actions": np.asarray(actions[idx], np.float32),
            "rewards": np.asarray(np.asarray(rewards).reshape(-1)[idx], np.float32),
            "next_observations": np.asarray(nxt, np.float32),
            "terminals": done, "timeouts": stops & ~done}


# ---------------------------------------------------------------------------------------------------
# From the flags to the sources and one dataset


def recipe(args):
    """(expert spec, non-expert spec, mode, ratio, part, setting name, task) from the flags."""
    if args.paper:
        if args.expert or args.non_expert or args.setting or args.ratio is not None:
            raise UsageError("--paper sets the sources and the setting; drop --expert/--non-expert/--setting/--ratio")
        task, code = args.paper[0].lower(), args.paper[1].upper()
        task = TASK_ALIASES.get(task, task)
        ok = task in MUJOCO and (code.startswith("ER") or code == "EM") or task in ADROIT and code.startswith("EC")
        if task not in TASKS or code not in SETTINGS or not ok:
            raise UsageError(f"the paper has no setting {args.paper[0]} {args.paper[1]}; use hopper/walker2d/"
                             "halfcheetah with ER1/ER3/ER5/ER7/EM or door/hammer/pen/relocate with EC1/EC3/EC5/EC7")
        kind, ratio, part = SETTINGS[code]
        if args.local:
            if task not in MUJOCO:
                raise UsageError(f"--local has bundled policies for {', '.join(MUJOCO)} only; "
                                 f"use --paper {task} {code}")
            expert = local_policy(args.experts_dir, task, "expert")
            other = local_policy(args.experts_dir, task, "medium") if code == "EM" else f"random:{TASKS[task].env_id}"
        elif code == "EM":  # Appendix A: the D4RL medium-expert file is the EM dataset
            expert, other = f"d4rl-v0:{task}_medium_expert", None
        else:
            expert, other = f"d4rl-v0:{task}_expert", f"d4rl-v0:{task}_{kind}"
    else:
        if args.local:
            raise UsageError("--local goes with --paper TASK SETTING; add --paper")
        if not args.expert:
            raise UsageError("no source given; pass --expert SRC (and --non-expert SRC), or --paper TASK SETTING")
        if args.setting is None and args.ratio is None:
            raise UsageError("no setting given; pass --setting (ER3, EC5, EM, ...) or --ratio R")
        expert, other, task = args.expert, args.non_expert, args.task
        if args.setting:
            kind, ratio, part = SETTINGS[args.setting]
        else:
            ratio, kind, part = args.ratio, source_kind(other) if other else None, None
            if not 0 <= ratio <= 1:
                raise UsageError(f"ratio {float(ratio):g} is outside [0, 1]; pass a fraction such as 0.3")
        if ratio and not other:
            raise UsageError("a ratio above 0 needs a second source; pass --non-expert SRC")
        if args.setting == "EM" and not other and source_kind(expert) != "medium-expert" \
                and not expert.startswith("npz:"):
            raise UsageError("EM needs expert and medium data; pass --non-expert SRC (the medium data) "
                             "or a D4RL medium-expert file as --expert")
    task = args.task or task
    if ratio is None:
        return expert, other, "concat", None, None, "expert-medium", task
    if ratio == 0:
        return expert, None, "replace", ratio, None, source_kind(expert), task
    part = args.non_expert_part or part or ("last" if kind == "cloned" else "first")
    pct = ratio * 100
    pct = int(pct) if pct.denominator == 1 else float(pct)
    return expert, other, "replace", ratio, part, f"expert-{kind}-{pct:g}", task


def local_policy(folder, task, level):
    path = os.path.join(folder, f"{task}_{level}.pt")
    if not os.path.isfile(path):
        env_id, script = TASKS[task].env_id, "experts/train_expert.py"
        train = shlex.join(["python", script, "--env-id", env_id, "--seed", "1"])
        pick = shlex.join(["python", script, f"--pick-{level}", f"runs/expert-{env_id}-s1", "--out", path])
        raise UsageError(f"the bundled policy {path} is not there yet; train it with `{train}` then `{pick}`, "
                         f"or pass --expert policy:PATH")
    return f"policy:{path}"


def build(args):
    """Load the sources, apply the paper's rule and return (arrays, metadata)."""
    expert_spec, other_spec, mode, ratio, part, setting, given_task = recipe(args)
    # A generated expert (random:/policy:) has N = --size; only the N - n kept are rolled out.
    generated = expert_spec.split(":")[0] in ("random", "policy")
    size = args.size or GENERATED_SIZE
    n_total = (size if generated else args.size) if mode == "replace" else None
    expert = load_source(expert_spec, "expert", split_counts(n_total, ratio)[0] if n_total else size,
                         args.seed, given_task, args)
    if n_total and not generated:  # a file's first N rows are the expert data; the kept N - n must be there
        need = split_counts(n_total, ratio)[0]
        if n_rows(expert.data) < need:
            raise UsageError(f"the expert source {expert_spec} has {n_rows(expert.data):,} transitions, {need:,} are "
                             f"needed (--size {n_total:,} at ratio {float(ratio):g}); pass a smaller --size or a "
                             "larger source")
    task = given_task or expert.task
    env_id = args.env_id or expert.env_id
    if env_id is None:
        raise UsageError(f"cannot tell the task of {expert_spec}; pass --task or --env-id")
    task = task or infer_task(env_id)
    # Actions within the env's bounds ([-1, 1] for all seven tasks; an unknown --env-id fails here).
    low, high = (-1.0, 1.0) if env_id in {t.env_id for t in TASKS.values()} else env_spaces(env_id)[2:]
    ref = expert.ref or ((TASKS[task].ref_min, TASKS[task].ref_max) if task else None)
    if ref is None:
        raise UsageError(f"no D4RL reference scores for {env_id}; pass --task (one of {', '.join(TASKS)})")

    sources, other, n_other = [expert], None, 0
    if mode == "replace" and other_spec:
        n_other = split_counts(n_total or n_rows(expert.data), ratio)[1]
    if other_spec and (mode == "concat" or n_other):
        size = args.non_expert_size or (n_other if mode == "replace" else size)
        other = load_source(other_spec, "non-expert", size, args.seed + 1, given_task, args,
                            same_env_as=(expert.env_id or env_id, expert_spec))
        sources.append(other)

    # Same dims across sources, and the task's own dims where the env is the task's.
    def dims(d):
        return d["observations"].shape[1], d["actions"].shape[1]
    if task and env_id == TASKS[task].env_id:
        want, whose = (TASKS[task].obs_dim, TASKS[task].act_dim), f"{task} ({env_id})"
    else:
        want, whose = dims(expert.data), f"the expert source {expert_spec}"
    for s in sources:
        if dims(s.data) != want:
            raise UsageError(f"{s.info['spec']} has obs/act dims {'/'.join(map(str, dims(s.data)))} but "
                             f"{whose} has {want[0]}/{want[1]}; use sources of the same task")

    if mode == "concat":
        data = mix_concat(expert.data, other.data) if other else expert.data
        if "is_expert" not in data:
            raise UsageError(f"{expert_spec} carries no expert labels; pass --non-expert SRC for EM")
    elif other is None and "is_expert" in expert.data and ratio == 0:
        data = expert.data  # one source that labels its own data (npz, D4RL medium-expert file)
        data = closed({k: v[:n_total] for k, v in data.items()}) if n_total else data
    else:
        data = mix_replace(expert.data, other.data if other else None, ratio, part, n_total)

    # Actions up to ACTION_TOLERANCE outside the bounds are rounding: clipped and counted (D4RL leaves
    # them). Further out they are data of another action box, refused as the trainers refuse them,
    # unless --clip-actions (the simulator clips controls too).
    beyond = np.abs(data["actions"] - np.clip(data["actions"], low, high))
    if beyond.max(initial=0.0) > ACTION_TOLERANCE and not args.clip_actions:
        raise UsageError(f"{int(np.sum(beyond > ACTION_TOLERANCE)):,} action entries lie up to {beyond.max():.3g} "
                         f"outside the action box [{np.min(low):g}, {np.max(high):g}] of {env_id}; check that the "
                         f"sources are data of this env, or pass --clip-actions to clip them")
    clipped = int(np.sum(beyond > 0))
    if clipped:
        print(f"warning: clipped {clipped:,} action entries to the action bounds of {env_id}", file=sys.stderr)
        data["actions"] = np.clip(data["actions"], low, high).astype(np.float32)

    if not n_rows(data):
        raise UsageError("the dataset would hold no transitions; check the sources and the ratio")
    n, n_exp = n_rows(data), int(data["is_expert"].sum())
    used = {"expert": n_exp, "non-expert": n - n_exp}
    for s in sources:
        s.info["transitions"] = used[s.info["role"]] if other else n
    meta = {"format": FORMAT, "env_id": env_id, "task": task, "ref_min_score": float(ref[0]),
            "ref_max_score": float(ref[1]), "setting": setting,
            "ratio": float(ratio) if ratio is not None else used["non-expert"] / n,
            "counts": {"total": n, "expert": n_exp, "non_expert": n - n_exp},
            "average_reward": float(np.mean(data["rewards"], dtype=np.float64)),
            "sources": [s.info for s in sources], "seed": args.seed, "non_expert_part": part,
            "clipped_actions": clipped, "tool": "make_contaminated.py", "version": VERSION,
            "libraries": library_versions()}
    return data, meta


# ===================================================================================================
# Sources: each gives the format's arrays ("is_expert" only where the source labels its own data)


class Source(NamedTuple):
    data: dict
    info: dict  # metadata entry: role, spec, sha256, ...
    env_id: str = None  # the env the data is of: recorded by the source, else its task's env
    task: str = None
    ref: tuple = None  # (ref_min_score, ref_max_score) from the source's own metadata


def load_source(spec, role, size, seed, task, args, same_env_as=None):
    """One source SRC (see SOURCE_TYPES) as a Source; `args` gives --policy-noise, --d4rl-mirror and
    --medium-expert-split. `same_env_as` = (env_id, spec) of the expert source: a source of another
    env is refused (before any rollout), so two envs' data never mix."""
    scheme, sep, rest = spec.partition(":")
    if not sep or not rest:
        raise UsageError(f"bad source {spec!r}; use {SOURCE_TYPES}")

    def check_env(env):
        want, whose = same_env_as or (None, None)
        if env and want and env != want:
            raise UsageError(f"the sources come from different envs: expert {whose} from {want}, {role} {spec} "
                             f"from {env}; use sources of one env (or, if a file's metadata names the wrong "
                             "env_id, fix that file)")

    info, env_id, ref, file = {"role": role, "spec": spec}, None, None, None
    if scheme in ("d4rl", "d4rl-v0"):
        file = rest if scheme == "d4rl" else d4rl_v0_file(rest, args.d4rl_mirror)
        task = task or infer_task(os.path.basename(file), rest)
        data, extra = read_d4rl(file, task, args.medium_expert_split)
    elif scheme == "minari":
        data, extra, env_id, ref = read_minari(rest)
    elif scheme == "npz":
        file = rest
        data, extra, env_id, ref = read_npz(rest)
    elif scheme == "random":
        env_id = rest
        env_spaces(env_id)  # an unknown env fails here, with its own message
        check_env(env_id)
        data, extra = rollout(rest, size, seed, label=f"{role} {spec}")
        extra.update(seed=seed)
    elif scheme == "policy":
        file = rest
        header, act = load_policy(rest)
        env_id = header.pop("env_id")
        dims = env_spaces(env_id)[:2]
        if dims != (header["obs_dim"], header["act_dim"]):
            raise UsageError(f"{rest} is for obs/act dims {header['obs_dim']}/{header['act_dim']} but {env_id} has "
                             f"{dims[0]}/{dims[1]}; use the policy of this env")
        check_env(env_id)
        # A policy file may name the noise it keeps its return under (rollout_noise; bundled Hopper: 0.05).
        file_noise = header.pop("rollout_noise")
        if args.policy_noise is None and not (file_noise >= 0 and math.isfinite(file_noise)):
            raise UsageError(f"{rest} carries rollout_noise {file_noise}, not a std >= 0; pass --policy-noise "
                             "or write the file again with train_expert.py --rollout-noise")
        policy_noise = file_noise if args.policy_noise is None else args.policy_noise
        data, extra = rollout(env_id, size, seed, act, policy_noise, header["max_action"], f"{role} {spec}")
        extra.update(header, env_id=env_id, seed=seed, policy_noise=policy_noise)
    else:
        raise UsageError(f"unknown source type {scheme!r} in {spec!r}; "
                         "use d4rl, d4rl-v0, minari, npz, random or policy")
    task = task or infer_task(env_id, os.path.basename(rest))
    env_id = env_id or (TASKS[task].env_id if task else None)
    check_env(env_id)
    data = check_dataset(data, spec, labels=scheme == "npz" or "is_expert" in data)
    if not n_rows(data):
        raise UsageError(f"{spec} holds no transitions; pass a source with data")
    if scheme == "npz":  # a file of this format, maybe hand-made: its trajectory flags are checked too
        check_trajectories(data, spec)
    if file is not None:
        info["sha256"] = sha256(file)
    info.update(extra, available=n_rows(data))
    return Source(data, info, env_id, task, ref)


def read_d4rl(path, task=None, medium_expert_split=MEDIUM_EXPERT_SPLIT):
    """A D4RL HDF5 file (v0, v1 or v2), read with h5py only: observations, actions, rewards, terminals
    and, where present, timeouts and next_observations. Nothing else is read (v1/v2 scalar metadata/*
    keys and infos/* are skipped); float64 arrays become float32. A medium-expert file (by name) is
    converted as its two halves (medium_expert_halves), so the row where they meet, whose next
    observation belongs to the other file, is dropped like any file's last row."""
    import h5py

    need_file(path, "D4RL HDF5", "check the path, or use d4rl-v0:NAME to download the paper's files")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("observations", "actions", "rewards", "terminals")
                       if not isinstance(f.get(k), h5py.Dataset)]
            if missing:
                raise UsageError(f"{path} has no {', '.join(repr(k) for k in missing)}; "
                                 "a D4RL file needs observations, actions, rewards and terminals")
            raw = {k: f[k][()] for k in ("observations", "actions", "rewards", "terminals",
                                         "timeouts", "next_observations")
                   if isinstance(f.get(k), h5py.Dataset)}
    except (OSError, ValueError, TypeError) as e:
        raise UsageError(f"cannot read {path} as a D4RL HDF5 file ({one_line(e)}); download it again")
    n = len(raw["rewards"])
    obs, act = raw["observations"], raw["actions"]
    for k, v in raw.items():
        ok = v.ndim == 2 if k in ("observations", "actions", "next_observations") else v.size == n
        if not ok or len(v) != n or (k == "next_observations" and v.shape != obs.shape):
            raise UsageError(f"{path}: '{k}' has shape {v.shape}, expected {n} rows like 'rewards'; check the file")
    if not (np.issubdtype(obs.dtype, np.number) and np.issubdtype(act.dtype, np.number)):
        raise UsageError(f"{path}: observations/actions are not numeric; check the file")
    task = task or infer_task(os.path.basename(path))

    def convert(rows):
        return qlearning_transitions(*(raw[k][rows] for k in ("observations", "actions", "rewards", "terminals")),
                                     timeouts=raw["timeouts"][rows] if "timeouts" in raw else None,
                                     next_observations=raw["next_observations"][rows]
                                     if "next_observations" in raw else None,
                                     max_episode_steps=TASKS[task].limit if task else None)

    info = {"rows": n}  # the file is named by the source's spec and sha256, not by where it lay
    if source_kind(os.path.basename(path)) != "medium-expert":
        return convert(slice(None)), info
    s = medium_expert_split
    if not 0 < s < n - 1:
        raise UsageError(f"{path} has {n:,} rows, cannot split a medium-expert file at row {s:,}; "
                         "pass --medium-expert-split ROWS")
    e_rows, m_rows = medium_expert_halves(raw["rewards"], s)
    info.update(is_expert_rule=f"rows {e_rows.start:,}..{e_rows.stop - 1:,} (higher mean reward) are expert; "
                               f"split at row {s:,}")
    return mix_concat(convert(e_rows), convert(m_rows)), info


def d4rl_v0_file(name, mirror=None):
    """The local path of one of the paper's D4RL v0 files, downloaded once into $D4RL_DATASET_DIR
    (default ~/.d4rl/datasets, D4RL's own cache) from D4RL's server or `mirror` (same layout)."""
    key = name.lower().removesuffix("-v0").replace("-", "_")
    if key not in D4RL_V0:
        raise UsageError(f"unknown D4RL v0 dataset '{name}'; known: {', '.join(sorted(D4RL_V0))}")
    folder = os.path.expanduser(os.environ.get("D4RL_DATASET_DIR", os.path.join("~", ".d4rl", "datasets")))
    path = os.path.join(folder, os.path.basename(D4RL_V0[key]))
    if os.path.isfile(path):
        return path
    url = (mirror or D4RL_URL).rstrip("/") + "/" + D4RL_V0[key]
    hint = (f"download {url} by hand to {path} (or anywhere, then pass d4rl:PATH), "
            "or point --d4rl-mirror / D4RL_MIRROR at a copy")
    try:  # kept only when complete and an HDF5 file
        with atomic_write(path) as out, urllib.request.urlopen(url, timeout=60) as resp:
            total = int(resp.headers.get("Content-Length") or 0)
            progress, done = Progress(f"downloading {url}", total, " bytes"), 0
            while chunk := resp.read(1 << 20):
                out.write(chunk)
                done += len(chunk)
                progress(done)
            if total and done != total:
                raise OSError(f"got {done:,} of {total:,} bytes")
            out.seek(0)
            if out.read(8) != b"\x89HDF\r\n\x1a\n":
                raise OSError("the answer is not an HDF5 file")
    except (OSError, ValueError) as e:  # URLError and HTTPError are OSErrors
        raise UsageError(f"could not download {url} ({one_line(e)}); {hint}")
    return path


def read_minari(dataset_id):
    """A Minari dataset (optional dependency): episodes -> transitions via obs[:-1] / obs[1:],
    terminals from terminations, timeouts from truncations (and at each episode's end)."""
    try:
        import minari
    except ImportError:
        raise UsageError("minari is not installed; pip install 'minari[hdf5,hf]==0.5.4' pillow")
    try:
        ds = minari.load_dataset(dataset_id, download=True)
        parts = []
        for ep in ds.iterate_episodes():
            if not isinstance(ep.observations, np.ndarray) or not isinstance(ep.actions, np.ndarray):
                raise UsageError(f"minari:{dataset_id} has dict or tuple observations/actions; "
                                 "only flat Box spaces fit this format")
            term = np.asarray(ep.terminations, bool)
            parts.append(closed({"observations": ep.observations[:-1], "actions": ep.actions,
                                 "rewards": ep.rewards, "next_observations": ep.observations[1:],
                                 "terminals": term, "timeouts": np.asarray(ep.truncations, bool) & ~term}))
        meta = dict(ds.storage.metadata)
    except UsageError:
        raise
    except Exception as e:  # minari raises many kinds (FileNotFoundError, ValueError, hub errors)
        raise UsageError(f"cannot load minari:{dataset_id} ({one_line(e)}); check the id "
                         "(e.g. mujoco/walker2d/expert-v0) and that downloads need minari[hf]")
    if not parts:
        raise UsageError(f"minari:{dataset_id} holds no episodes; use another dataset")
    env_id = None
    for key in ("eval_env_spec", "env_spec"):
        try:
            env_id = json.loads(meta[key])["id"]
            break
        except (KeyError, TypeError, ValueError):
            continue
    ref = None
    if meta.get("ref_min_score") is not None and meta.get("ref_max_score") is not None:
        ref = (float(meta["ref_min_score"]), float(meta["ref_max_score"]))
    info = {"minari_version": str(meta.get("minari_version")), "episodes": len(parts)}
    return concat(parts), info, env_id, ref


def read_npz(path):
    """A file in this format, e.g. one written earlier or by a user from their own data."""
    need_file(path, ".npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, ValueError (object arrays), OSError
        raise UsageError(f"cannot read {path} as .npz ({one_line(e)}); write it with np.savez_compressed, "
                         "no object arrays")
    try:
        meta = json.loads(str(arrays.pop("metadata")))
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (KeyError, ValueError) as e:
        raise UsageError(f"{path} has no readable 'metadata' ({one_line(e)}); add a 0-d JSON string array "
                         "np.array(json.dumps(meta)) (docs/datasets.md)")
    if meta.get("format") != FORMAT:
        raise UsageError(f"{path}: metadata format is {meta.get('format')!r}, not {FORMAT!r}; see docs/datasets.md")
    ref = (meta["ref_min_score"], meta["ref_max_score"]) if meta.get("ref_max_score") is not None else None
    # The file's own sources go along (a file built from another keeps the provenance of that one's rows)
    info = {"setting": meta.get("setting"), "sources": meta.get("sources")}
    return arrays, {k: v for k, v in info.items() if v is not None}, meta.get("env_id"), ref


def make_env(env_id):
    """gymnasium.make, with gymnasium-robotics registered on demand for the Adroit envs."""
    import gymnasium as gym
    try:
        if env_id.startswith("AdroitHand") and env_id not in gym.envs.registry:
            import gymnasium_robotics
            gym.register_envs(gymnasium_robotics)
        return gym.make(env_id)
    except ImportError:
        raise UsageError(f"env {env_id} needs gymnasium-robotics; pip install 'gymnasium-robotics<=1.4.2'")
    except Exception as e:  # gymnasium.error.NameNotFound and friends
        raise UsageError(f"unknown env {env_id!r} ({one_line(e)}); use a gymnasium id such as Walker2d-v5")


def env_spaces(env_id):
    """(obs_dim, act_dim, action low, action high) of a gymnasium env."""
    env = make_env(env_id)
    env.close()
    return env.observation_space.shape[0], env.action_space.shape[0], env.action_space.low, env.action_space.high


def load_policy(path):
    """A policy-v1 file (torch.load weights_only): returns (header, act) with act(obs) the
    deterministic action max_action * tanh(net((obs - obs_mean) / obs_std)[:act_dim])."""
    import torch
    import torch.nn as nn

    need_file(path, "policy.pt")
    try:
        p = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # pickle errors, RuntimeError, zipfile errors
        raise UsageError(f"cannot read {path} as a policy.pt file ({one_line(e)}); write it with "
                         "experts/train_expert.py or a trainer")
    if not isinstance(p, dict) or p.get("format") != "policy-v1":
        fmt = p.get("format") if isinstance(p, dict) else type(p).__name__
        raise UsageError(f"{path} is not a policy-v1 file (format {fmt!r}); write it with "
                         "experts/train_expert.py or a trainer")
    try:
        obs_dim, act_dim, hidden = int(p["obs_dim"]), int(p["act_dim"]), [int(h) for h in p["hidden"]]
        out = {"tanh": act_dim, "tanh_gaussian": 2 * act_dim}[p["output"]]
        sizes, layers = [obs_dim, *hidden, out], []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        net = nn.Sequential(*layers[:-1])
        net.load_state_dict(p["actor"])
        mean = np.asarray(p["obs_mean"], np.float32).reshape(obs_dim)
        std = np.asarray(p["obs_std"], np.float32).reshape(obs_dim)
        header = {"env_id": str(p["env_id"]), "obs_dim": obs_dim, "act_dim": act_dim,
                  "max_action": float(p["max_action"]), "algo": str(p.get("algo")), "output": p["output"],
                  "rollout_noise": float(p.get("rollout_noise", DEFAULT_POLICY_NOISE))}
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise UsageError(f"{path} is a broken policy-v1 file ({one_line(e)}); write it again")
    # One rollout step = one env step + this small numpy forward (a torch call per step costs more). In
    # float64 with elementwise products, numpy's pairwise row sums and math.tanh: no BLAS call and no SIMD
    # ufunc whose kernel depends on the CPU, so every x86 machine computes the same actions (docs/datasets.md).
    weights = [(m.weight.detach().double().numpy(), m.bias.detach().double().numpy())
               for m in net if isinstance(m, nn.Linear)]
    mean, std = mean.astype(np.float64), std.astype(np.float64)

    def act(obs):
        h = (np.asarray(obs, np.float32).astype(np.float64) - mean) / std
        for j, (w, b) in enumerate(weights):
            h = (w * h).sum(axis=1) + b
            if j < len(weights) - 1:
                h = np.maximum(h, 0.0)
        return np.array([header["max_action"] * math.tanh(x) for x in h[:act_dim]], np.float32)

    return header, act


def rollout(env_id, size, seed, policy=None, noise=0.0, max_action=1.0, label="rollout"):
    """`size` transitions in the gymnasium env: uniform random actions, or `policy(obs)` plus Gaussian
    noise of std noise * max_action, clipped to the action box. Episodes end on termination or
    truncation (terminals = terminated; timeouts = truncated, and the final cut)."""
    env = make_env(env_id)
    low, high = env.action_space.low.astype(np.float32), env.action_space.high.astype(np.float32)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    d = {"observations": np.zeros((size, obs_dim), np.float32), "actions": np.zeros((size, act_dim), np.float32),
         "rewards": np.zeros(size, np.float32), "next_observations": np.zeros((size, obs_dim), np.float32),
         "terminals": np.zeros(size, bool), "timeouts": np.zeros(size, bool)}
    rng = np.random.default_rng(seed)
    progress, episodes, term, trunc = Progress(label, size, " transitions"), 0, True, False
    try:
        obs, _ = env.reset(seed=seed)
        for i in range(size):
            if policy is None:
                a = rng.uniform(low, high).astype(np.float32)
            else:
                a = np.asarray(policy(obs), np.float32)
                if noise > 0:
                    a = a + rng.normal(0.0, noise * max_action, act_dim).astype(np.float32)
                a = np.clip(a, low, high)
            nxt, r, term, trunc, _ = env.step(a)
            d["observations"][i], d["actions"][i], d["rewards"][i], d["next_observations"][i] = obs, a, r, nxt
            d["terminals"][i], d["timeouts"][i] = term, trunc and not term
            if term or trunc:
                obs, _ = env.reset()
                episodes += 1
            else:
                obs = nxt
            if i % 1000 == 999:
                progress(i + 1)
        progress(size)
    finally:
        env.close()
    if not (term or trunc):
        episodes += 1  # the last, cut episode
    return closed(d), {"episodes": episodes}


# ===================================================================================================
# Infrastructure: the format, writing, errors, small helpers, main


class UsageError(Exception):
    """Bad input: main() prints `error: <message>` as one line and exits with 2."""


class ArgumentParser(argparse.ArgumentParser):
    def error(self, message):  # argparse would print the usage block first; keep errors to one line
        raise UsageError(f"{message}; see --help")


def check_dataset(arrays, where, labels=True):
    """A source's arrays of the format with their dtypes (float32, bool), shapes and values checked;
    `labels=False`: without is_expert."""
    keys = FLOAT_KEYS + (BOOL_KEYS if labels else BOOL_KEYS[:2])
    missing = [k for k in keys if k not in arrays]
    if missing:
        raise UsageError(f"{where} has no {', '.join(missing)}; see docs/datasets.md for the format")
    n = len(arrays["rewards"])
    data = {k: np.asarray(arrays[k], np.float32 if k in FLOAT_KEYS else bool) for k in keys}
    for k, v in data.items():
        want = 2 if k in ("observations", "actions", "next_observations") else 1
        if v.ndim != want or len(v) != n:
            raise UsageError(f"{where}: '{k}' has shape {v.shape}; expected {n} rows, {want}-D (docs/datasets.md)")
    if data["observations"].shape != data["next_observations"].shape:
        raise UsageError(f"{where}: observations and next_observations differ in shape; fix the data")
    for k in FLOAT_KEYS:
        if not np.all(np.isfinite(data[k])):
            raise UsageError(f"{where}: '{k}' holds non-finite values (NaN or inf); clean the data first")
    return data


def check_trajectories(data, where):
    """The trajectory semantics of the format (docs/datasets.md): no row both terminal and cut, the last row
    ends its trajectory, and where a row ends nothing the next row starts from its next observation."""
    term, tout = data["terminals"], data["timeouts"]
    both = np.flatnonzero(term & tout)
    if len(both):
        raise UsageError(f"{where}: row {both[0]} is both terminal and timeout; keep one (terminals: the episode "
                         "ended, timeouts: it was cut)")
    if not (term[-1] or tout[-1]):
        raise UsageError(f"{where}: the last row ends no trajectory; set terminals[-1] (it ended) or "
                         "timeouts[-1] (it was cut)")
    ends = term | tout
    gap = np.flatnonzero(~ends[:-1] & np.any(data["observations"][1:] != data["next_observations"][:-1], axis=1))
    if len(gap):
        raise UsageError(f"{where}: row {gap[0]} ends no trajectory, but row {gap[0] + 1} does not start from its "
                         "next_observations; set terminals or timeouts on each trajectory's last row")


def write_dataset(path, data, meta):
    """The arrays of the format and the metadata JSON as one np.savez_compressed file, atomically."""
    with atomic_write(path) as f:
        np.savez_compressed(f, **{k: data[k] for k in FLOAT_KEYS + BOOL_KEYS}, metadata=np.array(json.dumps(meta)))


@contextlib.contextmanager
def atomic_write(path):
    """A temp file in path's folder, renamed to `path` only when the block ends without an error: no
    half-written file remains, also on KeyboardInterrupt. The file gets the mode of any new file (0666
    less the umask), not mkstemp's private 0600, so a class can share one dataset."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "w+b") as f:
            yield f
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def library_versions():
    """Versions of what shapes a rolled-out dataset. A rollout repeats exactly on one machine and
    library set, but a last-bit difference elsewhere (another MuJoCo build, torch picking other CPU
    kernels) grows over a chaotic episode into other episodes; the file records what built it."""
    from importlib.metadata import PackageNotFoundError, version
    out = {"python": sys.version.split()[0]}
    for name in ("numpy", "torch", "gymnasium", "mujoco"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def stats_table(meta):
    """One row in the layout of the paper's Tables 3-4."""
    kind = meta["setting"].split("-")[1] if meta["setting"].startswith("expert-") else "non-expert"
    c = meta["counts"]
    head = ["Task", "Setting", "Total transition", "Expert transition", f"{kind.capitalize()} transition",
            "Averaged reward"]
    row = [meta["task"] or meta["env_id"], meta["setting"], f"{c['total']:,}", f"{c['expert']:,}",
           f"{c['non_expert']:,}", f"{meta['average_reward']:.2f}"]
    width = [max(len(a), len(b)) for a, b in zip(head, row)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(line, width)).rstrip() for line in (head, row))


def describe(path, discount=DISCOUNT):
    """What a dataset file holds, as text: per part (expert / non-expert rows) the transitions, episodes,
    mean episode length, mean normalised return of its complete episodes (ended by a terminal, or as long
    as the part's longest), the action std (mean over dimensions), mean ||a||^2, and the mean discounted
    return sum_t discount^t r_t of its episodes from their first step (the value of following that part's
    behaviour from the start pose: a part that falls late, past ~1 / (1 - discount) steps, is worth almost
    the expert's there);
    then the expert's share of the transitions at the episodes' first START_STEPS steps: every
    evaluation starts there, and a part whose episodes are short (uniform random actions end a hopper
    episode in ~22 steps) owns the start."""
    data, _, _, _ = read_npz(path)
    meta = json.loads(str(np.load(path, allow_pickle=False)["metadata"]))
    data = check_dataset(data, path, labels=True)
    if not n_rows(data):
        raise UsageError(f"{path} holds no transitions; build it again with make_contaminated.py")
    ends = data["terminals"] | data["timeouts"]
    ends[-1] = True
    first = np.concatenate([[0], np.flatnonzero(ends)[:-1] + 1])  # each episode's first row
    length = np.diff(np.concatenate([first, [len(ends)]]))
    step = np.arange(len(ends)) - np.repeat(first, length)  # each row's step within its episode
    returns = np.add.reduceat(data["rewards"].astype(np.float64), first)
    discounted = np.add.reduceat(data["rewards"].astype(np.float64) * discount ** step, first)
    lo, hi = meta.get("ref_min_score"), meta.get("ref_max_score")
    lines = [f"{path}: {meta.get('task') or meta.get('env_id')} ({meta.get('env_id')}), {meta.get('setting')}, "
             f"{n_rows(data):,} transitions",
             f"{'part':<11} {'transitions':>12} {'episodes':>9} {'mean length':>12} {'return (norm.)':>15} "
             f"{'action std':>11} {'mean |a|^2':>11} {f'value at start (gamma {discount:g})':>27}"]
    for name, rows in (("expert", data["is_expert"]), ("non-expert", ~data["is_expert"])):
        if not rows.any():
            continue
        ep = rows[first]  # an episode belongs to the part of its first row (parts meet at a cut)
        done = data["terminals"][first + length - 1] | (length == length[ep].max())
        ret = returns[ep & done]
        norm = f"{100 * (ret.mean() - lo) / (hi - lo):.1f}" if len(ret) and lo is not None else "—"
        act = data["actions"][rows]
        lines.append(f"{name:<11} {int(rows.sum()):>12,} {int(ep.sum()):>9,} {length[ep].mean():>12.1f} {norm:>15} "
                     f"{act.std(axis=0).mean():>11.3f} {(act.astype(np.float64) ** 2).sum(1).mean():>11.3f} "
                     f"{discounted[ep].mean():>27.1f}")
    start = step < START_STEPS
    lines.append(f"expert share of the transitions at episode steps 0-{START_STEPS - 1}: "
                 f"{100 * data['is_expert'][start].mean():.1f} % (of {int(start.sum()):,})")
    return "\n".join(lines)


class Progress:
    """Prints `label: 30% (n/total ...)` to stderr at every 10 % of `total`."""

    def __init__(self, label, total, unit=""):
        self.label, self.total, self.unit, self.shown, self.t0 = label, total, unit, 0, time.time()

    def __call__(self, done):
        tenth = done * 10 // self.total if self.total else 0
        if tenth > self.shown:
            self.shown = tenth
            print(f"{self.label}: {tenth * 10}% ({done:,}/{self.total:,}{self.unit}, "
                  f"{time.time() - self.t0:.0f} s)", file=sys.stderr, flush=True)


def infer_task(*names):
    """The task named in any of `names` (file names, dataset ids, env ids), else None."""
    for name in names:
        for token in re.split(r"[^a-z0-9]+", str(name or "").lower()):
            token = token.removeprefix("adroithand")
            token = TASK_ALIASES.get(token, token)
            if token in TASKS:
                return token
    return None


def source_kind(spec):
    """What a source holds, from its name: medium-expert, expert, medium, random, cloned, human, policy."""
    if spec.startswith("random:"):
        return "random"
    name = os.path.basename(spec.partition(":")[2] or spec).lower().replace("-", "_")
    for kind, words in (("medium-expert", ("medium_expert",)), ("cloned", ("cloned", "bc_combined")),
                        ("expert", ("expert",)), ("medium", ("medium",)), ("random", ("random",)),
                        ("human", ("human",))):
        if any(w in name for w in words):
            return kind
    return "policy" if spec.startswith("policy:") else "custom"


def need_file(path, kind, hint="check the path"):
    """One line for a file argument that is not a file: a folder, or nothing."""
    if os.path.isdir(path):
        raise UsageError(f"{path} is a folder, not a {kind} file; pass the file itself")
    if not os.path.isfile(path):
        raise UsageError(f"no such {'policy ' if kind == 'policy.pt' else ''}file: {path}; {hint}")


def one_line(exc):
    return " ".join(str(exc).split()) or type(exc).__name__


def sha256(path):
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def n_rows(data):
    return len(data["rewards"])


def concat(parts):
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def main(argv=None):
    try:
        args = parse_args(argv)
        if args.describe:
            if not 0 < args.discount <= 1:
                raise UsageError(f"--discount {args.discount} is not a gamma in (0, 1]; pass e.g. --discount 0.99")
            print(describe(args.describe, args.discount))
            return 0
        if not args.out:
            raise UsageError("no --out given; pass --out FILE.npz (or --describe FILE to read one)")
        for flag, value in (("--size", args.size), ("--non-expert-size", args.non_expert_size)):
            if value is not None and value <= 0:
                raise UsageError(f"{flag} {value} is not a positive number of transitions; pass e.g. {flag} 1000000")
        if args.policy_noise is not None and not args.policy_noise >= 0:
            raise UsageError(f"--policy-noise must be >= 0 (a std), got {args.policy_noise}")
        if not args.out.endswith(".npz"):
            raise UsageError(f"--out {args.out} is not a .npz path; give a name ending in .npz")
        if os.path.isdir(args.out) or (os.path.exists(args.out) and not args.force):
            raise UsageError(f"{args.out} exists; pass --force to overwrite it or choose another --out")
        data, meta = build(args)
        write_dataset(args.out, data, meta)
    except UsageError as e:
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted; nothing was written", file=sys.stderr)
        return 130
    print(stats_table(meta))
    print(f"wrote {args.out} ({os.path.getsize(args.out) / 2**20:.1f} MiB; env {meta['env_id']}, "
          f"D4RL ref scores {meta['ref_min_score']:g}..{meta['ref_max_score']:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
