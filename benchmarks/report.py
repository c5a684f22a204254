"""Report of run folders: the paper's Table 1 with our cells beside its values, verdicts and figures (plots.py).

    python benchmarks/report.py FOLDER [FOLDER ...] [--fill DIR] [--final-evals K] [--md PATH] [--plots DIR]
    python benchmarks/report.py STUDY --export DIR     # a study's small files, to commit
    python benchmarks/report.py STUDY --long DIR       # runs of DIR only in the "Past 150k updates" section

A FOLDER is a reproduce.py study (STUDY/runs/<variant>__<task>-<setting>__s<seed>/) or any folder of plain
trainer run folders (config.json + progress.csv; the cell is read from config.json). The FOLDERs are pooled
(a run found twice is an error); a --fill DIR gives only the cells (task, setting, variant) that the folders
before it have no runs of, so a new folder of runs is one more entry on the command line. Score: mean ±
population std over the final K evaluations of every seed, pooled; by default K follows each run's length
(FINAL_RULE). Every verdict compares with one expert level per task (STANDING_RULE). Missing numbers show as
"not run" or "—", never filled in.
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
import textwrap

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import plots as P  # noqa: E402
import reproduce as R  # noqa: E402  (variants, paths, dataset names: one definition for both tools)

DASH = "—"
RUN_RE = re.compile(r"^(?P<variant>.+?)__(?P<task>[^-_]+)-(?P<setting>.+)__s(?P<seed>\d+)$")
TASK_ORDER = ["walker2d", "hopper", "halfcheetah", "door", "hammer", "pen", "relocate"]
SCORE = P.SCORE
EPISODES = "eval/episode_returns"  # one evaluation's episode returns, space-separated (both trainers write it)
# Gao et al. (2022), Table 1 (D4RL v0 data, 1M updates, 5 seeds; ER0 = its "Expert"): its seven columns of ours.
COLUMNS = ("bc", "pct_bc", "bear_ql", "td3bc", "pct_td3bc", "bear_pp", "td3bc_pp")
PAPER_TABLE1 = """
walker2d ER0 66.1 60.9 75.1 104.5 101.3 97.2 102.9
walker2d EM 11.3 7.4 56.1 101.6 11.6 74.1 104.3
walker2d ER1 7.1 2.6 68.9 98.8 13.6 94.5 104.1
walker2d ER3 0.8 0.9 2.2 14.2 3.5 95.1 104.3
walker2d ER5 1.0 1.2 5.2 8.6 19.9 87.0 104.4
walker2d ER7 3.4 1.9 -0.2 19.6 9.6 73.1 100.2
hopper ER0 111.7 111.8 61.5 112.2 112.3 111.4 112.3
hopper EM 77.0 1.7 85.1 112.0 1.4 110.3 112.1
hopper ER1 106.6 104.5 104.4 112.2 11.2 111.6 112.3
hopper ER3 25.8 34.8 82.0 112.1 2.3 104.8 112.2
hopper ER5 15.8 10.6 27.1 112.2 15.2 92.0 112.2
hopper ER7 9.6 10.0 10.0 112.0 0.6 45.8 112.1
halfcheetah ER0 105.8 105.5 103.8 105.3 105.6 104.5 105.9
halfcheetah EM 65.9 74.6 49.3 94.9 1.3 91.0 105.3
halfcheetah ER1 89.6 95.3 93.9 101.5 40.7 100.4 105.1
halfcheetah ER3 66.1 58.8 82.2 98.4 37.6 103.0 103.8
halfcheetah ER5 30.1 19.2 43.4 90.1 43.3 100.3 105.2
halfcheetah ER7 2.5 2.4 2.3 67.6 30.9 101.8 99.8
"""
PAPER = {(t, s, v): float(x) for t, s, *xs in (ln.split() for ln in PAPER_TABLE1.strip().splitlines())
         for v, x in zip(COLUMNS, xs)}
PAIRS = (("td3bc", "td3bc_pp"), ("bear_ql", "bear_pp"))  # (baseline, its ++ version)
ABLATIONS = ("td3bc", "td3bc_gp", "td3bc_cr", "td3bc_pp")  # not columns of the paper's table
# On Expert (ER0) the percentile baselines keep every transition (X = 100): they are BC and TD3+BC run for run.
SAME_ON_EXPERT = {"pct_bc": "bc", "pct_td3bc": "td3bc"}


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


def read_progress(path):
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        rows = [{k: tuple(x for x in map(_float, (v or "").split()) if math.isfinite(x)) if k == EPISODES
                 else _float(v) for k, v in row.items() if k is not None} for row in csv.DictReader(f)]
    return [r for r in rows if math.isfinite(r.get("step", math.nan))]


def read_json(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def planned(config):
    """The updates a config.json asks for (total_updates), or None."""
    n = config.get("total_updates") if isinstance(config, dict) else None
    return n if isinstance(n, int) and not isinstance(n, bool) else None


def finished(path, config, rows):
    """Whether a run is done: it was evaluated at the updates its config.json asks for (total_updates; the
    trainers evaluate at their last update, and --resume --total-updates N rewrites it); without that
    number, whether it wrote policy.pt (its last file). So a committed run needs no policy.pt to count."""
    n = planned(config)
    return any(r["step"] >= n for r in rows) if n is not None else os.path.isfile(os.path.join(path, "policy.pt"))


def _run(name, variant, task, setting, seed, path):
    rows, config = read_progress(os.path.join(path, "progress.csv")), read_json(os.path.join(path, "config.json"))
    return RunData(name, variant, task, setting, int(seed), path, rows, config, finished(path, config, rows))


def plain_run(path):
    """A trainer run folder not named by reproduce.py: its cell from config.json, or (None, why not)."""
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
    seed = cfg.get("seed", 0)
    return _run(R.run_name(slug, f"{task}-{setting}", seed), slug, task, setting, seed, path), None


def load_runs(folder):
    """(runs, notes): a study's runs/<name>/, else the plain run folders at any depth below `folder` (or itself)."""
    runs, notes, root = [], [], os.path.join(folder, "runs")
    if os.path.isdir(root) and (os.path.isfile(os.path.join(folder, "study.json"))
                                or any(RUN_RE.match(n) for n in os.listdir(root))):
        for name in sorted(os.listdir(root)):
            m, path = RUN_RE.match(name), os.path.join(root, name)
            if os.path.isdir(path):
                if m and m["variant"] in R.VARIANTS:
                    runs.append(_run(name, m["variant"], m["task"], m["setting"], m["seed"], path))
                else:
                    notes.append(f"ignored folder {R.cmd_path(path)} (not a <variant>__<task>-<setting>__s<seed> run)")
        return runs, notes
    for path, dirs, files in os.walk(folder):  # every folder with a config.json, not looking inside it
        dirs.sort()
        if "config.json" in files:
            dirs.clear()
            run, why = plain_run(path)
            runs += [run] if run else []
            notes += [] if run else [f"ignored run folder {R.cmd_path(path)}: {why}"]
    return runs, notes


def load_folders(folders, fill=()):
    """[(folder, manifest or None)], runs, notes. A run (cell and seed) found twice in `folders` is an error;
    each folder of `fill`, in order, adds the runs of the cells (task, setting, variant) that none before has."""
    out, runs, notes, seen = [], [], [], {}
    for i, folder in enumerate(dict.fromkeys(os.path.abspath(f) for f in [*folders, *fill])):
        found, more = load_runs(folder)
        notes += more
        if i >= len(folders):
            have = {(r.task, r.setting, r.variant) for r in runs}
            left = [r for r in found if (r.task, r.setting, r.variant) in have]
            found = [r for r in found if (r.task, r.setting, r.variant) not in have]
            notes += [f"{R.cmd_path(folder)}: {len(left)} run(s) left out, their cells come from the folders before it"
                      ] if left else []
        for r in found:
            if r.name in seen:
                raise R.UsageError(f"run {r.name} is in both {R.cmd_path(seen[r.name])} and {R.cmd_path(r.path)}; "
                                   f"pass each run once (remove or rename one of them)")
            seen[r.name] = r.path
        out.append((folder, read_json(os.path.join(folder, "study.json")), len(found)))
        runs += found
    if not runs:
        ignored = f" ({len(notes)} ignored, e.g. {notes[0]})" if notes else ""
        raise R.UsageError(f"no runs in {' '.join(R.cmd_path(f) for f, _, _ in out)}{ignored}: pass a reproduce.py --out "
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


@dataclasses.dataclass
class Cell:
    runs: list
    mean: float = None
    std: float = None
    finals: dict = dataclasses.field(default_factory=dict)  # {seed: mean of its final K}

    @property
    def seeds(self):
        return sorted(self.finals)


def make_cell(runs, k=None):
    """k: final evaluations per seed; None: each run's own final_k."""
    cell, values = Cell(runs), []
    for r in sorted(runs, key=lambda r: r.seed):
        scores = r.series(SCORE)[1]
        if scores:
            last = scores[-(k or final_k(len(scores))):]
            values += last
            cell.finals[r.seed] = sum(last) / len(last)
    if values:
        cell.mean, cell.std = mean_std(values)
    return cell


# ---------------------------------------------------------------- the fall rule (verdicts, past 150k)
LONG_AFTER = 150_000  # the study's length: the "past 150k" section covers runs that go beyond it
LONG_UNTIL = 500_000  # the long runs' length (investigations/long): the figure's axis reaches it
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


def fell(r):
    """Whether run r fell by FALL_RULE."""
    drop = held_levels(*r.series(SCORE))[2]
    return drop is not None and drop[0] > FALL_POINTS


HOLDS_WITHIN, FAILS_BELOW, COSTS_NOTHING = 10.0, 50.0, 5.0
STANDING_RULE = (f"a variant *holds* when its score is at least the expert level minus {HOLDS_WITHIN:g} and no seed "
                 f"falls ({FALL_RULE}); it *fails* when its score is below {FAILS_BELOW:g}; *falls* when a seed fell "
                 f"and it does not fail; *partial* otherwise")


def standing(cell, level):
    """'holds', 'fails', 'falls', 'partial' (STANDING_RULE), 'running' while a run is unfinished, 'no expert level'
    where holds and partial cannot be told apart, None unmeasured."""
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
    if level is None:
        return "no expert level"
    return "holds" if cell.mean >= level - HOLDS_WITHIN else "partial"


def pair_verdict(b, p, level, base="TD3+BC", plus="TD3BC++"):
    """One cell's verdict on the paper's two claims from the baseline's (b) and its ++ version's (p) cells."""
    bs, ps = standing(b, level), standing(p, level)
    if {bs, ps} & {None, "running", "no expert level"}:
        return None
    gap = p.mean - b.mean
    if bs == "holds" and ps == "holds":
        return f"both hold, {plus} ≥ {base} − {COSTS_NOTHING:g}" if gap >= -COSTS_NOTHING else f"both hold, {plus} lower"
    if ps == "holds":
        return f"{base} {bs}, {plus} holds"
    return f"{base} holds, {plus} {ps}" if bs == "holds" else f"neither {base} nor {plus} holds"


# ---------------------------------------------------------------- the expert level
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


def expert_reference(task, runs, read_datasets=True):
    """{"score", "label"} of a task's expert when no --expert-level gives it: the expert's held-out evaluation
    (in the policy file the runs' datasets name), else the expert episodes of a dataset file; score None and
    label why when neither is found."""
    configs = [r.config for r in sorted(runs, key=lambda r: (setting_key(r.setting), r.name)) if r.config]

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
                return {"score": got[0], "label": f"the expert's held-out evaluation, {got[1]} episodes, {R.cmd_path(path)}"}
    for cfg in configs if read_datasets else []:
        meta, path = cfg.get("dataset_metadata") or {}, R.abs_path(str(cfg.get("dataset", "")))
        if cfg.get("dataset") and os.path.isfile(path) and "ref_min_score" in meta:
            got = _dataset_expert_score(path, float(meta["ref_min_score"]), float(meta["ref_max_score"]))
            if got:
                return {"score": got[0], "label": f"the expert part of {R.cmd_path(path)}, {got[1]} complete episodes"}
    return {"score": None, "label": "no expert level found (no held-out evaluation in the expert policy file, no "
                                    "dataset file); pass --expert-level TASK=SCORE"}


# ---------------------------------------------------------------- the past-150k section
def past(runs):
    """The runs evaluated beyond LONG_AFTER updates or started for more, in table order."""
    return [r for r in sorted(runs, key=lambda r: (task_key(r.task), setting_key(r.setting), r.variant, r.seed))
            if r.series(SCORE)[0] and (r.series(SCORE)[0][-1] > LONG_AFTER or (planned(r.config) or 0) > LONG_AFTER)]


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
        goal = f" of {fmt_steps(planned(r.config))}" if (planned(r.config) or 0) > steps[-1] else ""
        failed = failed_episodes(r)
        out.append([run_label(r), fmt_steps(steps[-1]) + goal,
                    f"{m:.1f} ± {sd:.1f}", f"{plateau[0]:.1f} @ {fmt_steps(plateau[1])}" if plateau else DASH,
                    f"{worst_after[0]:.1f} @ {fmt_steps(worst_after[1])}" if worst_after else DASH,
                    f"{failed[0]} of {failed[1]} ({100 * failed[0] / failed[1]:.1f} %)" if failed else DASH,
                    DASH if drop is None else f"{drop[0]:.1f} ({fmt_steps(drop[1])} → {fmt_steps(drop[2])})",
                    "**fall**" if fell(r) else "no fall" + (" so far" if goal else "")])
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
    for r in (r for r in past(runs) if fell(r)):
        steps, values = r.series(SCORE)
        _, _, drop = held_levels(steps, values)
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


# ---------------------------------------------------------------- the markdown
def fmt_steps(n):
    return DASH if n is None else f"{n // 1000}k" if n >= 1000 and n % 1000 == 0 else str(n)


def fmt_score(cell):
    return DASH if cell is None or cell.mean is None else f"{cell.mean:.1f} ± {cell.std:.1f}"


def table(header, body):
    return "\n".join(["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
                     + ["| " + " | ".join(map(str, r)) + " |" for r in body])


def wrap(text, indent=""):
    """A paragraph in lines of at most 110 characters (markdown joins them again)."""
    return textwrap.fill(text, 110, subsequent_indent=indent, break_long_words=False, break_on_hyphens=False)


def table1(rows, cells, levels):
    """The Table 1 section's lines: one row per (task, setting), the paper's seven columns, a Total row."""
    def ours(t, s, v):
        """(cell, its text, the run it equals): the cell, else on Expert the BC / TD3+BC cell it equals."""
        same = SAME_ON_EXPERT.get(v) if s == "ER0" and v not in cells[(t, s)] else None
        c = cells[(t, s)].get(same or v)
        if c is None or not c.runs:
            return None, "not run"
        st = standing(c, levels[t]) or "no evaluation"
        text = f"{fmt_score(c)} ({len(c.seeds)}) {st}" if c.mean is not None else st
        return c, text + (f", = {R.VARIANTS[same].name}" if same else "")

    body, sums, running = [], {v: [] for v in COLUMNS}, {v: 0 for v in COLUMNS}
    for t, s in rows:
        line = [t, label(s)]
        for v in COLUMNS:
            c, text = ours(t, s, v)
            runs_on = standing(c, levels[t]) == "running"  # a running cell is shown, not summed
            sums[v].append(c.mean if c is not None and c.mean is not None and not runs_on else None)
            running[v] += runs_on
            line.append(text + (f" · {PAPER[(t, s, v)]:.1f}" if (t, s, v) in PAPER else ""))
        body.append(line)
    total, n = ["**Total**", f"{len(rows)} cells"], len(rows)
    for v in COLUMNS:
        got = [x for x in sums[v] if x is not None]
        paper = [PAPER.get((t, s, v)) for t, s in rows]
        base, more = dict((p, b) for b, p in PAIRS).get(v), [] if len(got) == n else [f"{len(got)} of {n} cells"]
        both = [(x, y) for x, y in zip(sums.get(base, []), sums[v]) if x is not None and y is not None]
        if both and sum(x for x, _ in both) > 0:
            up = 100 * (sum(y for _, y in both) / sum(x for x, _ in both) - 1)
            more.append(f"{up:+.1f} %" + ("" if len(both) == n else " there"))
        if running[v]:
            more.append(f"{running[v]} running, not summed")
        if got:
            text = f"{sum(got):,.1f}" + (f" ({'; '.join(more)})" if more else "")
        else:
            text = f"running ({running[v]} of {n} cells)" if running[v] else "not run"
        if None not in paper:
            text += f" · {sum(paper):,.1f}"
            if base and None not in (PAPER.get((t, s, base)) for t, s in rows):
                text += f" ({100 * (sum(paper) / sum(PAPER[(t, s, base)] for t, s in rows) - 1):+.1f} %)"
        total.append(text)
    head = ["Task", "Setting", *(R.VARIANTS[v].name for v in COLUMNS)]
    return table(head, body + [total]).splitlines()


def claims(rows, cells, levels):
    """The paper's two claims, counted over the cells with both variants of a pair."""
    out = []
    for base, plus in PAIRS:
        groups = {}
        for t, s in rows:
            got = pair_verdict(cells[(t, s)].get(base), cells[(t, s)].get(plus), levels[t],
                               R.VARIANTS[base].name, R.VARIANTS[plus].name)
            if got:
                groups.setdefault(got, []).append(f"{t} {label(s)}")
        out += [wrap(f"- {verdict}: {len(where)} ({', '.join(where)})", "  ") for verdict, where in
                sorted(groups.items(), key=lambda kv: -len(kv[1]))]
    counts = []
    for v in COLUMNS:
        st = [standing(cells[row].get(v), levels[row[0]]) for row in rows]
        st = [x for x in st if x not in (None, "running", "no expert level")]
        if st:
            counts.append(f"{R.VARIANTS[v].name} " + ", ".join(f"{w} {st.count(w)}" for w in
                                                                ("holds", "partial", "falls", "fails") if w in st))
    return ([wrap("Verdicts per column: " + "; ".join(counts) + "."), ""] if counts else []) + out


def ablations(rows, cells, levels):
    """TD3+BC, +GP, +CR, TD3BC++ where GP or CR alone ran: each seed's final score too."""
    mine = [row for row in rows if any(v in cells[row] for v in ABLATIONS[1:3])]
    if not mine:
        return []

    def text(c, level):
        if c is None or c.mean is None:
            return DASH
        seeds = ", ".join(f"{x:.1f}" for x in c.finals.values())
        return f"{fmt_score(c)} {standing(c, level)}" + (f" ({seeds})" if len(c.finals) > 1 else "")
    return table(["Task", "Setting", *(R.VARIANTS[v].name for v in ABLATIONS)],
                 [[t, label(s), *(text(cells[(t, s)].get(v), levels[t]) for v in ABLATIONS)] for t, s in mine]).splitlines()


def sources(folders, cells):
    """Which folder gave which runs: one entry per folder, or one per parent whose every entry (but a README)
    is among the folders, as PARENT/* gives them."""
    by, given = {}, {f for f, _, _ in folders}
    for folder, _, n in folders:
        parent = os.path.dirname(folder)
        entries = [e for e in os.listdir(parent) if not e.lower().startswith("readme")]
        key = parent if len(entries) > 1 and all(os.path.join(parent, e) in given for e in entries) else folder
        by[key] = by.get(key, 0) + n
    runs = {os.path.abspath(r.path): c for row in cells.values() for c in row.values() for r in c.runs}
    out = []
    for key, n in by.items():
        ups = sorted({max(r.updates for r in c.runs) for p, c in runs.items() if p.startswith(key + os.sep)})
        span = f", {fmt_steps(ups[0])}" + (f"–{fmt_steps(ups[-1])}" if len(ups) > 1 else "") + " updates" if ups else ""
        out.append(f"`{R.cmd_path(key)}/` {n} runs{span}")
    return "; ".join(out)


def speeds(folders):
    """Median updates/s per variant over the finished runs with a wall clock in study.json."""
    by = {}
    for folder, manifest, *_ in folders:
        for rec in (manifest or {}).get("runs", []):
            path = os.path.join(folder, "runs", rec.get("name", ""))
            cfg = read_json(os.path.join(path, "config.json")) or {}
            if rec.get("wall_s_total") and cfg.get("total_updates") and \
                    finished(path, cfg, read_progress(os.path.join(path, "progress.csv"))):
                by.setdefault(rec["variant"], []).append(cfg["total_updates"] / rec["wall_s_total"])
    return {s: (len(v), sorted(v)[len(v) // 2]) for s, v in by.items()}


def build_report(folders, final_evals=None, md_path=None, plot_dir=None, hist_rows=None, plots=True, preamble=None,
                 command=None, read_datasets=True, long_folders=(), expert_levels=None, fill=()):
    """Write the markdown report (and the figures); returns (text, [png paths], notes). final_evals: K, or None
    for each run's final_k. preamble: the page's own text, where a line <!-- report NAME --> places the section
    NAME (table1, claims, ablations, figures, past, speed) and <!-- report --> the rest (default: after it).
    long_folders: runs for the "past 150k" section only. expert_levels: {task: level}, else expert_reference."""
    folders = [folders] if isinstance(folders, (str, os.PathLike)) else list(folders)
    folders, runs, notes = load_folders(folders, fill)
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
    rows = sorted({(r.task, r.setting) for r in runs}, key=lambda r: (task_key(r[0]), setting_key(r[1])))
    cells = {row: {} for row in rows}
    for r in runs:
        cells[(r.task, r.setting)].setdefault(r.variant, []).append(r)
    cells = {row: {v: make_cell(got, final_evals) for v, got in sorted(c.items(), key=lambda kv: list(R.VARIANTS).index(kv[0]))}
             for row, c in cells.items()}
    levels, named = {}, {}
    for task in dict.fromkeys(t for t, _ in rows):
        if task in (expert_levels or {}):
            levels[task], why = expert_levels[task], "given with --expert-level"
        else:
            ref = expert_reference(task, [r for r in runs + extra if r.task == task], read_datasets)
            levels[task], why = ref["score"], ref["label"]
        named.setdefault(why, []).append(f"{task} {DASH if levels[task] is None else f'{levels[task]:.1f}'}")
    named = "; ".join(f"{', '.join(tasks)} ({why})" for why, tasks in named.items())
    names = " ".join(shlex.quote(R.cmd_path(f)) for f, _, _ in folders)
    command = command or f"python benchmarks/report.py {names}" + (f" --final-evals {final_evals}" if final_evals else "")
    ks = sorted({final_k(len(r.series(SCORE)[1])) for r in runs if r.series(SCORE)[1]}) or [1]
    final_text = (f"the final K = {final_evals} evaluations of every seed (all of them where a run has fewer)"
                  if final_evals else f"the final K evaluations of every seed, {FINAL_RULE}; here K = {ks[0]}"
                  + (f"–{ks[-1]}" if len(ks) > 1 else ""))
    long_note = f" (and {len(extra)} for the past-{fmt_steps(LONG_AFTER)} section only)" if extra else ""
    sec = {"written": [f"Written by `{command}` from {len(runs)} run folders in {len(folders)} folder(s){long_note}."]}
    sec["table1"] = ["## Table 1: normalised score", "", *table1(rows, cells, levels), "", wrap(
                     f"Each cell: ours, mean ± std over {final_text}, pooled (population std; in brackets the seeds), and "
                     f"its verdict · the paper's mean (D4RL v0, 1M updates, 5 seeds). Total: the sum over the cells "
                     f"(ours where every run has finished; a running cell is shown, not summed), the ++ variants' change "
                     f"against their base over the cells both finished. "
                     f"Verdicts: {STANDING_RULE}. Expert level: {named}. Runs: {sources(folders, cells)}.")]
    said = claims(rows, cells, levels)
    sec["claims"] = ["## The paper's two claims, cell by cell", "", *said] if said else []
    abl = ablations(rows, cells, levels)
    sec["ablations"] = ["## GP and CR alone", "", *abl, "", "Score and verdict as in Table 1; in brackets each seed's "
                        "final score."] if abl else []
    pngs, sec["past"] = [], []
    if beyond:
        at_fall = fall_diagnostics(beyond)
        sec["past"] = [
            f"## Past {fmt_steps(LONG_AFTER)} updates", "", wrap(
            f"Runs that went beyond {fmt_steps(LONG_AFTER)} updates or were started for more (updates: reached of "
            f"planned), each seed on its own. Final 5: mean ± population std of the last 5 evaluations. Episodes < "
            f"{FAILED_BELOW:g}: evaluation episodes after {fmt_steps(LONG_AFTER)} whose own normalised score is below "
            f"{FAILED_BELOW:g}, of all its episodes there. Rule: {FALL_RULE}. Steps name a window's first evaluation."), "",
            table(["Run", "Updates", "Final 5", f"Plateau (held {HELD})", f"Worst {HELD} after {fmt_steps(LONG_AFTER)}",
                   f"Episodes < {FAILED_BELOW:g} after {fmt_steps(LONG_AFTER)}", "Largest drop (plateau → stretch)",
                   "Verdict"], long_runs(beyond)), "",
            *(["### At the fall", "", wrap(f"Each fallen run's plateau window and fall stretch: means over the {HELD} "
               f"evaluations of each; episodes: lowest – highest return of their episodes (how many). Q of the "
               f"held-out dataset actions; ‖∇ₐQ₁‖ and divergence ‖π(s) − a‖² (75th percentile) on held-out states."), "",
               table(["Run", "Window", "Score", "Episodes", *(name for _, name, _ in AT_FALL)], at_fall)] if at_fall
              else ["No run fell by the rule, so there is no table of diagnostics at a fall."])]
        if plots and have_matplotlib():
            groups = {}
            for r in beyond:
                groups.setdefault((r.task, r.setting), []).append(r)
            title, path, caption = P.plot_long(groups, {row: levels.get(row[0]) for row in groups}, plot_dir,
                                               LONG_AFTER, LONG_UNTIL, curve)
            sec["past"] += ["", f"![{title}]({os.path.relpath(path, os.path.dirname(md_path))})", "", wrap(caption + ".")]
            pngs.append(path)
    sp = speeds(folders)
    sec["speed"] = ["## Measured speed", "", wrap("Median updates/s of one finished run (evaluations included) from "
                    "the wall clocks in study.json; each study.json also holds its hardware, scale and commands."), "",
                    table(["Variant", "Runs", "Updates/s"], [[R.VARIANTS[s].name, n, f"{u:.0f}"] for s, (n, u) in
                                                          sorted(sp.items(), key=lambda kv: list(R.VARIANTS).index(kv[0]))])
                    ] if sp else []
    sec["figures"] = ["## Figures", ""]
    if not plots:
        sec["figures"].append("Plots not requested.")
    elif not have_matplotlib():
        msg = f"Plots not drawn: matplotlib is not installed. `pip install matplotlib`, then run `{command}` again."
        sec["figures"].append(msg)
        notes.append(msg)
    else:
        made = P.plot_all(rows, cells, levels, plot_dir, curve, fmt_steps, setting_key, hist_rows)
        drawn = {t for t, _, _ in made}
        notes += [f"no Q histogram for {t} {s}: it needs q_values.npz of a TD3+BC run and a TD3+BC+GP or TD3BC++ run "
                  f"(or BEAR-QL and BEAR++) of that setting; drop that --hist-setting or run them"
                  for t, s in hist_rows or [] if not any(f"{t} {s}" in d for d in drawn if d.startswith("Q values"))]
        for title, path, caption in made:
            sec["figures"] += [f"![{title}]({os.path.relpath(path, os.path.dirname(md_path))})", "",
                               wrap(f"*{title}*: {caption}."), ""]
            pngs.append(path)
        sec["figures"] += [] if made else [f"{DASH} (no data to plot)"]
    order = ("written", "table1", "claims", "ablations", "past", "speed", "figures")
    text = preamble if preamble is not None else "# Report\n\n<!-- report -->\n"
    placed = {name for name in order if f"<!-- report {name} -->" in text}
    for name in placed:
        text = text.replace(f"<!-- report {name} -->", "\n".join(sec[name]).strip("\n"))
    rest = "\n\n".join("\n".join(sec[n]).strip("\n") for n in order if n not in placed and sec[n])
    text = text.replace("<!-- report -->", rest) if "<!-- report -->" in text else text.rstrip() + "\n\n" + rest + "\n"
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
        files = [(os.path.join(r.path, n), os.path.join(tmp, "runs", r.name, n)) for r in runs for n in EXPORT_FILES]
        files += [(os.path.join(study, "study.json"), os.path.join(tmp, "study.json"))]
        for src, dst in files:
            os.makedirs(os.path.dirname(dst), exist_ok=True)
            if os.path.isfile(src):
                shutil.copy2(src, dst)
                size += os.path.getsize(src)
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
    p.add_argument("--fill", action="append", default=[], metavar="DIR",
                   help="runs of DIR for the cells (task, setting, variant) the folders before it have none of; repeatable")
    p.add_argument("--export", type=str, default=None, metavar="DIR",
                   help="copy the study's small files (study.json and each run's config.json, progress.csv, "
                        "q_values.npz; no policies, checkpoints, logs, datasets) into DIR and write no report")
    p.add_argument("--long", action="append", default=[], metavar="DIR",
                   help="folder of runs beyond 150k updates for the past-150k section only (not pooled in Table 1)")
    p.add_argument("--final-evals", type=int, default=None,
                   help=f"K: final evaluations per seed in the score (default: {FINAL_RULE})")
    p.add_argument("--md", type=str, default=None, help="markdown output (default FOLDER/report.md)")
    p.add_argument("--plots", type=str, default=None, help="folder for the PNGs (default FOLDER/plots)")
    p.add_argument("--no-plots", action="store_true", help="write the tables only")
    p.add_argument("--preamble", type=str, default=None, metavar="FILE",
                   help="the page's own markdown; lines <!-- report NAME --> and <!-- report --> place the report")
    p.add_argument("--expert-level", action="append", default=[], metavar="TASK=SCORE",
                   help="the task's expert level, which every verdict and figure compares with (default: the expert's "
                        "held-out evaluation, else the dataset's expert episodes)")
    p.add_argument("--no-dataset-files", action="store_true",
                   help="do not read the dataset files the runs name (their expert episodes), so the page depends on "
                        "the given folders and the expert policy files only")
    p.add_argument("--hist-setting", action="append", default=[], metavar="TASK:SETTING",
                   help="setting of a Q histogram (Fig. 6), repeatable (default: the largest random share with both runs)")
    args = p.parse_args(argv)
    if args.final_evals is not None and args.final_evals < 1:
        raise R.UsageError(f"--final-evals must be >= 1, got {args.final_evals}")
    for folder in args.folder + args.long + args.fill:
        if not os.path.isdir(folder):
            raise R.UsageError(f"no folder {folder}; pass a reproduce.py --out folder or a folder of trainer runs")
    if args.export:
        if len(args.folder) != 1:
            raise R.UsageError("--export copies one study folder; pass one")
        size = export_study(args.folder[0], args.export)
        print(f"exported {args.folder[0]} to {args.export} ({size / 1e6:.1f} MB)")
        return 0
    levels = {}
    for item in args.expert_level:
        task, sep, value = item.partition("=")
        try:
            levels[R.TASK_ALIASES.get(task.lower(), task.lower())] = float(value) if sep else float("x")
        except ValueError:
            raise R.UsageError(f"bad --expert-level {item!r}; write TASK=SCORE, e.g. walker2d=85.2")
    hist = [R.parse_dataset(item)[:2] for item in args.hist_setting] or None
    preamble = None
    if args.preamble:
        try:
            with open(args.preamble) as f:
                preamble = f.read()
        except OSError as e:
            raise R.UsageError(f"cannot read --preamble {args.preamble} ({e.strerror}); pass a markdown file")
    _, pngs, notes = build_report(args.folder, args.final_evals, args.md, args.plots, hist, not args.no_plots, preamble,
                                  command_line(argv, args.folder), not args.no_dataset_files, args.long, levels, args.fill)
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
