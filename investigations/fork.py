"""Fork a td3bc_pp.py or bear_pp.py run at one of its checkpoints with flags changed, and compare the forks with
the run itself over the same updates: an intervention on the run's own state.

    python investigations/fork.py new RUN --checkpoint CKPT --set gp_k=3 [--set NAME=VALUE ...] --out FORK
        [--total-updates N]
    python td3bc_pp.py --resume FORK
    python investigations/fork.py compare RUN FORK [FORK ...] [--md OUT]

new: FORK gets RUN's config.json with the flags changed (NAME as in config.json, e.g. gp_k, gp_lambda, alpha,
cr), its own run_name, runs_dir and total_updates, CKPT as its checkpoint.pt, and fork.json (the run, the
checkpoint's update and sha256, each changed flag's old and new value). --resume then continues from the run's
own weights, optimiser state, RNG and minibatch stream at that update, so the changed flags are the only
difference: a fork that changes nothing repeats the run exactly (tests/test_td3bc_pp.py). seed, dataset and the
run's names are not flags a fork can change (FIXED: the RNG state and the dataset come with the checkpoint).

compare: for the run and each fork, over the evaluations after the fork's update up to the last one all of them
have: the mean normalised score, how many evaluations lie below 60, the episodes below report.py's FAILED_BELOW
(each episode's return normalised with the dataset's reference scores), and the largest drop of the whole curve
up to there (the run's own before the fork) by report.py's FALL_RULE.
"""
import argparse
import hashlib
import json
import math
import os
import shlex
import shutil
import sys
from pathlib import Path

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))  # report.py reads the run folders
import bear_pp as B  # noqa: E402
import report as RR  # noqa: E402
import td3bc_pp as T  # noqa: E402

# Not a fork's to change: the RNG state, the dataset and its normalisation come with the checkpoint; the names,
# the length (--total-updates) and the device (--resume's own flag) are set otherwise.
FIXED = {"seed", "dataset", "dataset_metadata", "normalize_states", "preset", "env_id", "algo", "run_name", "runs_dir",
         "resume", "overwrite", "total_updates", "device"}
LOW_SCORE = 60.0  # an evaluation "low" below this normalised score (the plateaus here are ~90)


def read_config(run):
    try:
        with open(os.path.join(run, "config.json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        raise T.UsageError(f"no readable config.json in '{run}'; pass a td3bc_pp.py or bear_pp.py run folder")


def parse_value(name, text, old):
    """NAME=VALUE's value, of the type the flag has in config.json (bool, int, float, str, or JSON for null)."""
    try:
        if isinstance(old, bool):
            if text.lower() not in ("true", "false"):
                raise ValueError
            return text.lower() == "true"
        if isinstance(old, int):
            return int(text)
        if isinstance(old, float):
            return float(text)
        return text if isinstance(old, str) else json.loads(text)
    except ValueError:
        raise T.UsageError(f"--set {name}={text}: not a {type(old).__name__} like the run's {name}={old!r}")


def new_fork(run, checkpoint, sets, out, total_updates=None):
    """Write the fork folder `out` (see the module docstring); returns fork.json's content."""
    cfg = read_config(run)
    if os.path.exists(out):
        raise T.UsageError(f"'{out}' exists; pass a new folder as --out")
    try:
        ckpt = torch.load(checkpoint, weights_only=True, map_location="cpu")
        step = int(ckpt["step"])
    except Exception as e:
        raise T.UsageError(f"cannot read a checkpoint from '{checkpoint}' ({type(e).__name__}); pass a checkpoint.pt "
                           f"of the run")
    changed = {}
    for item in sets:
        name, eq, text = item.partition("=")
        if not eq or name not in cfg or name in FIXED:
            raise T.UsageError(f"--set {item}: " + ("write NAME=VALUE" if not eq else f"a fork cannot change {name}"
                               if name in FIXED else f"the run's config.json has no flag {name}") + "; NAME is a "
                               "flag as config.json spells it, e.g. gp_k, gp_lambda, alpha, cr")
        changed[name] = [cfg[name], parse_value(name, text, cfg[name])]
    total = cfg["total_updates"] if total_updates is None else total_updates
    if total <= step:
        raise T.UsageError(f"--total-updates {total} is not past the checkpoint's update {step}; pass a larger one")
    trainer = B if "mmd_sigma" in cfg else T  # a flag only bear_pp.py has
    cfg.update({k: v[1] for k, v in changed.items()}, total_updates=total, run_name=os.path.basename(os.path.normpath(out)),
               runs_dir=os.path.dirname(os.path.normpath(out)) or ".")
    args = argparse.Namespace(**{**vars(trainer.parse_args([])), **cfg, "device": "cpu"})
    trainer.check_flags(args)
    cfg["algo"] = trainer.algo_name(args)
    with open(checkpoint, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    info = {"format": "fork-v1", "run": run, "update": step, "checkpoint": checkpoint, "checkpoint_sha256": digest,
            "changed": changed, "resume": f"python {trainer.__name__}.py --resume {shlex.quote(out)}"}
    tmp = f"{os.path.normpath(out)}.{os.getpid()}.tmp"
    try:
        os.makedirs(tmp)
        # the trainers resume with the flags in the checkpoint: the fork's go there
        torch.save(dict(ckpt, config=cfg), os.path.join(tmp, "checkpoint.pt"))
        for name, content in (("config.json", cfg), ("fork.json", info)):
            Path(tmp, name).write_text(json.dumps(content, indent=2) + "\n")
        os.rename(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return info


def window_numbers(rows, lo, hi, after, until):
    """One row of the comparison: rows of progress.csv (report.read_progress), reference scores lo and hi, the
    evaluations with after < step <= until."""
    scored = [r for r in rows if math.isfinite(r.get(RR.SCORE, math.nan)) and r["step"] <= until]
    win = [r for r in scored if r["step"] > after]
    if not win:
        return None
    scores = [r[RR.SCORE] for r in win]
    eps = [100 * (e - lo) / (hi - lo) for r in win for e in r.get(RR.EPISODES, ())]
    _, _, drop = RR.held_levels([int(r["step"]) for r in scored], [r[RR.SCORE] for r in scored])
    return {"evaluations": len(win), "mean": sum(scores) / len(scores), "low": sum(s < LOW_SCORE for s in scores),
            "failed": sum(e < RR.FAILED_BELOW for e in eps), "episodes": len(eps), "drop": drop}


def compare(run, forks):
    """Markdown: one table per fork update, the run and the forks made at that update."""
    def progress(folder):
        rows = RR.read_progress(os.path.join(folder, "progress.csv"))
        if not rows:
            raise T.UsageError(f"'{folder}' has no evaluations in progress.csv yet; resume it first")
        return rows

    meta = read_config(run).get("dataset_metadata") or {}
    if "ref_min_score" not in meta or "ref_max_score" not in meta:
        raise T.UsageError(f"'{run}/config.json' has no reference scores (dataset_metadata ref_min_score, "
                           f"ref_max_score); compare needs them to normalise episodes")
    lo, hi = float(meta["ref_min_score"]), float(meta["ref_max_score"])
    infos = {}
    for f in forks:
        try:
            with open(os.path.join(f, "fork.json")) as fh:
                infos[f] = json.load(fh)
        except (OSError, ValueError):
            raise T.UsageError(f"no readable fork.json in '{f}'; pass folders made by `fork.py new`")
    rows = {f: progress(f) for f in [run, *forks]}
    out = []
    for at in sorted({i["update"] for i in infos.values()}):
        group = [f for f in forks if infos[f]["update"] == at]
        until = int(min(max(r["step"] for r in rows[f]) for f in [run, *group]))
        out += [f"Forked at update {at:,}; evaluations after it up to {until:,}; episodes below "
                f"{RR.FAILED_BELOW:g} of their normalised score; the largest drop of the whole curve by report.py's "
                f"rule ({RR.FALL_RULE}).", "",
                "| run | changed | evaluations | mean score | below 60 | episodes below 50 | largest drop |",
                "|---|---|---|---|---|---|---|"]
        for f in [run, *group]:
            n = window_numbers(rows[f], lo, hi, at, until)
            what = "—" if f == run else ", ".join(f"{k} {a} → {b}" for k, (a, b) in infos[f]["changed"].items()) or "nothing"
            if n is None:
                out.append(f"| `{f}` | {what} | 0 | — | — | — | — |")
                continue
            d = n["drop"]
            drop = "—" if d is None else (f"{d[0]:.1f} ({RR.fmt_steps(d[1])} → {RR.fmt_steps(d[2])})"
                                          + (", **fall**" if d[0] > RR.FALL_POINTS else ""))
            out.append(f"| `{f}` | {what} | {n['evaluations']} | {n['mean']:.1f} | {n['low']} | "
                       f"{n['failed']} of {n['episodes']} | {drop} |")
        out.append("")
    return "\n".join(out)


def main(argv=None):
    p = T.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    n = sub.add_parser("new", help="make a fork folder")
    n.add_argument("run", help="the run folder to fork")
    n.add_argument("--checkpoint", required=True, help="a checkpoint.pt of that run (e.g. one kept from an earlier save)")
    n.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a flag to change (repeatable)")
    n.add_argument("--out", required=True, help="the fork's folder (must not exist)")
    n.add_argument("--total-updates", type=int, default=None, help="default: the run's")
    c = sub.add_parser("compare", help="the run and its forks over the same updates")
    c.add_argument("run")
    c.add_argument("forks", nargs="+")
    c.add_argument("--md", default=None, help="also write the tables here")
    args = p.parse_args(argv)
    if args.command == "new":
        info = new_fork(args.run, args.checkpoint, args.set, args.out, args.total_updates)
        print(f"{args.out}: {args.run} at update {info['update']:,}, "
              + (", ".join(f"{k} {a} → {b}" for k, (a, b) in info["changed"].items()) or "no flag changed")
              + f"; continue it with: {info['resume']}")
    else:
        md = compare(args.run, args.forks)
        print(md)
        if args.md:
            T.atomic_write(args.md, lambda tmp: Path(tmp).write_text(md))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except T.UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
