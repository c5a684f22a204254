"""Report of run folders: Table 1 beside the paper's, peaks, verdicts, figures (benchmarks/plots.py).

    python benchmarks/report.py FOLDER [FOLDER ...] [--final-evals K] [--md PATH] [--plots DIR]
    python benchmarks/report.py STUDY --export DIR     # a study's small files, to commit
    python benchmarks/report.py STUDY --long DIR       # runs of DIR only in the "Past 150k updates" section

A FOLDER is a reproduce.py study (STUDY/runs/<variant>__<task>-<setting>__s<seed>/) or any folder of plain
trainer run folders (config.json + progress.csv; the cell is read from config.json). Several make one
report; a run found twice is an error. Score: mean ± population std over the final K evaluations of
every seed, pooled; by default K follows each run's length (FINAL_RULE), so a short run is scored by its end,
not by its whole curve. Verdicts: COLLAPSE_RULE; ++ variants against the expert (its held-out evaluation in
the expert policy file, else the dataset's expert episodes). Missing numbers show as "—", never filled in.
"""
import argparse
import csv
import dataclasses
import hashlib
import json
import math
import os
import re
import shlex
import shutil
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import plots as P  # noqa: E402
import reproduce as R  # noqa: E402  (variants, paths, dataset names: one definition for both tools)

DASH = "—"
RUN_RE = re.compile(r"^(?P<variant>.+?)__(?P<task>[^-_]+)-(?P<setting>.+)__s(?P<seed>\d+)$")
TASK_ORDER = ["walker2d", "hopper", "halfcheetah", "door", "hammer", "pen", "relocate"]
SCORE = P.SCORE
EPISODES = "eval/episode_returns"  # one evaluation's episode returns, space-separated (both trainers write it)
PAIRS = [("td3bc", "td3bc_pp"), ("bear_ql", "bear_pp")]  # (baseline, its ++ version)
COLLAPSE_RULE = ("a collapse is a sustained fall after a peak: the seed-mean curve peaks above 0, at least two "
                 "evaluations follow the peak, and the last two both lie below 50 % of it")
# Gao et al. (2022), Table 1 (D4RL v0 data, 1M updates, 5 seeds); ER0 = their "Expert".
PAPER_COLUMNS = ("bc", "bear_ql", "td3bc", "bear_pp", "td3bc_pp")
PAPER_TABLE1 = """
walker2d ER0 66.1±22.7 75.1±15.7 104.5±5.0 97.2±8.3 102.9±4.3
walker2d EM 11.3±8.0 56.1±11.7 101.6±10.4 74.1±9.0 104.3±6.7
walker2d ER1 7.1±15.5 68.9±13.5 98.8±20.3 94.5±9.5 104.1±5.2
walker2d ER3 0.8±0.1 2.2±5.0 14.2±21.7 95.1±8.1 104.3±3.1
walker2d ER5 1.0±0.3 5.2±5.5 8.6±16.3 87.0±11.4 104.4±5.2
walker2d ER7 3.4±8.0 -0.2±0.7 19.6±23.0 73.1±12.4 100.2±9.0
hopper ER0 111.7±1.7 61.5±54.3 112.2±0.2 111.4±2.7 112.3±0.2
hopper EM 77.0±38.6 85.1±20.9 112.0±0.4 110.3±3.8 112.1±0.3
hopper ER1 106.6±17.0 104.4±12.8 112.2±0.2 111.6±3.6 112.3±0.3
hopper ER3 25.8±25.9 82.0±13.8 112.1±0.2 104.8±11.1 112.2±0.2
hopper ER5 15.8±20.8 27.1±11.1 112.2±0.2 92.0±12.0 112.2±0.3
hopper ER7 9.6±0.2 10.0±0.1 112.0±0.7 45.8±40.4 112.1±0.2
halfcheetah ER0 105.8±2.4 103.8±6.0 105.3±4.3 104.5±3.4 105.9±3.4
halfcheetah EM 65.9±19.0 49.3±9.5 94.9±6.3 91.0±9.3 105.3±2.3
halfcheetah ER1 89.6±11.1 93.9±17.5 101.5±5.2 100.4±7.6 105.1±3.9
halfcheetah ER3 66.1±17.6 82.2±19.4 98.4±7.2 103.0±5.3 103.8±4.2
halfcheetah ER5 30.1±15.5 43.4±20.8 90.1±9.7 100.3±8.3 105.2±2.2
halfcheetah ER7 2.5±1.5 2.3±0.0 67.6±9.6 101.8±4.6 99.8±4.7
"""
PAPER_ROWS_FROM = 100_000  # a tenth of the paper's 1M updates: shorter rows get no "paper" row (see the page text)
PAPER = {(t, s, v): x.replace("±", " ± ") for t, s, *xs in (ln.split() for ln in PAPER_TABLE1.strip().splitlines())
         for v, x in zip(PAPER_COLUMNS, xs)}


@dataclasses.dataclass
class RunData:
    name: str
    variant: str
    task: str
    setting: str
    seed: int
    path: str
    rows: list  # progress.csv rows, values as floats (nan where empty or not a number); EPISODES: a tuple
    config: dict  # config.json, or None
    done: bool  # finished(): reached its planned updates

    def series(self, key):
        """(steps, values) of one CSV column, finite values only."""
        pts = [(r["step"], r.get(key, math.nan)) for r in self.rows]
        pts = [(s, v) for s, v in pts if math.isfinite(s) and math.isfinite(v)]
        return [int(s) for s, _ in pts], [v for _, v in pts]

    @property
    def updates(self):
        return int(max((r["step"] for r in self.rows), default=0))


# ---------------------------------------------------------------- reading run folders
def _float(text):
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan  # also the string column eval/episode_returns


def _episodes(text):
    return tuple(v for v in map(_float, (text or "").split()) if math.isfinite(v))


def read_progress(path):
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        rows = [{k: _episodes(v) if k == EPISODES else _float(v) for k, v in row.items() if k is not None}
                for row in csv.DictReader(f)]
    return [r for r in rows if math.isfinite(r.get("step", math.nan))]


def read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def finished(path, config, rows):
    """Whether a run is done: it was evaluated at the updates its config.json asks for (total_updates; the
    trainers evaluate at their last update, and --resume --total-updates N rewrites it); without that
    number, whether it wrote policy.pt (its last file). So a committed run needs no policy.pt to count."""
    n = config.get("total_updates") if isinstance(config, dict) else None
    if isinstance(n, int) and not isinstance(n, bool):
        return any(r["step"] >= n for r in rows)
    return os.path.isfile(os.path.join(path, "policy.pt"))


def _run(name, variant, task, setting, seed, path):
    rows, config = read_progress(os.path.join(path, "progress.csv")), read_json(os.path.join(path, "config.json"))
    return RunData(name, variant, task, setting, int(seed), path, rows, config, finished(path, config, rows))


def plain_run(path):
    """A trainer run folder (config.json + progress.csv) not named by reproduce.py: its cell from config.json,
    or (None, why not)."""
    cfg = read_json(os.path.join(path, "config.json"))
    if not isinstance(cfg, dict) or not os.path.isfile(os.path.join(path, "progress.csv")):
        return None, "no config.json and progress.csv"
    slug = next((v.slug for v in R.VARIANTS.values() if v.name == cfg.get("algo")), None)
    meta = cfg.get("dataset_metadata") or {}
    task = meta.get("task") or str(cfg.get("env_id") or meta.get("env_id") or "").split("-")[0].lower()
    ratio = meta.get("ratio")
    setting = "EM" if "medium" in str(meta.get("setting", "")) else (f"ER{round(ratio * 10, 4):g}" if ratio is not None else None)
    if slug is None or not task or setting is None:
        return None, f"algo {cfg.get('algo')!r} is no Table 1 variant, or the dataset's task and random share are not recorded"
    return _run(R.run_name(slug, f"{task}-{setting}", cfg.get("seed", 0)), slug, task, setting, cfg.get("seed", 0),
                path), None


def load_runs(folder):
    """(runs, notes): a study's runs/<name>/, else the plain run folders at any depth below `folder` (or itself)."""
    runs, notes, root = [], [], os.path.join(folder, "runs")
    if os.path.isdir(root) and os.path.isfile(os.path.join(folder, "study.json")) or \
            os.path.isdir(root) and any(RUN_RE.match(n) for n in os.listdir(root)):
        for name in sorted(os.listdir(root)):
            m, path = RUN_RE.match(name), os.path.join(root, name)
            if os.path.isdir(path):
                if m and m["variant"] in R.VARIANTS:
                    runs.append(_run(name, m["variant"], m["task"], m["setting"], m["seed"], path))
                else:
                    notes.append(f"ignored folder {R.cmd_path(path)} (not a <variant>__<task>-<setting>__s<seed> run)")
        return runs, notes
    candidates = []
    for path, dirs, files in os.walk(folder):  # every folder with a config.json, not looking inside it
        dirs.sort()
        if "config.json" in files:
            candidates.append(path)
            dirs.clear()
    for path in candidates:
        run, why = plain_run(path)
        if run:
            runs.append(run)
        elif os.path.isfile(os.path.join(path, "config.json")):
            notes.append(f"ignored run folder {R.cmd_path(path)}: {why}")
    return runs, notes


def load_folders(folders):
    """[(folder, manifest or None)], runs, notes. A run (cell and seed) found twice is an error."""
    out, runs, notes, seen = [], [], [], {}
    for folder in dict.fromkeys(os.path.abspath(f) for f in folders):
        found, more = load_runs(folder)
        notes += more
        for r in found:
            if r.name in seen:
                raise R.UsageError(f"run {r.name} is in both {R.cmd_path(seen[r.name])} and {R.cmd_path(r.path)}; "
                                   f"pass each run once (remove or rename one of them)")
            seen[r.name] = r.path
        out.append((folder, read_json(os.path.join(folder, "study.json"))))
        runs += found
    if not runs:
        ignored = f" ({len(notes)} ignored, e.g. {notes[0]})" if notes else ""
        raise R.UsageError(f"no runs in {' '.join(R.cmd_path(f) for f, _ in out)}{ignored}: pass a reproduce.py --out "
                           f"folder or folders of trainer runs (config.json + progress.csv from td3bc_pp.py or bear_pp.py)")
    return out, runs, notes


def setting_key(setting):
    """Paper order: expert only, expert-medium, then ER by the random share; other names last."""
    if setting.upper() == "EM":
        return (0, 0.05, setting)
    try:
        return (0, R.parse_dataset("x:" + setting)[2], setting)
    except R.UsageError:
        return (1, 0.0, setting)


def label(setting):
    """A setting as the tables name it: ER0 (the expert's transitions alone) is the paper's "Expert" row."""
    return "Expert" if setting == "ER0" else setting


def task_key(task):
    return (TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER), task)


# ---------------------------------------------------------------- numbers
def mean_std(values):
    m = sum(values) / len(values)
    return m, math.sqrt(sum((v - m) ** 2 for v in values) / len(values))


def curve(runs, key):
    """Seed statistics per update: (steps, mean, min, max) over the runs with a finite value there."""
    by = {}
    for r in runs:
        for s, v in zip(*r.series(key)):
            by.setdefault(s, []).append(v)
    steps = sorted(by)
    return steps, [sum(by[s]) / len(by[s]) for s in steps], [min(by[s]) for s in steps], [max(by[s]) for s in steps]


@dataclasses.dataclass
class Cell:
    runs: list
    mean: float = None
    std: float = None
    peak: float = None
    peak_step: int = None
    tail: list = dataclasses.field(default_factory=list)  # the seed-mean curve after the peak

    @property
    def seeds(self):
        return sorted(r.seed for r in self.runs if r.series(SCORE)[0])


FINAL_MAX = 10  # the paper's K: its final 10 evaluations, of 200 (1M updates, one every 5k)
FINAL_RULE = (f"K = a fifth of the run's evaluations, at least 1 and at most {FINAL_MAX} (the paper's {FINAL_MAX} "
              f"of its 200)")


def final_k(n_evals):
    """The default K of a run with n_evals evaluations (FINAL_RULE). The paper averages its final 10 of 200
    evaluations: the end of a run whose curve has settled. A short run's curve has not: TD3+BC may peak early
    and fall while TD3BC++ is still rising, so averaging most of such a curve ranks the two by their early
    evaluations instead of where each ended. A fifth keeps the score to the run's end at any length; at the
    paper's length it is the paper's 10."""
    return min(FINAL_MAX, max(1, n_evals // 5))


def make_cell(runs, k=None):
    """k: final evaluations per seed; None: each run's own final_k."""
    cell, values = Cell(runs), []
    for r in runs:
        scores = r.series(SCORE)[1]
        values += scores[-(k or final_k(len(scores))):]
    if values:
        cell.mean, cell.std = mean_std(values)
        steps, mean, _, _ = curve(runs, SCORE)
        i = max(range(len(mean)), key=lambda j: (mean[j], -j))  # the first maximum
        cell.peak, cell.peak_step, cell.tail = mean[i], steps[i], mean[i + 1:]
    return cell


def collapse(cell):
    """(collapsed, reason) by COLLAPSE_RULE."""
    if cell.peak <= 0:
        return False, f"peak {cell.peak:.1f} ≤ 0: the collapse rule does not apply"
    if len(cell.tail) < 2:
        return False, "no collapse (the peak is among the last two evaluations: no sustained fall measured)"
    last = ", ".join(f"{v:.1f}" for v in cell.tail[-2:])
    if max(cell.tail[-2:]) < 0.5 * cell.peak:
        return True, f"last two evaluations {last}, both below 50 % of the peak → **collapse**"
    return False, f"last two evaluations {last}, not both below 50 % of the peak → no collapse"


LONG_AFTER = 150_000  # the study's length: the "past 150k" section covers runs that go beyond it
# The long runs' length (investigations/long): the figure's axis reaches it, so a run's remaining part shows as a gap
LONG_UNTIL = 500_000
HELD, FALL_POINTS = 3, 30.0  # a fall: a drop of > 30 points from a plateau that lasts >= 3 evaluations
FAILED_BELOW = 50.0  # an evaluation episode "failed" below half the reference expert's normalised score
FALL_RULE = (f"a plateau is a level a run held for {HELD} consecutive evaluations (the lowest of the {HELD}); a fall is "
             f"a later stretch of {HELD} consecutive evaluations that all lie more than {FALL_POINTS:g} points below "
             f"an earlier, non-overlapping plateau (its drop: plateau minus the highest of the {HELD})")


def held_levels(steps, values, n=HELD):
    """One run's score curve by FALL_RULE: (plateau, worst, drop), each (value, step of the window's first
    evaluation) or None. plateau: the best level held for n evaluations (max over windows of the window's min);
    worst: the lowest level not exceeded for n evaluations (min over windows of the window's max); drop: the
    largest (plateau before - window max) over windows with a whole plateau window before them, as
    (drop, plateau step, window step)."""
    win = [(steps[i], values[i:i + n]) for i in range(len(values) - n + 1)]
    if not win:
        return None, None, None
    plateau = max(((min(v), s) for s, v in win), key=lambda x: (x[0], -x[1]))
    worst = min(((max(v), s) for s, v in win), key=lambda x: (x[0], x[1]))
    drop, best = None, None
    for j in range(n, len(win)):
        level = (min(win[j - n][1]), win[j - n][0])  # the newest plateau window that ends before window j
        best = level if best is None or level[0] > best[0] else best
        d = best[0] - max(win[j][1])
        if drop is None or d > drop[0]:
            drop = (d, best[1], win[j][0])
    return plateau, worst, drop


def planned(r):
    """The updates a run's config.json asks for (total_updates), or None."""
    n = r.config.get("total_updates") if isinstance(r.config, dict) else None
    return n if isinstance(n, int) and not isinstance(n, bool) else None


def past(runs):
    """The runs evaluated beyond LONG_AFTER updates or started for more, in table order."""
    return [r for r in sorted(runs, key=lambda r: (task_key(r.task), setting_key(r.setting), r.variant, r.seed))
            if r.series(SCORE)[0] and (r.series(SCORE)[0][-1] > LONG_AFTER or (planned(r) or 0) > LONG_AFTER)]


def run_label(r):
    return f"{R.VARIANTS[r.variant].name} {r.task} {r.setting} s{r.seed}"


def failed_episodes(r, below=FAILED_BELOW):
    """(episodes scoring below `below`, episodes) over the evaluations after LONG_AFTER, each episode's return
    normalised with the dataset's reference scores (config.json); None without episodes or reference scores."""
    meta = (r.config or {}).get("dataset_metadata") or {}
    if "ref_min_score" not in meta or "ref_max_score" not in meta:
        return None
    lo, hi = float(meta["ref_min_score"]), float(meta["ref_max_score"])
    eps = [100 * (e - lo) / (hi - lo) for row in r.rows if row["step"] > LONG_AFTER for e in row.get(EPISODES, ())]
    return (sum(v < below for v in eps), len(eps)) if eps else None


def long_runs(runs, last=5):
    """Rows of the "past 150k" table, one per run of past(runs)."""
    out = []
    for r in past(runs):
        steps, values = r.series(SCORE)
        m, sd = mean_std(values[-last:])
        plateau, _, drop = held_levels(steps, values)
        after = [(s, v) for s, v in zip(steps, values) if s > LONG_AFTER]
        _, worst_after, _ = held_levels([s for s, _ in after], [v for _, v in after])
        fell = drop is not None and drop[0] > FALL_POINTS
        goal = f" of {fmt_steps(planned(r))}" if planned(r) and planned(r) > steps[-1] else ""
        failed = failed_episodes(r)
        out.append([run_label(r), fmt_steps(steps[-1]) + goal,
                    f"{m:.1f} ± {sd:.1f}", f"{plateau[0]:.1f} @ {fmt_steps(plateau[1])}" if plateau else DASH,
                    f"{worst_after[0]:.1f} @ {fmt_steps(worst_after[1])}" if worst_after else DASH,
                    f"{failed[0]} of {failed[1]} ({100 * failed[0] / failed[1]:.1f} %)" if failed else DASH,
                    DASH if drop is None else f"{drop[0]:.1f} ({fmt_steps(drop[1])} → {fmt_steps(drop[2])})",
                    "**fall**" if fell else "no fall" + (" so far" if goal else "")])
    return out


# What to look at when a run falls: the critic, the actor, the episodes.
AT_FALL = [("losses/critic", "TD loss", "{:.1f}"), ("diag/q_expert_mean", "Q expert a", "{:.0f}"),
           ("diag/q_nonexpert_mean", "Q non-expert a", "{:.0f}"),
           ("diag/grad_norm_policy_nonexpert", "‖∇ₐQ₁‖ at π, non-expert s", "{:.1f}"),
           ("diag/divergence_p75_expert", "divergence p75, expert s", "{:.3f}"),
           ("diag/divergence_p75_nonexpert", "non-expert s", "{:.2f}"), ("cr/weight_mean", "CR weight", "{:.2f}")]


def fall_diagnostics(runs):
    """Rows of the "at the fall" table: for each run that fell by FALL_RULE, its plateau window and its fall
    stretch (the largest drop's), each with the mean score, the range of its episodes and the means of AT_FALL
    over the window's HELD evaluations."""
    out = []
    for r in past(runs):
        steps, values = r.series(SCORE)
        _, _, drop = held_levels(steps, values)
        if drop is None or drop[0] <= FALL_POINTS:
            continue
        for what, start in (("plateau", drop[1]), ("fall", drop[2])):
            window = steps[steps.index(start):][:HELD]
            rows = [row for row in r.rows if int(row["step"]) in window]
            eps = [e for row in rows for e in row.get(EPISODES, ())]
            cells = []
            for key, _, form in AT_FALL:
                got = [row[key] for row in rows if math.isfinite(row.get(key, math.nan))]
                cells.append(form.format(sum(got) / len(got)) if got else DASH)
            out.append([run_label(r), f"{what} {fmt_steps(window[0])}–{fmt_steps(window[-1])}",
                        f"{sum(values[steps.index(s)] for s in window) / len(window):.1f}",
                        f"{min(eps):,.0f} – {max(eps):,.0f} ({len(eps)})" if eps else DASH, *cells])
    return out


def fmt_steps(n):
    return DASH if n is None else f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def fmt_score(cell):
    return DASH if cell is None or cell.mean is None else f"{cell.mean:.1f} ± {cell.std:.1f}"


def fmt_peak(cell):
    return DASH if cell is None or cell.peak is None else f"{cell.peak:.1f} @ {fmt_steps(cell.peak_step)}"


def fmt_runs(cell):
    if cell is None or not cell.runs:
        return DASH
    ups = sorted({r.updates for r in cell.runs})
    left = sum(not r.done for r in cell.runs)
    return (f"{len(cell.seeds)} · {fmt_steps(ups[0])}" + (f"–{fmt_steps(ups[-1])}" if len(ups) > 1 else "")
            + (f" ({left} unfinished)" if left else ""))


# ---------------------------------------------------------------- the expert score
def _policy_file(spec, sha256=None):
    """The expert policy file a dataset's source names, by the path of the clone that built it: that path only
    where it is the very file the dataset recorded (sha256) and the bundled experts/<name> is not, else the
    bundled file (the same policy, maybe with held-out scores added later), else the path. So a page reads
    the same from every clone of the repository."""
    path = R.abs_path(spec)
    local = os.path.join(R.ROOT, "experts", os.path.basename(path))
    def recorded(p):
        return sha256 is not None and os.path.isfile(p) and _sha256(p) == sha256

    if not os.path.isfile(local) or (recorded(path) and not recorded(local)):
        return path if os.path.isfile(path) else None
    return local


def _sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _heldout(path):
    """eval_heldout of an expert policy file (experts/train_expert.py), else None; never the picking score."""
    try:
        import torch
        ev = torch.load(path, weights_only=True, map_location="cpu").get("eval_heldout")
        return (float(ev["normalized"]), int(ev["episodes"])) if ev and math.isfinite(float(ev["normalized"])) else None
    except Exception:
        return None


def _dataset_expert_score(path, ref_min, ref_max):
    """Mean normalised return of the complete expert episodes of a dataset file: an episode ends at a
    terminal or timeout; one ending on a timeout before the longest length is a cut (the expert part or
    the file ends there) and is left out. (score, n_episodes) or None."""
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


def expert_reference(task, runs, overrides, read_datasets=True):
    """{"score", "label"} the verdicts compare with (--expert-score, else the expert's held-out evaluation,
    else the dataset's expert episodes; score None and label why when none is found), plus "dataset":
    (score, label) of the dataset's expert episodes as a second reference where the file is here."""
    configs = [r.config for r in sorted(runs, key=lambda r: r.name) if r.config]
    ref = {"score": None, "label": "no expert score found (no held-out evaluation in the expert policy file, "
                                   "no dataset file); pass --expert-score TASK=SCORE", "dataset": None}
    for cfg in configs if read_datasets else []:
        meta, path = cfg.get("dataset_metadata") or {}, R.abs_path(str(cfg.get("dataset", "")))
        if cfg.get("dataset") and os.path.isfile(path) and "ref_min_score" in meta:
            got = _dataset_expert_score(path, float(meta["ref_min_score"]), float(meta["ref_max_score"]))
            if got:
                ref["dataset"] = (got[0], f"the dataset's expert part, {got[1]} complete episodes of {R.cmd_path(path)}")
                break
    if ref["dataset"]:
        ref.update(score=ref["dataset"][0], label=ref["dataset"][1])
    def flat(sources):  # an npz: source carries that file's own sources (a dataset built from another)
        for src in sources or []:
            yield src
            if str(src.get("spec", "")).startswith("npz:") and src.get("role") == "expert":
                yield from flat(src.get("sources"))

    for cfg in configs:
        for src in flat((cfg.get("dataset_metadata") or {}).get("sources")):
            spec = str(src.get("spec", ""))
            path = (_policy_file(spec[len("policy:"):], src.get("sha256"))
                    if src.get("role") == "expert" and spec.startswith("policy:") else None)
            got = _heldout(path) if path else None
            if got:
                ref.update(score=got[0], label=f"the expert's held-out evaluation, {got[1]} episodes, {R.cmd_path(path)}")
                break
        else:
            continue
        break
    if task in overrides:
        ref.update(score=overrides[task], label="given with --expert-score")
    return ref


def verdicts(cells, expert):
    """Measured facts for one setting: each baseline's collapse (COLLAPSE_RULE) and each ++ variant against
    the expert score (within 10 points) and against its baseline."""
    out = []
    for base, plus in PAIRS:
        b, p = cells.get(base), cells.get(plus)
        if (b is None or b.mean is None) and (p is None or p.mean is None):
            continue
        bn, pn = R.VARIANTS[base].name, R.VARIANTS[plus].name
        if b is None or b.mean is None:
            parts = [f"{bn}: no evaluations"]
        else:
            parts = [f"{bn} final {fmt_score(b)}, peak {b.peak:.1f} at update {fmt_steps(b.peak_step)}: {collapse(b)[1]}"]
        if p is None or p.mean is None:
            parts.append(f"{pn}: no evaluations")
        else:
            text = f"{pn} final {fmt_score(p)}"
            if expert["score"] is None:
                text += f"; expert score unknown ({expert['label']})"
            else:
                d = p.mean - expert["score"]
                where = "within 10 points of it" if abs(d) <= 10 else f"more than 10 points {'above' if d > 0 else 'below'} it"
                text += (f": {abs(d):.1f} points {'above' if d >= 0 else 'below'} the expert score {expert['score']:.1f} "
                         f"({expert['label']}) → **{where}**")
                if expert["dataset"] and expert["dataset"][1] != expert["label"]:
                    text += f" (the dataset's expert part: {expert['dataset'][0]:.1f})"
            if b is not None and b.mean is not None:
                d = p.mean - b.mean
                text += f"; {d:.1f} points **above** {bn}" if d > 0 else f"; {-d:.1f} points below {bn}" if d < 0 else f"; equal to {bn}"
            parts.append(text)
        out.append(". ".join(parts) + ".")
    return out


# ---------------------------------------------------------------- the whole table: TD3+BC against TD3BC++
HOLDS_WITHIN, FAILS_BELOW, COSTS_NOTHING, OPEN_WITHIN = 10.0, 50.0, 5.0, 15.0
STANDING_RULE = (f"a variant *holds* when its score is at least the expert level minus {HOLDS_WITHIN:g} and no seed "
                 f"falls ({FALL_RULE}); it *fails* when its score is below {FAILS_BELOW:g}; *falls* when a seed fell "
                 f"and it does not fail; *partial* otherwise")


def fell(r):
    """Whether run r fell by FALL_RULE."""
    drop = held_levels(*r.series(SCORE))[2]
    return drop is not None and drop[0] > FALL_POINTS


def standing(cell, level):
    """'holds', 'fails', 'falls', 'partial' (STANDING_RULE), 'running' while a run is unfinished, None unmeasured."""
    if cell is None or not cell.runs:
        return None
    if any(not r.done for r in cell.runs):
        return "running"
    if cell.mean is None:
        return None
    if cell.mean < FAILS_BELOW:
        return "fails"
    if any(fell(r) for r in cell.runs):
        return "falls"
    return "holds" if level is not None and cell.mean >= level - HOLDS_WITHIN else "partial"


def pair_verdict(b, p, level):
    """The verdict of one cell of the paper's Table 1 from TD3+BC's (b) and TD3BC++'s (p) cells, and whether
    it is open (fewer than 3 seeds, and the two within OPEN_WITHIN points of each other below the expert
    level, or TD3BC++ more than COSTS_NOTHING points below TD3+BC: the opposite of the paper's direction)."""
    bs, ps = standing(b, level), standing(p, level)
    if bs in (None, "running") or ps in (None, "running"):
        return "pending (a run is unfinished)" if "running" in (bs, ps) else "pending (not run)", False
    gap = p.mean - b.mean
    if bs == "holds" and ps == "holds":
        text = ("**TD3BC++ ≥ TD3+BC − 5**: GP and CR cost nothing" if gap >= -COSTS_NOTHING
                else f"both hold; TD3BC++ {-gap:.1f} points below TD3+BC")
    elif bs == "holds":
        text = f"**TD3+BC holds, TD3BC++ {ps}** ({-gap:.1f} points below)" if gap < 0 else f"TD3+BC holds, TD3BC++ {ps}"
    elif ps == "holds":
        text = f"**TD3+BC {bs}, TD3BC++ holds**"
    else:
        text = f"neither holds (TD3+BC {bs}, TD3BC++ {ps}; TD3BC++ {gap:+.1f})"
    below = level is not None and max(b.mean, p.mean) < level - HOLDS_WITHIN
    opened = min(len(b.seeds), len(p.seeds)) < 3 and ((below and abs(gap) <= OPEN_WITHIN) or gap < -COSTS_NOTHING)
    return text, opened


def whole_table(rows, cells, experts, levels):
    """The markdown of the section on the paper's two claims, one row per Table 1 cell with TD3+BC or TD3BC++."""
    body, opened = [], []
    for t, s in rows:
        b, p = cells[(t, s)].get("td3bc"), cells[(t, s)].get("td3bc_pp")
        if (b is None and p is None) or (t, s, "td3bc") not in PAPER:
            continue
        level = levels.get(t, experts[(t, s)]["score"])
        text, is_open = pair_verdict(b, p, level)
        opened += [f"{t} {label(s)}"] if is_open else []
        ours = [DASH if standing(c, level) is None else f"{fmt_score(c)} ({standing(c, level)})".replace(f"{DASH} (", "(")
                for c in (b, p)]
        body.append([t, label(s), f"{fmt_runs(b)} / {fmt_runs(p)}", PAPER.get((t, s, "td3bc"), DASH),
                     PAPER.get((t, s, "td3bc_pp"), DASH), *ours,
                     DASH if level is None else f"{level:.1f}", text + (" — *open: seeds 1–2*" if is_open else "")])
    if not body:
        return []
    given = sorted(levels)
    return ["## The paper's two claims, cell by cell: TD3+BC against TD3BC++", "",
            "The paper claims that TD3BC++ holds where TD3+BC fails on contaminated data, and that GP and CR cost "
            "nothing where TD3+BC already holds. One row per cell of its Table 1 that has a TD3+BC or TD3BC++ run "
            f"here; scores as in Table 1. Rule: {STANDING_RULE}. The expert level is "
            + (f"given with --expert-level for {', '.join(given)} (else " if given else "")
            + "the Expert column of Table 1" + (")" if given else "") + ". A cell is *open* (its verdict needs "
            f"seeds 1–2) with fewer than 3 seeds when the two are within {OPEN_WITHIN:g} points of each other and "
            f"both below the expert level minus {HOLDS_WITHIN:g}, or when TD3BC++ is more than {COSTS_NOTHING:g} "
            "points below TD3+BC (the opposite of the paper's direction).", "",
            table(["Task", "Setting", "Seeds · updates (TD3+BC / TD3BC++)", "Paper TD3+BC", "Paper TD3BC++", "TD3+BC",
                   "TD3BC++", "Expert level", "Verdict"], body), "",
            f"Open: {', '.join(opened)}." if opened else "No cell is open by the rule."]


# ---------------------------------------------------------------- the markdown
def table(header, body):
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
                     + ["| " + " | ".join(map(str, r)) + " |" for r in body])


def speeds(folders):
    """Median updates/s per variant over the finished runs with a wall clock in study.json."""
    by = {}
    for folder, manifest in folders:
        for rec in (manifest or {}).get("runs", []):
            path = os.path.join(folder, "runs", rec.get("name", ""))
            cfg = read_json(os.path.join(path, "config.json")) or {}
            if rec.get("wall_s_total") and cfg.get("total_updates") and \
                    finished(path, cfg, read_progress(os.path.join(path, "progress.csv"))):
                by.setdefault(rec["variant"], []).append(cfg["total_updates"] / rec["wall_s_total"])
    return {s: (len(v), sorted(v)[len(v) // 2]) for s, v in by.items()}


def build_report(folders, final_evals=None, md_path=None, plot_dir=None, expert_scores=None, hist_rows=None,
                 plots=True, preamble=None, command=None, read_datasets=True, long_folders=(), expert_levels=None):
    """Write the markdown report (and the figures); returns (text, [png paths], notes). final_evals: K, or None
    for each run's final_k. preamble: the page's
    own text; a line `<!-- report -->` in it marks where the report goes (default: after it). long_folders:
    runs that appear only in the "past 150k" section (with the folders' own runs beyond 150k). expert_levels:
    {task: level} the whole-table section's "holds" compares with (default: the expert score)."""
    folders = [folders] if isinstance(folders, (str, os.PathLike)) else list(folders)
    folders, runs, notes = load_folders(folders)
    extra = []
    if long_folders:
        _, extra, more = load_folders(long_folders)
        notes += more
    beyond = past(runs + extra)
    twice = sorted({r.name for r in beyond if sum(q.name == r.name for q in beyond) > 1})
    if twice:
        raise R.UsageError(f"run {twice[0]} is beyond {fmt_steps(LONG_AFTER)} updates both in the folders and in --long; "
                           f"pass it once")
    md_path = os.path.abspath(md_path or os.path.join(folders[0][0], "report.md"))
    plot_dir = os.path.abspath(plot_dir or os.path.join(folders[0][0], "plots"))
    variants = [s for s in R.VARIANTS if s in {r.variant for r in runs}]
    rows = sorted({(r.task, r.setting) for r in runs}, key=lambda r: (task_key(r[0]), setting_key(r[1])))
    cells, experts = {}, {}
    for row in rows:
        mine = [r for r in runs if (r.task, r.setting) == row]
        cells[row] = {s: make_cell([r for r in mine if r.variant == s], final_evals) for s in variants
                      if any(r.variant == s for r in mine)}
        experts[row] = expert_reference(row[0], mine, expert_scores or {}, read_datasets)
    names = " ".join(shlex.quote(R.cmd_path(f)) for f, _ in folders)
    command = command or f"python benchmarks/report.py {names}" + (f" --final-evals {final_evals}" if final_evals else "")
    reached = {row: max(r.updates for c in cells[row].values() for r in c.runs) for row in rows}
    short = [(t, s) for t, s in rows if reached[(t, s)] < PAPER_ROWS_FROM and any((t, s, v) in PAPER for v in variants)]

    def paper_row(t, s):
        got = [PAPER.get((t, s, v), DASH) for v in variants]
        return [[t, f"{label(s)}, paper", *got, ""]] if any(x != DASH for x in got) and (t, s) not in short else []

    def expert_text(row):
        e = experts[row]
        return DASH if e["score"] is None else f"{e['score']:.1f}" + (f" / {e['dataset'][0]:.1f}" if e["dataset"] and e["dataset"][1] != e["label"] else "")

    long_note = f" (and {len(extra)} for the past-{fmt_steps(LONG_AFTER)} section only)" if extra else ""
    if final_evals:
        final_text = f"the final K = {final_evals} evaluations of every seed (all of them where a run has fewer)"
    else:
        ks = sorted({final_k(len(r.series(SCORE)[1])) for c in cells.values() for x in c.values() for r in x.runs
                     if r.series(SCORE)[1]}) or [1]
        final_text = (f"the final K evaluations of every seed, {FINAL_RULE}; here K = {ks[0]}"
                      + (f"–{ks[-1]}" if len(ks) > 1 else ""))
    paper_text = (f"Rows \"paper\": the paper's Table 1 (D4RL data, 1M updates, 5 seeds; no +GP/+CR columns there), "
                  f"for settings whose longest run reached {fmt_steps(PAPER_ROWS_FROM)} updates (a tenth of the paper's): "
                  f"a shorter run has not had the time to collapse or recover that the paper's runs had"
                  + ("; left out here: " + ", ".join(f"{t} {label(s)} ({fmt_steps(reached[(t, s)])} updates)" for t, s in short)
                     if short else "") + ".")
    md = [f"Written by `{command}` from {len(runs)} run folders in {len(folders)} folder(s){long_note}.", "",
          "## Table 1: normalised score", "",
          f"D4RL normalised score 100·(R − min)/(max − min), mean ± std over {final_text}, pooled over the seeds "
          f"(population std). {paper_text} Expert: the score the verdicts compare with / the dataset's own expert "
          "episodes where that differs.", "",
          table(["Task", "Setting", *(R.VARIANTS[v].name for v in variants), "Expert"],
                [r for t, s in rows for r in [[t, label(s), *(fmt_score(cells[(t, s)].get(v)) for v in variants),
                                               expert_text((t, s))], *paper_row(t, s)]]), "",
          "## Peak score (seed mean) and the update where it occurred", "",
          table(["Task", "Setting", *(R.VARIANTS[v].name for v in variants)],
                [[t, label(s), *(fmt_peak(cells[(t, s)].get(v)) for v in variants)] for t, s in rows]), "",
          "## Runs found: seeds with evaluations · updates reached", "",
          table(["Task", "Setting", *(R.VARIANTS[v].name for v in variants)],
                [[t, label(s), *(fmt_runs(cells[(t, s)].get(v)) for v in variants)] for t, s in rows]), "",
          "## Verdicts (measured)", "", f"Rule: {COLLAPSE_RULE}; ++ variants against the expert score: within 10 points.", ""]
    for row in rows:
        facts = verdicts(cells[row], experts[row])
        ups = max(r.updates for c in cells[row].values() for r in c.runs)
        md.append(f"- **{row[0]} {label(row[1])}** (updates reached: up to {fmt_steps(ups)}): "
                  + (" ".join(facts) or f"{DASH} (neither TD3+BC/TD3BC++ nor BEAR-QL/BEAR++ evaluated)"))
    claims = whole_table(rows, cells, experts, expert_levels or {})
    md += ["", *claims] if claims else []
    pngs = []
    if beyond:
        md += ["", f"## Past {fmt_steps(LONG_AFTER)} updates", "",
               f"Runs that went beyond {fmt_steps(LONG_AFTER)} updates or were started for more (updates: reached of "
               f"planned), each seed on its own. Final 5: mean ± population "
               f"std of the last 5 evaluations. Episodes < {FAILED_BELOW:g}: evaluation episodes after "
               f"{fmt_steps(LONG_AFTER)} whose own normalised score is below {FAILED_BELOW:g}, of all its episodes "
               f"there. Rule: {FALL_RULE}. Steps name a window's first evaluation.", "",
               table(["Run", "Updates", "Final 5", f"Plateau (held {HELD})", f"Worst {HELD} after {fmt_steps(LONG_AFTER)}",
                      f"Episodes < {FAILED_BELOW:g} after {fmt_steps(LONG_AFTER)}", "Largest drop (plateau → stretch)",
                      "Verdict"], long_runs(beyond)), ""]
        at_fall = fall_diagnostics(beyond)
        md += ["### At the fall", "", f"Each fallen run's plateau window and fall stretch: means over the {HELD} "
               f"evaluations of each; episodes: lowest – highest return of their episodes (how many). Q of the "
               f"held-out dataset actions; ‖∇ₐQ₁‖ and divergence ‖π(s) − a‖² (75th percentile) on held-out states.", "",
               table(["Run", "Window", "Score", "Episodes", *(name for _, name, _ in AT_FALL)], at_fall)
               ] if at_fall else ["No run fell by the rule, so there is no table of diagnostics at a fall."]
        groups = {}
        for r in beyond:
            groups.setdefault((r.task, r.setting), []).append(r)
        if plots and have_matplotlib():
            for row in groups:
                if row not in experts:
                    experts[row] = expert_reference(row[0], groups[row], expert_scores or {}, read_datasets)
            title, path, caption = P.plot_long(groups, {r: experts[r]["score"] for r in groups}, plot_dir, LONG_AFTER,
                                               LONG_UNTIL, curve)
            md += ["", f"![{title}]({os.path.relpath(path, os.path.dirname(md_path))})", "", caption + "."]
            pngs.append(path)
    sp = speeds(folders)
    if sp:
        md += ["", "## Measured speed", "", "Median updates/s of one finished run (evaluations included) from the "
               "wall clocks in study.json; each study.json also holds its hardware, scale and commands.", "",
               table(["Variant", "Runs", "Updates/s"], [[R.VARIANTS[s].name, n, f"{u:.0f}"] for s, (n, u) in
                                                         sorted(sp.items(), key=lambda kv: list(R.VARIANTS).index(kv[0]))])]
    md += ["", "## Figures", ""]
    if not plots:
        md.append("Plots not requested.")
    elif not have_matplotlib():
        msg = f"Plots not drawn: matplotlib is not installed. `pip install matplotlib`, then run `{command}` again."
        md.append(msg)
        notes.append(msg)
    else:
        made = P.plot_all(rows, cells, {r: e["score"] for r, e in experts.items()}, plot_dir, curve, fmt_steps,
                              setting_key, hist_rows)
        drawn = {os.path.basename(p) for _, p, _ in made}
        notes += [f"no Q histogram for {t} {s}: it needs q_values.npz of a TD3+BC run and a TD3+BC+GP or TD3BC++ run "
                  f"(or BEAR-QL and BEAR++) of that setting; drop that --hist-setting or run them"
                  for t, s in hist_rows or [] if P.qhist_name((t, s)) not in drawn]
        for title, path, caption in made:
            md += [f"### {title}", "", f"![{title}]({os.path.relpath(path, os.path.dirname(md_path))})", "", caption + ".", ""]
            pngs.append(path)
        md += [] if made else [f"{DASH} (no data to plot)"]
    report = "\n".join(md).rstrip() + "\n"
    if preamble and "<!-- report -->" in preamble:
        text = preamble.replace("<!-- report -->", report.rstrip("\n"))
    else:
        text = (preamble.rstrip() + "\n\n" if preamble else "# Report\n\n") + report
    os.makedirs(os.path.dirname(md_path), exist_ok=True)
    tmp = f"{md_path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, md_path)
    return text, pngs, notes


def have_matplotlib():
    try:
        import matplotlib  # noqa: F401
        return True
    except ImportError:
        return False


# What a page is made from: the flags, the evaluations and the Q values of Fig. 6. The policies and
# checkpoints stay in the study folder (a committed study would cost 0.3 MB per run more with policy.pt).
EXPORT_FILES = ("config.json", "progress.csv", "q_values.npz")


def export_study(study, dest):
    """Copy study.json and each run's EXPORT_FILES into dest (new or empty), whole or not at all."""
    study, dest = os.path.abspath(study), os.path.abspath(dest)
    if os.path.exists(dest) and (not os.path.isdir(dest) or os.listdir(dest)):
        raise R.UsageError(f"--export {R.cmd_path(dest)} exists and is not empty; pass a new folder or remove it")
    runs, _ = load_runs(study)
    if not runs or not os.path.isdir(os.path.join(study, "runs")):
        raise R.UsageError(f"no study runs in {R.cmd_path(study)}; pass the --out of benchmarks/reproduce.py")
    tmp, size = f"{dest}.{os.getpid()}.tmp", 0
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for run in runs:
            os.makedirs(os.path.join(tmp, "runs", run.name))
            for name in EXPORT_FILES:
                if os.path.isfile(os.path.join(run.path, name)):
                    shutil.copy2(os.path.join(run.path, name), os.path.join(tmp, "runs", run.name, name))
                    size += os.path.getsize(os.path.join(run.path, name))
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


def command_line(argv, folders):
    """This command as one can type it again; leading folders that are every subfolder of one parent (more
    than 3) read PARENT/*, and the folders after them follow as given."""
    parent = os.path.dirname(os.path.normpath(folders[0]))
    subs = sorted(os.path.join(parent, n) for n in os.listdir(parent or ".") if os.path.isdir(os.path.join(parent, n)))
    n = len(subs)
    if n > 3 and argv[:n] == folders[:n] and sorted(os.path.normpath(f) for f in folders[:n]) == subs:
        return " ".join(["python", "benchmarks/report.py", shlex.quote(parent) + "/*", *map(shlex.quote, argv[n:])])
    return shlex.join(["python", "benchmarks/report.py", *argv])


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", nargs="+", help="study folders (reproduce.py --out) or folders of trainer runs")
    p.add_argument("--export", type=str, default=None, metavar="DIR",
                   help="copy the study's small files (study.json and each run's config.json, progress.csv, "
                        "q_values.npz; no policies, checkpoints, logs, datasets) into DIR and write no report")
    p.add_argument("--long", action="append", default=[], metavar="DIR",
                   help="folder of runs beyond 150k updates for the past-150k section only (not pooled in Table 1)")
    p.add_argument("--final-evals", type=int, default=None,
                   help=f"K: final evaluations per seed in the score (default: {FINAL_RULE}; a short run is scored "
                        f"by its end, not by its whole curve)")
    p.add_argument("--md", type=str, default=None, help="markdown output (default FOLDER/report.md)")
    p.add_argument("--plots", type=str, default=None, help="folder for the PNGs (default FOLDER/plots)")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.add_argument("--preamble", type=str, default=None, metavar="FILE",
                   help="the page's own markdown; a line <!-- report --> in it marks where the report goes")
    p.add_argument("--expert-score", action="append", default=[], metavar="TASK=SCORE",
                   help="the expert score the verdicts compare with (default: the expert's held-out evaluation, "
                        "else the dataset's expert episodes)")
    p.add_argument("--expert-level", action="append", default=[], metavar="TASK=SCORE",
                   help="the expert level that 'holds' compares with in the section on the paper's two claims "
                        "(default: the expert score of --expert-score)")
    p.add_argument("--no-dataset-files", action="store_true",
                   help="do not read the dataset files the runs name (the expert part's return, a second reference), "
                        "so the page depends on the given folders and the expert policy files only")
    p.add_argument("--hist-setting", action="append", default=[], metavar="TASK:SETTING",
                   help="setting of a Q histogram (Fig. 6), repeatable (default: the largest random share with both runs)")
    args = p.parse_args(argv)
    if args.final_evals is not None and args.final_evals < 1:
        raise R.UsageError(f"--final-evals must be >= 1, got {args.final_evals}")
    for folder in args.folder + args.long:
        if not os.path.isdir(folder):
            raise R.UsageError(f"no folder {folder}; pass a reproduce.py --out folder or a folder of trainer runs")
    if args.export:
        if len(args.folder) != 1:
            raise R.UsageError("--export copies one study folder; pass one")
        size = export_study(args.folder[0], args.export)
        print(f"exported {args.folder[0]} to {args.export} ({size / 1e6:.1f} MB)")
        return 0
    def task_scores(items, flag):
        out = {}
        for item in items:
            task, sep, value = item.partition("=")
            try:
                out[R.TASK_ALIASES.get(task.lower(), task.lower())] = float(value) if sep else float("x")
            except ValueError:
                raise R.UsageError(f"bad {flag} {item!r}; write TASK=SCORE, e.g. walker2d=95.3")
        return out
    overrides, levels = task_scores(args.expert_score, "--expert-score"), task_scores(args.expert_level, "--expert-level")
    hist = [R.parse_dataset(item)[:2] for item in args.hist_setting] or None
    preamble = None
    if args.preamble:
        try:
            with open(args.preamble) as f:
                preamble = f.read()
        except OSError as e:
            raise R.UsageError(f"cannot read --preamble {args.preamble} ({e.strerror}); pass a markdown file")
    _, pngs, notes = build_report(args.folder, args.final_evals, args.md, args.plots, overrides, hist,
                                  not args.no_plots, preamble, command_line(argv, args.folder),
                                  not args.no_dataset_files, args.long, levels)
    for n in notes:
        print(f"note: {n}", file=sys.stderr)
    md_path = args.md or os.path.join(args.folder[0], "report.md")
    print(f"wrote {md_path}" + (f" and {len(pngs)} plot(s) in {os.path.dirname(pngs[0])}" if pngs else ""))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except R.UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
