"""What %BC's and %TD3+BC's reward cut keeps of a contaminated dataset: the expert's and the other rows, in
all and at the episodes' first 10 steps (where every evaluation starts), and the kept non-expert rows' mean
reward and forward speed.

    python investigations/top_percent.py data/walker2d-ER1-1000000.npz:90 data/walker2d-ER3-1000000.npz:70

Each argument is FILE:X, X the --top-percent of the run (the dataset's expert share, docs/results/baselines).
The cut is td3bc_pp.py's (`split_data`): the X % of rows with the highest reward, taken there after the
trainer holds out --diag-size (1,000) expert and 1,000 other rows, so its counts differ from these by
about 0.2 %. The forward speed is qvel[0]: observation index 5 on Hopper-v5, 8 on Walker2d-v5 and
HalfCheetah-v5 (--speed-index to change it).
"""
import argparse

import numpy as np

SPEED_INDEX = {"Hopper-v5": 5, "Walker2d-v5": 8, "HalfCheetah-v5": 8}


def episode_steps(terminals, timeouts):
    """The step index of each row within its episode (rows of one episode are contiguous)."""
    start = np.r_[True, (terminals | timeouts)[:-1]]
    idx = np.arange(len(start))
    return idx - np.maximum.accumulate(np.where(start, idx, 0))


def top_rows(rewards, top_percent):
    """The rows td3bc_pp.py's --top-percent keeps: the X % with the highest reward, ties in file order."""
    keep = np.zeros(len(rewards), bool)
    keep[np.argsort(-rewards, kind="stable")[:max(1, int(round(len(rewards) * top_percent / 100)))]] = True
    return keep


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="FILE:X")
    p.add_argument("--speed-index", type=int, default=None)
    args = p.parse_args(argv)
    for spec in args.files:
        path, x = spec.rsplit(":", 1)
        d = np.load(path, allow_pickle=False)
        meta = str(d["metadata"])
        env = next((e for e in SPEED_INDEX if e in meta), None)
        vi = args.speed_index if args.speed_index is not None else SPEED_INDEX.get(env, 8)
        r, expert = d["rewards"], d["is_expert"]
        keep = top_rows(r, float(x))
        early = episode_steps(d["terminals"], d["timeouts"]) < 10
        other = keep & ~expert
        print(f"{path} top {x} %: kept {keep.sum():,} rows: expert {(keep & expert).sum():,} "
              f"({(keep & expert).sum() / expert.sum():.1%} of the expert's), other {other.sum():,} "
              f"({other.sum() / max(1, (~expert).sum()):.1%} of the others)")
        print(f"  at episode steps 0-9: expert {(keep & expert & early).sum():,} of {(expert & early).sum():,}, "
              f"other {(other & early).sum():,} of {(~expert & early).sum():,}")
        if other.any():
            print(f"  kept other rows: mean reward {r[other].mean():.2f}, forward speed "
                  f"{d['observations'][other, vi].mean():.2f} (the kept expert rows': "
                  f"{d['observations'][keep & expert, vi].mean():.2f})")


if __name__ == "__main__":
    main()
