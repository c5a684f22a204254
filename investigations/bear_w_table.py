"""The table of investigations/cr-options: BEAR++ run folders with different --cr-action / --cr-warmup, side by side.

    python investigations/bear_w_table.py investigations/cr-options

Reads each run folder's config.json and progress.csv (every row: the evaluation at that update, and the
means of the update metrics since the row before) and prints one Markdown row per evaluation.
"""
import csv
import json
import os
import sys

COLUMNS = [("eval/normalized_score", "score"), ("bear/alpha", "α"), ("bear/mmd", "MMD"),
           ("bear/mmd_weighted", "E[W·MMD]"), ("cr/weight_mean", "mean W"), ("losses/critic", "TD loss"),
           ("diag/q_expert_mean", "Q expert"), ("diag/q_nonexpert_mean", "Q non-expert"),
           ("diag/divergence_p75_expert", "div. p75 expert"), ("diag/divergence_p75_nonexpert", "div. p75 non-expert")]


def main(folder):
    runs = sorted(d for d in (os.path.join(folder, n) for n in os.listdir(folder))
                  if os.path.isfile(os.path.join(d, "progress.csv")) and os.path.isfile(os.path.join(d, "config.json")))
    if not runs:
        print(f"error: no run folders (config.json + progress.csv) in {folder}", file=sys.stderr)
        return 2
    print("| --cr-action | --cr-warmup | update | phase | " + " | ".join(name for _, name in COLUMNS) + " |")
    print("|---|---|---|---|" + "---|" * len(COLUMNS))
    for run in runs:
        cfg = json.load(open(os.path.join(run, "config.json")))
        for row in csv.DictReader(open(os.path.join(run, "progress.csv"))):
            step = int(row["step"])
            phase = "warm-up" if step <= cfg["warmup_steps"] else "RL"
            cells = [f"{float(row[k]):.3g}" if row.get(k) else "" for k, _ in COLUMNS]
            print(f"| {cfg['cr_action']} | {cfg['cr_warmup']} | {step:,} | {phase} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "investigations/cr-options"))
