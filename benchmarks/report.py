"""Report of a benchmarks/reproduce.py study: Table 1 in the paper's form, peaks, verdicts, plots.

    python benchmarks/report.py STUDY [STUDY ...] [--final-evals K] [--md PATH] [--plots DIR]
    python benchmarks/report.py STUDY --export DIR

Reads STUDY/runs/<variant>__<task>-<setting>__s<seed>/{progress.csv, config.json, q_values.npz} and
STUDY/study.json (the manifest reproduce.py writes; without it the report still works, but cannot
state the commands or the hardware) and writes a markdown report (default STUDY/report.md). Several
study folders (e.g. one per machine or per working session, each with other seeds or settings) make
one report; a run name found in two of them is an error. `--export DIR` copies a study's small files
(study.json; each run's config.json, progress.csv, q_values.npz, policy.pt; no checkpoints, logs or
datasets) into DIR, a study folder of its own that this report reads and that is small enough to commit.

- Table 1: D4RL normalised score, mean ± std over the final K evaluations of every seed (default
  K = 10, or all a run has if fewer), pooled over the seeds: the std is the population std of those
  K x seeds evaluation scores (each the mean over that evaluation's episodes);
- the peak of the seed-mean learning curve and the update where it occurred, the seeds found and
  the updates reached, and a verdict per setting (collapse of TD3+BC / BEAR-QL; TD3BC++ / BEAR++
  against the expert score and the baseline), all as measured numbers;
- PNG plots (needs matplotlib, optional: `pip install matplotlib`): learning curves per setting,
  ||grad_a Q|| with and without GP (Fig. 3), divergence p75 on expert vs non-expert states (Fig. 4),
  Q histograms of expert vs non-expert dataset actions (Fig. 6).

Anything missing is shown as "—"; nothing is filled in.
"""
import argparse
import csv
import dataclasses
import json
import math
import os
import re
import shlex
import shutil
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import reproduce as R  # noqa: E402  (variants, paths, dataset names: one definition for both tools)

DASH = "—"
RUN_RE = re.compile(r"^(?P<variant>.+?)__(?P<task>[^-_]+)-(?P<setting>.+)__s(?P<seed>\d+)$")
TASK_ORDER = ["walker2d", "hopper", "halfcheetah", "door", "hammer", "pen", "relocate"]
SCORE = "eval/normalized_score"
# (baseline, its ++ version) pairs the verdicts compare.
PAIRS = [("td3bc", "td3bc_pp"), ("bear_ql", "bear_pp")]
COLORS = {"bc": "#7f7f7f", "td3bc": "#d62728", "td3bc_gp": "#ff7f0e", "td3bc_cr": "#9467bd",
          "td3bc_pp": "#1f77b4", "bear_ql": "#8c564b", "bear_pp": "#2ca02c"}


@dataclasses.dataclass
class RunData:
    name: str
    variant: str
    task: str
    setting: str
    seed: int
    path: str
    rows: list  # progress.csv rows, values as floats (nan where empty)
    config: dict  # config.json, or None
    done: bool  # policy.pt exists

    def series(self, key):
        """(steps, values) of one CSV column, finite values only."""
        pts = [(r["step"], r.get(key, math.nan)) for r in self.rows]
        pts = [(s, v) for s, v in pts if math.isfinite(s) and math.isfinite(v)]
        return [int(s) for s, _ in pts], [v for _, v in pts]

    @property
    def updates(self):
        steps = [r["step"] for r in self.rows if math.isfinite(r["step"])]
        return int(max(steps)) if steps else 0


# ----------------------------------------------------------------------------------------------
# Reading a study
# ----------------------------------------------------------------------------------------------
def _float(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def read_progress(path):
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        rows = [{k: _float(v) for k, v in row.items() if k is not None} for row in csv.DictReader(f)]
    return [r for r in rows if math.isfinite(r.get("step", math.nan))]


def read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def load_runs(study):
    """Every run folder of the study whose name follows reproduce.py's pattern."""
    runs, skipped = [], []
    root = os.path.join(study, "runs")
    for name in sorted(os.listdir(root)) if os.path.isdir(root) else []:
        path = os.path.join(root, name)
        m = RUN_RE.match(name)
        if not os.path.isdir(path):
            continue
        if not m or m["variant"] not in R.VARIANTS:
            skipped.append(name)
            continue
        runs.append(RunData(name, m["variant"], m["task"], m["setting"], int(m["seed"]), path,
                            read_progress(os.path.join(path, "progress.csv")),
                            read_json(os.path.join(path, "config.json")),
                            os.path.isfile(os.path.join(path, "policy.pt"))))
    return runs, skipped


def setting_key(setting):
    """Paper order: expert only, expert-medium, then ER by the random share; other names last."""
    if setting.upper() == "EM":
        return (0, 0.05, setting)
    try:
        _, _, ratio = R.parse_dataset("x:" + setting)
        return (0, ratio, setting)
    except R.UsageError:
        return (1, 0.0, setting)


def task_key(task):
    return (TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER), task)


# ----------------------------------------------------------------------------------------------
# Numbers
# ----------------------------------------------------------------------------------------------
def mean_std(values):
    """Mean and population std (numpy's default, ddof = 0)."""
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / len(values))


def final_scores(runs, k):
    """The final k finite normalised scores of every run (all of them where a run has fewer)."""
    out = []
    for r in runs:
        out += r.series(SCORE)[1][-k:]
    return out


def curve(runs, key):
    """Seed statistics per update: (steps, mean, min, max) over the runs that have a finite value there."""
    by_step = {}
    for r in runs:
        for s, v in zip(*r.series(key)):
            by_step.setdefault(s, []).append(v)
    steps = sorted(by_step)
    return (steps, [sum(by_step[s]) / len(by_step[s]) for s in steps],
            [min(by_step[s]) for s in steps], [max(by_step[s]) for s in steps])


@dataclasses.dataclass
class Cell:
    runs: list
    mean: float = None
    std: float = None
    n_values: int = 0
    peak: float = None
    peak_step: int = None

    @property
    def seeds(self):
        return sorted(r.seed for r in self.runs if r.series(SCORE)[0])


def make_cell(runs, k):
    cell = Cell(runs)
    values = final_scores(runs, k)
    if values:
        cell.mean, cell.std = mean_std(values)
        cell.n_values = len(values)
        steps, mean, _, _ = curve(runs, SCORE)
        i = max(range(len(mean)), key=lambda j: (mean[j], -j))  # first maximum
        cell.peak, cell.peak_step = mean[i], steps[i]
    return cell


def fmt_steps(n):
    if n is None:
        return DASH
    return f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def fmt_score(cell):
    return DASH if cell is None or cell.mean is None else f"{cell.mean:.1f} ± {cell.std:.1f}"


def fmt_peak(cell):
    return DASH if cell is None or cell.peak is None else f"{cell.peak:.1f} @ {fmt_steps(cell.peak_step)}"


def fmt_runs(cell):
    if cell is None or not cell.runs:
        return DASH
    ups = sorted({r.updates for r in cell.runs})
    reach = fmt_steps(ups[0]) if len(ups) == 1 else f"{fmt_steps(ups[0])}–{fmt_steps(ups[-1])}"
    done = sum(r.done for r in cell.runs)
    left = len(cell.runs) - done
    return f"{len(cell.seeds)} · {reach}" + (f" ({left} unfinished)" if left else "")


# ----------------------------------------------------------------------------------------------
# The expert score a ++ variant is measured against
# ----------------------------------------------------------------------------------------------
def _policy_score(path):
    """eval_normalized stored in a policy-v1 file by experts/train_expert.py, else None."""
    try:
        import torch
        pol = torch.load(path, weights_only=True, map_location="cpu")
        value = float(pol["eval_normalized"])
        return value if math.isfinite(value) else None
    except Exception:
        return None


def _dataset_expert_score(path, ref_min, ref_max):
    """Mean normalised return of the complete expert episodes of a dataset file: episodes end at a
    terminal or timeout; one that ends on a timeout before the longest episode length is a cut
    (where the expert part or the file ends) and is left out. Returns (score, n_episodes) or None."""
    try:
        import numpy as np
        with np.load(path, allow_pickle=False) as z:
            rew, term, tout, exp = z["rewards"], z["terminals"], z["timeouts"], z["is_expert"]
    except Exception:
        return None
    ends = np.flatnonzero(term | tout).tolist()
    if not ends or ends[-1] != len(rew) - 1:
        ends.append(len(rew) - 1)
    episodes, start = [], 0
    for end in ends:
        if exp[start:end + 1].all():
            episodes.append((end + 1 - start, bool(term[end]), float(rew[start:end + 1].sum(dtype=np.float64))))
        start = end + 1
    if not episodes:
        return None
    longest = max(n for n, _, _ in episodes)
    complete = [ret for n, t, ret in episodes if t or n == longest]
    return 100 * (sum(complete) / len(complete) - ref_min) / (ref_max - ref_min), len(complete)


def expert_reference(task, runs, overrides):
    """(score, where it comes from) or (None, why not): --expert-score, else the expert policy's own
    evaluation (eval_normalized in its policy file), else the dataset's expert episodes."""
    if task in overrides:
        return overrides[task], "given with --expert-score"
    configs = [r.config for r in sorted(runs, key=lambda r: r.name) if r.config]
    for cfg in configs:
        for src in (cfg.get("dataset_metadata") or {}).get("sources") or []:
            spec = str(src.get("spec", ""))
            if src.get("role") == "expert" and spec.startswith("policy:"):
                path = R.abs_path(spec[len("policy:"):])
                score = _policy_score(path) if os.path.isfile(path) else None
                if score is not None:
                    return score, f"the expert policy's own evaluation (eval_normalized in {R.cmd_path(path)})"
    for cfg in configs:
        meta = cfg.get("dataset_metadata") or {}
        path = R.abs_path(str(cfg.get("dataset", "")))
        if cfg.get("dataset") and os.path.isfile(path) and "ref_min_score" in meta:
            got = _dataset_expert_score(path, float(meta["ref_min_score"]), float(meta["ref_max_score"]))
            if got:
                return got[0], f"the {got[1]} complete expert episodes of {R.cmd_path(path)}"
    return None, ("no expert score found (no expert policy file with eval_normalized, no dataset file); "
                  "pass --expert-score TASK=SCORE")


def verdicts(row, cells, expert):
    """Measured facts for one setting: baseline collapse (final < 50 % of peak) and ++ vs the expert
    score (within 10 points) and vs the baseline."""
    out = []
    for base, plus in PAIRS:
        b, p = cells.get(base), cells.get(plus)
        if (b is None or b.mean is None) and (p is None or p.mean is None):
            continue
        bn, pn = R.VARIANTS[base].name, R.VARIANTS[plus].name
        parts = []
        if b is None or b.mean is None:
            parts.append(f"{bn}: no evaluations")
        elif b.peak <= 0:
            parts.append(f"{bn} final {fmt_score(b)}, peak {b.peak:.1f} at update {fmt_steps(b.peak_step)}: "
                         f"peak ≤ 0, so the 50 %-of-peak collapse test does not apply")
        else:
            frac = b.mean / b.peak
            parts.append(f"{bn} final {fmt_score(b)} vs. peak {b.peak:.1f} at update {fmt_steps(b.peak_step)}: "
                         f"final = {100 * frac:.0f} % of peak → "
                         + ("**collapse** (final below 50 % of peak)" if frac < 0.5 else
                            "no collapse (final ≥ 50 % of peak)"))
        if p is None or p.mean is None:
            parts.append(f"{pn}: no evaluations")
        else:
            text = f"{pn} final {fmt_score(p)}"
            if expert[0] is None:
                text += f"; expert score unknown ({expert[1]})"
            else:
                d = p.mean - expert[0]
                where = "within 10 points of it" if abs(d) <= 10 else ("more than 10 points above it" if d > 0 else
                                                                       "more than 10 points below it")
                text += (f": {abs(d):.1f} points {'above' if d >= 0 else 'below'} the expert score {expert[0]:.1f} "
                         f"({expert[1]}) → **{where}**")
            if b is not None and b.mean is not None:
                d = p.mean - b.mean
                text += (f"; {d:.1f} points **above** {bn}" if d > 0 else
                         f"; {-d:.1f} points below {bn}" if d < 0 else f"; equal to {bn}")
            parts.append(text)
        out.append(". ".join(parts) + ".")
    return out


# ----------------------------------------------------------------------------------------------
# Plots (matplotlib optional)
# ----------------------------------------------------------------------------------------------
def have_matplotlib():
    import importlib
    try:
        return importlib.import_module("matplotlib") is not None
    except ImportError:
        return False


def _present(cells, slugs):
    return [s for s in slugs if s in cells and any(r.rows for r in cells[s].runs)]


def plot_all(rows, cells_by_row, experts, plot_dir, hist_rows=None):
    """Write the PNGs; returns [(title, path, caption)]. hist_rows: the settings of the Q histograms
    (default: one, the largest random share with both runs)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FuncFormatter

    os.makedirs(plot_dir, exist_ok=True)
    made = []

    def save(fig, name, title, caption):
        path = os.path.join(plot_dir, name)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        made.append((title, path, caption))

    for row in rows:
        key, cells = f"{row[0]}-{row[1]}", cells_by_row[row]
        # learning curves
        slugs = _present(cells, list(R.VARIANTS))
        if slugs:
            fig, ax = plt.subplots(figsize=(7, 4.2))
            for s in slugs:
                steps, mean, lo, hi = curve(cells[s].runs, SCORE)
                if not steps:
                    continue
                ax.plot(steps, mean, color=COLORS[s], label=f"{R.VARIANTS[s].name} ({len(cells[s].seeds)} seeds)")
                ax.fill_between(steps, lo, hi, color=COLORS[s], alpha=0.15, linewidth=0)
            if experts[row][0] is not None:
                ax.axhline(experts[row][0], color="k", linestyle=":", linewidth=1, label="expert score")
            ax.set(xlabel="update", ylabel="normalised score",
                   title=f"{row[0]} {row[1]}: mean over seeds, min–max shaded")
            ax.legend(fontsize=8)
            save(fig, f"curves_{key}.png", f"Learning curves, {row[0]} {row[1]}",
                 "normalised score per evaluation; line: mean over seeds, band: min–max over seeds")
        # Fig. 3: ||grad_a Q|| with and without GP
        families = [f for f in (_present(cells, ["td3bc", "td3bc_gp", "td3bc_cr", "td3bc_pp"]),
                                _present(cells, ["bear_ql", "bear_pp"])) if f]
        metrics = [("diag/grad_norm_policy_nonexpert", "-", "non-expert states, at π(s)"),
                   ("diag/grad_norm_policy_expert", "--", "expert states, at π(s)"),
                   ("gp/grad_norm_mean", ":", "GP pairs (random a)")]
        _draw_metrics(plt, families, cells, metrics, f"gradnorm_{key}.png", "‖∇ₐQ‖", save,
                      f"‖∇ₐQ‖ with and without GP (Fig. 3), {row[0]} {row[1]}",
                      "mean over seeds; log scale; gp/grad_norm_mean only where GP is on")
        # Fig. 4: divergence p75, expert vs non-expert states
        families = [f for f in (_present(cells, ["td3bc", "td3bc_pp"]), _present(cells, ["bear_ql", "bear_pp"])) if f]
        metrics = [("diag/divergence_p75_nonexpert", "-", "non-expert states"),
                   ("diag/divergence_p75_expert", "--", "expert states")]
        _draw_metrics(plt, families, cells, metrics, f"divergence_{key}.png", "divergence p75 of ‖π(s) − a‖²",
                      save,
                      f"Divergence on expert vs non-expert states (Fig. 4), {row[0]} {row[1]}",
                      "75th percentile of ‖π(s) − a‖² on held-out transitions; mean over seeds; log scale")

    # Fig. 6: Q histograms, without vs with GP, on one setting each
    for pick in [_hist_choice(rows, cells_by_row, r) for r in (hist_rows or [None])]:
        if not pick:
            continue
        row, pair = pick
        fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
        for col, slug in enumerate(pair):
            run = min((r for r in cells_by_row[row][slug].runs if _q_file(r)), key=lambda r: r.seed)
            with np.load(_q_file(run), allow_pickle=False) as z:
                qe, qn, steps = z["q_expert"], z["q_nonexpert"], z["step"]
            ax = axes[0, col]
            both = np.concatenate([qe[-1], qn[-1]])
            bins = np.linspace(both.min(), both.max(), 41) if both.max() > both.min() else 40
            ax.hist(qn[-1], bins=bins, color="#d62728", alpha=0.45, label=f"non-expert actions ({qn.shape[1]})")
            ax.hist(qe[-1], bins=bins, color="#1f77b4", alpha=0.8, histtype="step", linewidth=1.8,
                    label=f"expert actions ({qe.shape[1]})")
            ax.set(title=f"{R.VARIANTS[slug].name}, seed {run.seed}, update {fmt_steps(int(steps[-1]))}",
                   xlabel="Q(s, a) of held-out dataset actions", ylabel="count")
            ax.legend(fontsize=8)
            ax = axes[1, col]
            for key, color, label in (("diag/q_expert_mean", "#1f77b4", "expert"),
                                      ("diag/q_nonexpert_mean", "#d62728", "non-expert")):
                st, mean, lo, hi = curve(cells_by_row[row][slug].runs, key)
                if st:
                    ax.plot(st, mean, color=color, label=f"mean Q, {label} actions")
                    ax.fill_between(st, lo, hi, color=color, alpha=0.15, linewidth=0)
            ax.set(xlabel="update", ylabel="mean Q (seeds: min–max)")
            ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: fmt_steps(int(x))))  # 150k, not 150000
            ax.legend(fontsize=8)
        save(fig, qhist_name(row),
             f"Q values of expert vs non-expert actions (Fig. 6), {row[0]} {row[1]}",
             f"top: histograms at the final evaluation ({R.VARIANTS[pair[0]].name} without GP, "
             f"{R.VARIANTS[pair[1]].name} with GP); bottom: mean Q over training")
    return made


def _draw_metrics(plt, families, cells, metrics, name, ylabel, save, title, caption):
    drawn = False
    if not families:
        return False
    fig, axes = plt.subplots(1, len(families), figsize=(6.5 * len(families), 4.2), squeeze=False)
    for ax, fam in zip(axes[0], families):
        for s in fam:
            for key, style, label in metrics:
                steps, mean, _, _ = curve(cells[s].runs, key)
                pts = [(x, y) for x, y in zip(steps, mean) if y > 0]
                if pts:
                    ax.plot(*zip(*pts), linestyle=style, color=COLORS[s], label=f"{R.VARIANTS[s].name}: {label}")
                    drawn = True
        ax.set(xlabel="update", ylabel=ylabel)
        ax.set_yscale("log")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    if drawn:
        fig.suptitle(title, fontsize=10)
        save(fig, name, title, caption)
    else:
        plt.close(fig)
    return drawn


def qhist_name(row):
    return f"qhist_{row[0]}-{row[1]}.png"


def _q_file(run):
    path = os.path.join(run.path, "q_values.npz")
    if not os.path.isfile(path):
        return None
    try:
        import numpy as np
        with np.load(path, allow_pickle=False) as z:
            ok = all(k in z.files for k in ("step", "q_expert", "q_nonexpert")) and len(z["step"]) > 0 \
                and z["q_expert"].ndim == 2 and z["q_expert"].shape[1] > 0 and z["q_nonexpert"].shape[1] > 0
    except Exception:
        return None
    return path if ok else None


def _hist_choice(rows, cells_by_row, wanted=None):
    """(row, (without-GP variant, with-GP variant)): the requested row, else the row with the largest
    non-expert share that has both. Pairs: TD3+BC vs TD3+BC+GP (else TD3BC++), BEAR-QL vs BEAR++."""
    def pair(cells):
        has = lambda s: s in cells and any(_q_file(r) for r in cells[s].runs)  # noqa: E731
        for base, gps in (("td3bc", ("td3bc_gp", "td3bc_pp")), ("bear_ql", ("bear_pp",))):
            if has(base):
                for g in gps:
                    if has(g):
                        return base, g
        return None

    candidates = [r for r in rows if (wanted is None or r == wanted) and pair(cells_by_row[r])]
    if not candidates:
        return None
    row = candidates[0] if wanted else max(candidates, key=lambda r: (setting_key(r[1]), -rows.index(r)))
    return row, pair(cells_by_row[row])


# ----------------------------------------------------------------------------------------------
# The markdown
# ----------------------------------------------------------------------------------------------
def table(header, body):
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return "\n".join(lines + ["| " + " | ".join(map(str, r)) + " |" for r in body])


def scale_lines(manifest, runs):
    out = []
    keys = [("total_updates", "updates per run"), ("eval_every", "evaluation every (updates)"),
            ("eval_episodes", "episodes per evaluation"), ("save_every", "checkpoint every (updates)")]
    seen = {k: sorted({r.config.get(k) for r in runs if r.config and r.config.get(k) is not None}) for k, _ in keys}
    if manifest and manifest.get("scale"):
        sc = manifest["scale"]
        built = [d["key"] for d in manifest.get("datasets", []) if d.get("build_command")]
        data = (f"datasets {', '.join(built)} built with N = {sc.get('dataset_size'):,} expert-dataset transitions "
                f"(make_contaminated.py --size; paper: ≈ 1M D4RL transitions)" if built else "prebuilt dataset files")
        out.append(f"- requested (study.json): {sc.get('updates'):,} updates per run (paper: 1,000,000), evaluation "
                   f"every {sc.get('eval_every'):,} updates over {sc.get('eval_episodes')} episodes "
                   f"(paper: 5,000 / 10), "
                   f"checkpoints every {sc.get('save_every'):,}; {data}; "
                   f"seeds {' '.join(map(str, manifest.get('seeds', [])))} (paper: 5)")
    for k, label in keys:
        if seen[k]:
            out.append(f"- {label}, from the runs' config.json: {', '.join(f'{v:,}' for v in seen[k])}")
    counts = {}
    for r in runs:
        c = ((r.config or {}).get("dataset_metadata") or {}).get("counts")
        if c:
            counts.setdefault(f"{r.task} {r.setting}", c)
    for key, c in sorted(counts.items()):
        out.append(f"- dataset {key}: {c.get('total', DASH):,} transitions ({c.get('expert', DASH):,} expert, "
                   f"{c.get('non_expert', DASH):,} non-expert), from its metadata")
    return out or [f"- {DASH} (no study.json and no config.json found)"]


def hardware_lines(manifest):
    hw = (manifest or {}).get("hardware")
    if not hw:
        return [f"- {DASH} (no study.json)"]
    return [f"- CPU: {hw.get('cpu_model') or DASH}, {hw.get('cpu_cores') or DASH} cores; "
            f"GPU: {hw.get('gpu') or 'none'}",
            f"- {hw.get('platform') or DASH}; Python {hw.get('python') or DASH}; torch {hw.get('torch') or DASH}",
            f"- {hw.get('jobs') or DASH} runs in parallel, {hw.get('threads_per_run') or DASH} torch thread each"]


def _run_folder(study, rec):
    """A manifest run's folder, found inside its study folder (so that a moved or exported study works)."""
    return os.path.join(study, "runs", rec.get("name") or os.path.basename(rec.get("run_dir", "")))


def timing_lines(study, manifest):
    """Wall clock per finished run, by variant, from study.json (summed over the invocations that ran
    it; a resumed run also counts the updates it redid since its last checkpoint)."""
    by = {}
    for r in (manifest or {}).get("runs", []):
        if r.get("wall_s_total") and os.path.isfile(os.path.join(_run_folder(study, r), "policy.pt")):
            by.setdefault(r["variant"], []).append(r)
    out = []
    for slug in (s for s in R.VARIANTS if s in by):
        walls = [r["wall_s_total"] for r in by[slug]]
        ups = []
        for r in by[slug]:
            cfg = read_json(os.path.join(_run_folder(study, r), "config.json")) or {}
            if cfg.get("total_updates"):
                ups.append(cfg["total_updates"] / r["wall_s_total"])
        mean = sum(walls) / len(walls)
        took = f"{mean:.0f} s" if mean < 120 else f"{mean / 60:.0f} min" if mean < 7200 else f"{mean / 3600:.1f} h"
        out.append(f"- {R.VARIANTS[slug].name}: {len(walls)} finished run(s), {took} per run on average"
                   + (f" ({sum(ups) / len(ups):.0f} updates/s, evaluations included)" if ups else ""))
    return out or [f"- {DASH} (no finished run with a recorded wall clock)"]


def command_lines(manifest, rows):
    if not manifest:
        return [f"{DASH} (no study.json: the commands are not known)"]
    out = ["The whole study (rerunning it resumes unfinished runs and skips finished ones):", "",
           "```bash", manifest.get("command", DASH), "```", "",
           "Each row's commands, run in the repository root (`python` = the interpreter that ran the study):", ""]
    datasets = {(d["task"], d["setting"]): d for d in manifest.get("datasets", [])}
    runs = manifest.get("runs", [])
    for row in rows:
        d = datasets.get(row)
        lines = []
        if d and d.get("build_command"):
            lines.append(f"{d['build_command']}   # dataset (built once)")
        elif d:
            lines.append(f"# dataset: prebuilt file {d.get('path')}")
        lines += [r["command"] for r in runs if (r["task"], r["setting"]) == row]
        out += [f"<details><summary>{row[0]} {row[1]}: {len(lines) - 1 if d else len(lines)} run command(s)</summary>",
                "", "```bash", *(lines or [DASH]), "```", "", "</details>", ""]
    out.append("A run interrupted after its first checkpoint continues with "
               "`python <trainer> --resume <run_dir>` (reproduce.py does this by itself).")
    return out


def load_studies(studies):
    """[(study folder, manifest or None)], all runs, notes. A run name in two studies is an error."""
    folders, runs, notes, seen = [], [], [], {}
    for study in studies:
        study = os.path.abspath(study)
        if study in (f for f, _ in folders):
            continue
        found, skipped = load_runs(study)
        notes += [f"ignored folder {R.cmd_path(os.path.join(study, 'runs', n))} "
                  f"(not a <variant>__<task>-<setting>__s<seed> run)" for n in skipped]
        for r in found:
            if r.name in seen:
                raise R.UsageError(f"run {r.name} is in both {R.cmd_path(seen[r.name])} and {R.cmd_path(study)}; "
                                   f"pass each run once (remove or rename one of them)")
            seen[r.name] = study
        folders.append((study, read_json(os.path.join(study, "study.json"))))
        runs += found
    return folders, runs, notes


def _in_study(run, study):
    return os.path.dirname(os.path.dirname(run.path)) == study


def per_study(folders, lines):
    """lines(study, manifest) for each study; with several, each block is headed by its folder."""
    if len(folders) == 1:
        return lines(*folders[0])
    out = []
    for study, manifest in folders:
        out += [f"**{R.cmd_path(study)}**", "", *lines(study, manifest), ""]
    return out


def build_report(study, final_evals=10, md_path=None, plot_dir=None, expert_scores=None, hist_rows=None,
                 plots=True, preamble=None, command=None):
    """Write the markdown report (and the plots); returns (markdown text, [png paths], notes).
    command: the command line to print as the report's origin (default: the folders and --final-evals).
    study: a study folder, or a list of them (one report over all their runs).
    preamble: markdown put before the report (a results page's own text), separated by a rule."""
    studies = [study] if isinstance(study, (str, os.PathLike)) else list(study)
    folders, runs, notes = load_studies(studies)
    first = folders[0][0]
    md_path = os.path.abspath(md_path or os.path.join(first, "report.md"))
    plot_dir = os.path.abspath(plot_dir or os.path.join(first, "plots"))
    manifests = [m for _, m in folders if m]

    variants = [v["slug"] for m in manifests for v in m.get("variants", []) if v.get("slug") in R.VARIANTS]
    variants = [s for s in R.VARIANTS if s in set(variants) | {r.variant for r in runs}]
    row_set = {(d["task"], d["setting"]) for m in manifests for d in m.get("datasets", [])}
    row_set |= {(r.task, r.setting) for r in runs}
    rows = sorted(row_set, key=lambda r: (task_key(r[0]), setting_key(r[1])))
    cells_by_row, experts = {}, {}
    for row in rows:
        cells_by_row[row] = {s: make_cell([r for r in runs if (r.task, r.setting, r.variant) == (*row, s)], final_evals)
                             for s in variants if any((r.task, r.setting, r.variant) == (*row, s) for r in runs)}
        experts[row] = expert_reference(row[0], [r for r in runs if (r.task, r.setting) == row], expert_scores or {})

    def study_rows(study, manifest):
        have = {(d["task"], d["setting"]) for d in (manifest or {}).get("datasets", [])}
        have |= {(r.task, r.setting) for r in runs if _in_study(r, study)}
        return [r for r in rows if r in have]

    names_of = " ".join(R.cmd_path(f) for f, _ in folders)
    names = [R.VARIANTS[s].name for s in variants]
    md = [f"# Study report: {', '.join(R.cmd_path(f) for f, _ in folders)}", "",
          "Reproduction of Gao et al. (2022), *Robust Offline RL with Gradient Penalty and Constraint Relaxation*, "
          "Table 1 and Figures 3–6, on this study's datasets. Written by "
          f"`{command or f'python benchmarks/report.py {names_of} --final-evals {final_evals}'}` "
          f"on {time.strftime('%Y-%m-%d %H:%M')}.", "",
          "## Scale", "", *per_study(folders, lambda f, m: scale_lines(m, [r for r in runs if _in_study(r, f)])),
          "- score: D4RL normalised score 100·(R − min)/(max − min); mean ± std over the final "
          f"K = {final_evals} "
          "evaluations of every seed (all of a run's evaluations where it has fewer), pooled over the seeds; std = "
          "population std of those evaluation scores, each the mean over that evaluation's episodes (the paper pools "
          "the final 10 evaluations × 10 episodes × 5 seeds at 1M updates)", "",
          "## Hardware and timings", "",
          *per_study(folders, lambda f, m: [*hardware_lines(m), *timing_lines(f, m)]), ""]
    md += ["## Table 1: normalised score", "",
           table(["Task", "Setting", *names], [[t, s, *(fmt_score(cells_by_row[(t, s)].get(v)) for v in variants)]
                                               for t, s in rows]), "",
           f"{DASH}: no run, or no evaluation yet.", "",
           "## Peak score and the update where it occurred", "",
           "Maximum over updates of the mean over seeds (seeds that reached that update); a final score far below "
           "the peak is the paper's collapse after good performance.", "",
           table(["Task", "Setting", *names], [[t, s, *(fmt_peak(cells_by_row[(t, s)].get(v)) for v in variants)]
                                               for t, s in rows]), "",
           "## Runs found: seeds with evaluations · updates reached", "",
           table(["Task", "Setting", *names], [[t, s, *(fmt_runs(cells_by_row[(t, s)].get(v)) for v in variants)]
                                               for t, s in rows]), "",
           "## Verdicts (measured)", ""]
    for row in rows:
        cells = cells_by_row[row]
        facts = verdicts(row, cells, experts[row])
        seeds = ", ".join(f"{R.VARIANTS[s].name} {len(c.seeds)}" for s, c in cells.items()) or "0"
        ups = sorted({r.updates for c in cells.values() for r in c.runs})
        head = f"- **{row[0]} {row[1]}** (seeds: {seeds}; updates reached: up to {fmt_steps(ups[-1]) if ups else 0})"
        md.append(f"{head}: " + (" ".join(facts) if facts else
                                 f"{DASH} (neither TD3+BC/TD3BC++ nor BEAR-QL/BEAR++ evaluated)"))
    md.append("")

    md += ["## Figures", ""]
    pngs = []
    if not plots:
        md.append("Plots not requested.")
    elif not have_matplotlib():
        msg = ("Plots not drawn: matplotlib is not installed. `pip install matplotlib`, then run "
               f"`python benchmarks/report.py {names_of}` again.")
        md.append(msg)
        notes.append(msg)
    else:
        made = plot_all(rows, cells_by_row, experts, plot_dir, hist_rows)
        drawn = {os.path.basename(path) for _, path, _ in made}
        for task, setting in hist_rows or []:
            if qhist_name((task, setting)) not in drawn:
                notes.append(f"no Q histogram for {task} {setting}: it needs q_values.npz of a TD3+BC run and a "
                             "TD3+BC+GP or TD3BC++ run (or BEAR-QL and BEAR++) of that setting; drop that "
                             "--hist-setting or run them")
        for title, path, caption in made:
            rel = os.path.relpath(path, os.path.dirname(md_path))
            md += [f"### {title}", "", f"![{title}]({rel})", "", caption + ".", ""]
            pngs.append(path)
        if not made:
            md.append(f"{DASH} (no data to plot)")
    md += ["", "## Commands", "", *per_study(folders, lambda f, m: command_lines(m, study_rows(f, m))), ""]
    text = "\n".join(md)
    if preamble:
        text = preamble.rstrip() + "\n\n---\n\n" + text
    os.makedirs(os.path.dirname(md_path), exist_ok=True)
    tmp = f"{md_path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, md_path)
    return text, pngs, notes


EXPORT_FILES = ("config.json", "progress.csv", "q_values.npz", "policy.pt")


def export_study(study, dest):
    """Copy study.json and each run's EXPORT_FILES into dest (which must not exist yet, or be empty):
    a study folder of its own, without the checkpoints, logs and datasets. Returns the bytes copied."""
    study, dest = os.path.abspath(study), os.path.abspath(dest)
    if os.path.exists(dest) and (not os.path.isdir(dest) or os.listdir(dest)):
        raise R.UsageError(f"--export {R.cmd_path(dest)} exists and is not empty; pass a new folder or remove it")
    runs, _ = load_runs(study)
    if not runs:
        raise R.UsageError(f"no runs in {R.cmd_path(study)}; pass the --out of benchmarks/reproduce.py")
    tmp = f"{dest}.{os.getpid()}.tmp"  # copied whole, then renamed: no half-written export
    shutil.rmtree(tmp, ignore_errors=True)
    size = 0
    try:
        for run in runs:
            os.makedirs(os.path.join(tmp, "runs", run.name))
            for name in EXPORT_FILES:
                src = os.path.join(run.path, name)
                if os.path.isfile(src):
                    shutil.copy2(src, os.path.join(tmp, "runs", run.name, name))
                    size += os.path.getsize(src)
        if os.path.isfile(os.path.join(study, "study.json")):
            shutil.copy2(os.path.join(study, "study.json"), os.path.join(tmp, "study.json"))
            size += os.path.getsize(os.path.join(study, "study.json"))
        if os.path.isdir(dest):
            os.rmdir(dest)
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        os.replace(tmp, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return size


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("study", nargs="+", help="the study folder(s) (reproduce.py --out); several make one report")
    p.add_argument("--export", type=str, default=None, metavar="DIR",
                   help="copy the study's small files (no checkpoints, logs, datasets) into DIR, e.g. to commit "
                        "it, and write no report")
    p.add_argument("--final-evals", type=int, default=10, help="K: final evaluations per seed in the score")
    p.add_argument("--md", type=str, default=None, help="markdown output (default STUDY/report.md)")
    p.add_argument("--plots", type=str, default=None, help="folder for the PNGs (default STUDY/plots)")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.add_argument("--preamble", type=str, default=None, metavar="FILE",
                   help="markdown file put before the report (e.g. a results page's discussion)")
    p.add_argument("--expert-score", action="append", default=[], metavar="TASK=SCORE",
                   help="the expert score the verdicts compare with (default: from the expert policy file or data)")
    p.add_argument("--hist-setting", type=str, action="append", default=[], metavar="TASK:SETTING",
                   help="setting of a Q histogram figure (Fig. 6), repeat for several (default: one, the largest "
                        "random share with both runs)")
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.final_evals < 1:
        raise R.UsageError(f"--final-evals must be >= 1, got {args.final_evals}")
    for study in args.study:
        if not os.path.isdir(study):
            raise R.UsageError(f"no study folder {study}; pass the --out of benchmarks/reproduce.py")
    if args.export:
        if len(args.study) != 1:
            raise R.UsageError("--export copies one study folder; pass one")
        size = export_study(args.study[0], args.export)
        print(f"exported {args.study[0]} to {args.export} ({size / 1e6:.1f} MB)")
        return 0
    overrides = {}
    for item in args.expert_score:
        task, sep, value = item.partition("=")
        try:
            overrides[R.TASK_ALIASES.get(task.lower(), task.lower())] = float(value)
        except ValueError:
            raise R.UsageError(f"bad --expert-score {item!r}; write TASK=SCORE, e.g. walker2d=95.3")
        if not sep:
            raise R.UsageError(f"bad --expert-score {item!r}; write TASK=SCORE, e.g. walker2d=95.3")
    hist = [R.parse_dataset(item)[:2] for item in args.hist_setting] or None
    preamble = None
    if args.preamble:
        try:
            with open(args.preamble) as f:
                preamble = f.read()
        except OSError as e:
            raise R.UsageError(f"cannot read --preamble {args.preamble} ({e.strerror}); pass a markdown file")
    text, pngs, notes = build_report(args.study, args.final_evals, args.md, args.plots, overrides, hist,
                                     plots=not args.no_plots, preamble=preamble,
                                     command=shlex.join(["python", "benchmarks/report.py",
                                                         *(sys.argv[1:] if argv is None else argv)]))
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    md_path = args.md or os.path.join(args.study[0], "report.md")
    print(f"wrote {md_path}" + (f" and {len(pngs)} plot(s) in {os.path.dirname(pngs[0])}" if pngs else ""))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except R.UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
