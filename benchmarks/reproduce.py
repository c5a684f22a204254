"""Reproduce the central result of Gao et al. (2022), Table 1 and Figures 3-6, on locally built data.

A study is a grid of algorithm variants x datasets (task x setting) x seeds. Every cell is one run of
td3bc_pp.py or bear_pp.py, started as its own process with one torch thread; up to --jobs run at
once. The datasets are built first (once; an existing file is reused) with make_contaminated.py.

    # one cell of the study (docs/results-walker2d-ER5-s0.md): 5 variants x walker2d ER5 x seed 0 at
    # 150k updates (on locally made data TD3+BC's critic diverged after ~90k updates there)
    python benchmarks/reproduce.py --variants TD3BC++ +GP TD3+BC +CR BC --datasets walker2d:ER5 \\
        --seeds 0 --updates 150000 --eval-every 10000 --dataset-size 1000000 --gp-closed-form --jobs 2 \\
        --out runs/study
    python benchmarks/report.py runs/study                    # table, verdicts, plots
    python benchmarks/reproduce.py ... --dry-run              # the commands; what is done already

Cost, measured (docs/results-walker2d-ER5-s0.md): that cell took 2 h 6 min with --jobs 2 on a 2-core
Intel Xeon beside one more process (TD3BC++ and +GP 34 updates/s, TD3+BC and +CR 80, BC ~120; building the
1M-transition dataset 154 s). BEAR-QL costs ~8x TD3+BC's time per update (docs/performance.md). The grid
(3 datasets x 3 seeds, 5 TD3 variants) is therefore ~18 h on such a machine: run it in parts
(--seeds, --datasets) and pool them with report.py.

Layout of the study folder --out:
    study.json                                  manifest: commands, scale, hardware, statuses
    runs/<variant>__<task>-<setting>__s<seed>/  one trainer run folder (config.json, progress.csv, ...)
    logs/<run>.log, logs/build__<task>-<setting>.log   stdout and stderr of every process

Rerunning the same command continues the study: a finished run (policy.pt) is skipped, a run with
checkpoint.pt but not finished is continued with `--resume`, a run folder interrupted before its
first checkpoint is cleared and started again. Rerunning with a larger --updates extends finished runs
from their last checkpoint (`--resume RUN --total-updates N`; the rows already written stay as they
are); a run made longer than --updates is kept at its own length, with a warning. Ctrl-C stops all children (SIGINT, then SIGTERM).
A failed run is listed at the end with its log; the exit code is then 1.
"""
import argparse
import dataclasses
import json
import os
import platform
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass(frozen=True)
class Variant:
    slug: str  # folder-name form
    name: str  # the paper's name (table column)
    script: str
    flags: tuple


# The paper's variants, each one command line (README "Baselines", docs/bear.md), in table order.
VARIANTS = {v.slug: v for v in (
    Variant("bc", "BC", "td3bc_pp.py", ("--alpha", "0", "--gp-lambda", "0", "--no-cr")),
    Variant("td3bc", "TD3+BC", "td3bc_pp.py", ("--gp-lambda", "0", "--no-cr")),
    Variant("td3bc_gp", "TD3+BC+GP", "td3bc_pp.py", ("--no-cr",)),
    Variant("td3bc_cr", "TD3+BC+CR", "td3bc_pp.py", ("--gp-lambda", "0")),
    Variant("td3bc_pp", "TD3BC++", "td3bc_pp.py", ()),
    Variant("bear_ql", "BEAR-QL", "bear_pp.py", ("--gp-lambda", "0", "--no-cr")),
    Variant("bear_pp", "BEAR++", "bear_pp.py", ()),
)}
_ALIASES = {"+gp": "td3bc_gp", "+cr": "td3bc_cr", "gp": "td3bc_gp", "cr": "td3bc_cr",
            "td3bc+gp": "td3bc_gp", "td3bc+cr": "td3bc_cr", "bear": "bear_ql", "bearql": "bear_ql"}

# Settings of the paper (Appendix A): ER-k = the final k*10 % of the expert data replaced by random
# transitions; EM = expert and medium data side by side. `--local` builds them from the bundled
# policies experts/<task>_expert.pt (+ <task>_medium.pt) and uniform random actions.
PAPER_SETTINGS = {"ER1": 0.1, "ER3": 0.3, "ER5": 0.5, "ER7": 0.7, "EM": None}
LOCAL_TASKS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
TASK_ALIASES = {"walker": "walker2d", "cheetah": "halfcheetah"}
DEFAULT_DATASETS = ["walker2d:ER5", "walker2d:ER7", "halfcheetah:ER7"]
STALE_OK = ("config.json", "progress.csv", "q_values.npz")  # what a run writes before its first checkpoint


class UsageError(Exception):
    """Bad flags: main() prints `error: ...` and exits with 2."""


@dataclasses.dataclass
class Scale:
    updates: int = 1_000_000  # paper Sec. 6.1
    eval_every: int = 5000
    eval_episodes: int = 10
    save_every: int = 50_000
    dataset_size: int = 1_000_000


@dataclasses.dataclass
class Dataset:
    key: str  # "<task>-<setting>", as in the run folder names
    task: str
    setting: str
    ratio: float  # share of non-expert transitions (None for EM)
    path: str  # as the commands name it (relative to the repository root where it lies inside)
    build: list = None  # make_contaminated.py command, None for a prebuilt --dataset-file


@dataclasses.dataclass
class Run:
    name: str
    variant: str
    task: str
    setting: str
    seed: int
    dataset: str
    run_dir: str
    log: str
    command: list  # a fresh start
    resume_command: list
    updates: int = 0  # the study's --updates for this run


# ----------------------------------------------------------------------------------------------
# The grid and its commands
# ----------------------------------------------------------------------------------------------
def cmd_path(path):
    """A path as the commands give it: relative to the repository root (the children's working
    folder) when it lies inside it, else absolute."""
    path = os.path.abspath(path)
    rel = os.path.relpath(path, ROOT)
    return path if rel == ".." or rel.startswith(".." + os.sep) else rel


def abs_path(path):
    """A path from a command (relative to the repository root) as an absolute path."""
    return path if os.path.isabs(path) else os.path.join(ROOT, path)


def parse_variant(text):
    key = text.strip().lower()
    key = _ALIASES.get(key, key)
    for v in VARIANTS.values():
        if key in (v.slug, v.name.lower(), v.name.lower().replace("+", "p")):
            return v.slug
    raise UsageError(f"unknown variant {text!r}; choose from {', '.join(v.name for v in VARIANTS.values())} "
                     f"(or {', '.join(VARIANTS)})")


def parse_dataset(spec):
    """'walker2d:ER5' -> ('walker2d', 'ER5', 0.5); 'walker2d:EM' -> (.., 'EM', None);
    free forms 'walker2d:0.4', 'walker2d:40%' and 'walker2d:ER4' -> ('walker2d', 'ER4', 0.4)."""
    task, sep, setting = spec.partition(":")
    task = TASK_ALIASES.get(task.strip().lower(), task.strip().lower())
    setting = setting.strip()
    if not sep or not task or not setting or "-" in task or "_" in task:
        raise UsageError(f"bad dataset {spec!r}; write TASK:SETTING, e.g. walker2d:ER5 (settings "
                         f"{'/'.join(PAPER_SETTINGS)}, or a random share such as walker2d:0.4)")
    upper = setting.upper()
    if upper == "EM":
        return task, "EM", None
    m = re.fullmatch(r"ER(\d+(?:\.\d+)?)", upper)
    try:
        if m:
            ratio = float(m.group(1)) / 10
        elif setting.endswith("%"):
            ratio = float(setting[:-1]) / 100
        else:
            ratio = float(setting)
    except ValueError:
        ratio = None
    if ratio is None or not 0 <= ratio <= 1:
        raise UsageError(f"bad setting {setting!r} in {spec!r}; use ER1/ER3/ER5/ER7/EM or a random share "
                         f"in [0, 1] such as 0.4 (or 40%)")
    return task, f"ER{round(ratio * 10, 4):g}", ratio


def plan_datasets(specs, files, size, data_dir=os.path.join(ROOT, "data")):
    """The datasets of the study. `specs` are TASK:SETTING strings, `files` maps TASK:SETTING to a
    prebuilt file (--dataset-file); a spec without a file is built into
    <data_dir>/<task>-<setting>-<size>.npz."""
    prebuilt = {}
    for spec, path in files:
        task, setting, ratio = parse_dataset(spec)
        prebuilt[f"{task}-{setting}"] = (task, setting, ratio, cmd_path(path))
    out, seen = [], set()
    for spec in list(specs) + [spec for spec, _ in files]:
        task, setting, ratio = parse_dataset(spec)
        key = f"{task}-{setting}"
        if key in seen:
            continue
        seen.add(key)
        if key in prebuilt:
            out.append(Dataset(key, task, setting, ratio, prebuilt[key][3]))
            continue
        if task not in LOCAL_TASKS:
            raise UsageError(f"no bundled policies to build {spec!r} locally (tasks: {', '.join(LOCAL_TASKS)}); "
                             f"build it with make_contaminated.py and pass --dataset-file {spec}=PATH")
        path = cmd_path(os.path.join(data_dir, f"{key}-{size}.npz"))
        if setting in PAPER_SETTINGS:
            build = ["python", "make_contaminated.py", "--paper", task, setting, "--local", "--size", str(size),
                     "--out", path]
        else:  # the same recipe as --paper ... --local, at a share the paper did not use
            expert = cmd_path(os.path.join(ROOT, "experts", f"{task}_expert.pt"))
            build = ["python", "make_contaminated.py", "--expert", f"policy:{expert}"]
            if ratio > 0:
                build += ["--non-expert", f"random:{LOCAL_TASKS[task]}"]
            build += ["--ratio", f"{ratio:g}", "--task", task, "--size", str(size), "--out", path]
        out.append(Dataset(key, task, setting, ratio, path, build))
    return out


def script_supports(script, flag):
    """Whether a trainer defines `flag` (read from its source, so nothing is imported)."""
    try:
        with open(os.path.join(ROOT, script)) as f:
            return f'"{flag}"' in f.read()
    except OSError:
        return False


def run_name(variant, dataset_key, seed):
    return f"{variant}__{dataset_key}__s{seed}"


def build_commands(variants, datasets, seeds, scale, out, extra=(), extra_td3bc=(), extra_bear=(),
                   gp_closed_form=False, preset=None, device=None):
    """One Run per variant x dataset x seed, with its fresh and resume commands (argv lists that start
    with "python" and run in the repository root)."""
    runs_dir, logs_dir = os.path.join(out, "runs"), os.path.join(out, "logs")
    runs = []
    for ds in datasets:
        for slug in variants:
            v = VARIANTS[slug]
            for seed in seeds:
                name = run_name(slug, ds.key, seed)
                cmd = ["python", v.script, *v.flags, "--dataset", ds.path, "--seed", str(seed),
                       "--total-updates", str(scale.updates), "--eval-every", str(scale.eval_every),
                       "--eval-episodes", str(scale.eval_episodes), "--save-every", str(scale.save_every),
                       "--threads", "1"]
                if preset:
                    cmd += ["--preset", preset]
                if gp_closed_form and script_supports(v.script, "--gp-closed-form"):
                    cmd += ["--gp-closed-form"]
                if device:
                    cmd += ["--device", device]
                cmd += [*extra, *(extra_td3bc if v.script == "td3bc_pp.py" else extra_bear)]
                cmd += ["--runs-dir", cmd_path(runs_dir), "--run-name", name]
                run_dir = cmd_path(os.path.join(runs_dir, name))
                resume = ["python", v.script, "--resume", run_dir] + (["--device", device] if device else [])
                runs.append(Run(name, slug, ds.task, ds.setting, seed, ds.path, run_dir,
                                cmd_path(os.path.join(logs_dir, name + ".log")), cmd, resume, scale.updates))
    return runs


def run_state(run_dir, updates=None):
    """'done' (policy.pt and every update the run was asked for: skip), 'extend' (finished or
    checkpointed with fewer --total-updates than `updates`: continued to `updates`), 'resume'
    (checkpoint.pt, not finished), 'restart' (a folder that stopped before its first checkpoint:
    cleared, then a fresh start) or 'fresh' (no folder). A run made with more updates than asked is
    kept at its own length (scale_warnings says so)."""
    run_dir = abs_path(run_dir)
    has_ckpt = os.path.isfile(os.path.join(run_dir, "checkpoint.pt"))
    made = saved_updates(run_dir)
    if has_ckpt and updates is not None and made is not None and made < updates:
        return "extend"
    if os.path.isfile(os.path.join(run_dir, "policy.pt")):
        last = last_update(run_dir)
        # policy.pt is rewritten at the end of a run; an extension stopped half-way still holds the
        # shorter run's policy.pt, with progress.csv short of the new length.
        if not has_ckpt or made is None or last is None or last >= made:
            return "done"
    if has_ckpt:
        return "resume"
    return "restart" if os.path.isdir(run_dir) else "fresh"


def next_command(run):
    """(state, argv or None): what to run now for this run."""
    state = run_state(run.run_dir, run.updates or None)
    if state == "extend":
        return state, run.resume_command + ["--total-updates", str(run.updates)]
    return state, {"done": None, "resume": run.resume_command}.get(state, run.command)


def clear_stale(run_dir):
    """Empty a run folder that has no checkpoint yet, so the trainer can start it again. Only the
    files a run writes before its first checkpoint are removed; anything else is left and reported."""
    run_dir = abs_path(run_dir)
    names = os.listdir(run_dir)
    unknown = [n for n in names if n not in STALE_OK and not n.endswith(".tmp")
               and not n.startswith("events.out.tfevents")]
    if unknown:
        raise OSError(f"{run_dir} has no checkpoint.pt but holds {', '.join(sorted(unknown))}; "
                      f"remove the folder to start that run again")
    shutil.rmtree(run_dir)


def saved_updates(run_dir):
    try:
        with open(os.path.join(abs_path(run_dir), "config.json")) as f:
            return json.load(f).get("total_updates")
    except (OSError, ValueError, AttributeError):
        return None


def last_update(run_dir):
    """The update of the last row of the run's progress.csv (None when there is none)."""
    try:
        with open(os.path.join(abs_path(run_dir), "progress.csv")) as f:
            return int(f.read().strip().splitlines()[-1].split(",")[0])
    except (OSError, IndexError, ValueError):
        return None


def scale_warnings(plan, scale):
    """Runs made with more --total-updates than this study asks for stay at their own length (the
    trainer keeps a run's saved flags; said, not hidden). Shorter ones are extended, not warned about."""
    out = []
    for run, state, _ in plan:
        made = saved_updates(run.run_dir) if state in ("done", "resume") else None
        if made is not None and made != scale.updates:
            out.append(f"{run.name} was made with --total-updates {made} (this study asks {scale.updates}); "
                       f"it {'is kept' if state == 'done' else 'resumes'} at {made}; delete "
                       f"{run.run_dir} to rerun it at the new scale")
    return out


def progress_text(run_dir):
    """'(update 15000/100000)' from the run's progress.csv and config.json, '' when unknown."""
    last = last_update(run_dir)
    return "" if last is None else f"(update {last}/{saved_updates(run_dir) or '?'})"


def last_line(log):
    """The last line of a log that is not one of reproduce.py's own '===' lines ('' if none)."""
    try:
        with open(abs_path(log), errors="replace") as f:
            lines = [ln.strip() for ln in f.read().splitlines()[-50:] if ln.strip() and not ln.startswith("=== ")]
        return lines[-1][:300] if lines else ""
    except (OSError, TypeError):
        return ""


def shell(cmd):
    return " ".join(shlex.quote(c) for c in cmd)


# ----------------------------------------------------------------------------------------------
# Hardware and the manifest
# ----------------------------------------------------------------------------------------------
def hardware_info(jobs):
    cpu, vector_isa = None, None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key = line.split(":", 1)[0].strip().lower()
                if key == "model name" and cpu is None:
                    cpu = line.split(":", 1)[1].strip()
                elif key == "flags" and vector_isa is None:  # the AVX levels decide torch's CPU kernels
                    vector_isa = sorted(flag for flag in line.split(":", 1)[1].split() if flag.startswith("avx"))
                if cpu is not None and vector_isa is not None:
                    break
    except OSError:
        pass
    from importlib.metadata import PackageNotFoundError, version
    libraries = {}
    for name in ("torch", "numpy", "gymnasium", "mujoco"):
        try:
            libraries[name] = version(name)
        except PackageNotFoundError:
            libraries[name] = None
    gpu = None
    if shutil.which("nvidia-smi"):
        try:
            gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                                 text=True, timeout=20).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            gpu = None
    return {"cpu_model": cpu or platform.processor() or platform.machine(), "cpu_cores": os.cpu_count(),
            "cpu_vector_isa": vector_isa, "platform": platform.platform(), "python": platform.python_version(),
            **libraries, "gpu": gpu, "threads_per_run": 1, "jobs": jobs}


def study_command(argv):
    """This study's reproduce.py command line, runnable as it stands (with a `cd` where it was started
    outside the repository root, as its relative paths are relative to that folder)."""
    cwd, me = os.getcwd(), os.path.abspath(__file__)
    rel = os.path.relpath(me, cwd)
    cmd = shell(["python", me if rel.startswith("..") else rel, *argv])
    return cmd if os.path.samefile(cwd, ROOT) else f"cd {shlex.quote(cwd)} && {cmd}"


def write_json(path, obj):
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def manifest(args, argv, scale, datasets, runs, records, hardware, previous, started=None):
    """study.json: everything needed to rerun the study and each of its rows."""
    prev_runs = {r["name"]: r for r in (previous or {}).get("runs", [])}
    out_runs = []
    for run in runs:
        rec = records.get(run.name, {})
        wall = rec.get("wall_s", 0.0) + prev_runs.get(run.name, {}).get("wall_s_total", 0.0)
        out_runs.append({"name": run.name, "variant": run.variant, "variant_name": VARIANTS[run.variant].name,
                         "task": run.task, "setting": run.setting, "seed": run.seed, "dataset": run.dataset,
                         "run_dir": run.run_dir, "log": run.log, "command": shell(run.command),
                         "resume_command": shell(run.resume_command), "state_before": rec.get("state"),
                         "status": rec.get("status", "pending"), "returncode": rec.get("returncode"),
                         "wall_s": rec.get("wall_s", 0.0), "wall_s_total": round(wall, 1)})
    # Runs and datasets of earlier invocations that this one does not name stay in the manifest.
    names = {r.name for r in runs}
    out_runs += [r for r in (previous or {}).get("runs", []) if r.get("name") not in names]
    out_data = [{"key": d.key, "task": d.task, "setting": d.setting, "ratio": d.ratio, "path": d.path,
                 "build_command": shell(d.build) if d.build else None,
                 "build_log": records.get("build__" + d.key, {}).get("log"),
                 "build_status": records.get("build__" + d.key, {}).get("status")} for d in datasets]
    keys = {d.key for d in datasets}
    out_data += [d for d in (previous or {}).get("datasets", []) if d.get("key") not in keys]
    slugs = list(args.variants) + [v["slug"] for v in (previous or {}).get("variants", [])
                                   if v.get("slug") in VARIANTS and v["slug"] not in args.variants]
    invocations = list((previous or {}).get("invocations", []))
    invocations.append({"argv": argv, "time": started, "jobs": args.jobs})
    return {"format": "study-v1", "tool": "benchmarks/reproduce.py",
            "command": study_command(argv), "command_cwd": os.getcwd(), "runs_cwd": ROOT, "python": sys.executable,
            "note": "the run and build commands start with `python` and run in runs_cwd (the repository root)",
            "scale": dataclasses.asdict(scale), "seeds": list(args.seeds),
            "variants": [{"slug": s, "name": VARIANTS[s].name, "script": VARIANTS[s].script,
                          "flags": list(VARIANTS[s].flags)} for s in slugs],
            "datasets": out_data,
            "extra": {"all": list(args.extra), "td3bc_pp.py": list(args.extra_td3bc),
                      "bear_pp.py": list(args.extra_bear), "gp_closed_form": args.gp_closed_form,
                      "preset": args.preset, "device": args.device},
            "hardware": hardware, "invocations": invocations, "runs": out_runs}


# ----------------------------------------------------------------------------------------------
# Processes: a pool of at most `jobs` children, each with its log; Ctrl-C stops them all
# ----------------------------------------------------------------------------------------------
class _Stop(Exception):
    pass


def _raise_stop(signum, frame):
    raise _Stop(signum)


def run_pool(tasks, jobs, poll=0.2, grace=20.0, describe=None, status_every=600.0):
    """Run `tasks` = [(key, argv, log_path)] with at most `jobs` at once. Returns
    ({key: {"returncode", "wall_s", "status"}}, interrupted). On Ctrl-C (or SIGTERM to this process)
    the children get SIGINT, then SIGTERM after `grace` s, then SIGKILL. Every `status_every` s a
    status line lists the running keys (with `describe(key)`, e.g. the update reached)."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    pending, running, results = list(tasks), {}, {}
    old_term = signal.signal(signal.SIGTERM, _raise_stop)
    t_status = time.time()
    try:
        while pending or running:
            if time.time() - t_status >= status_every:
                t_status = time.time()
                print(f"  [{time.strftime('%H:%M')}] {len(results)} ended, {len(running)} running, {len(pending)} "
                      f"waiting: " + ", ".join(f"{k} {describe(k) if describe else ''}".strip() for k in running),
                      flush=True)
            while pending and len(running) < jobs:
                key, argv, log = pending.pop(0)
                os.makedirs(os.path.dirname(abs_path(log)), exist_ok=True)
                f = open(abs_path(log), "a")
                f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')}  {shell(argv)}\n")
                f.flush()
                real = [sys.executable if a == "python" and i == 0 else a for i, a in enumerate(argv)]
                try:
                    proc = subprocess.Popen(real, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=env,
                                            start_new_session=True)
                except OSError as e:
                    f.write(f"cannot start: {e}\n")
                    f.close()
                    results[key] = {"returncode": None, "wall_s": 0.0, "status": "failed"}
                    print(f"  failed to start {key}: {e}", flush=True)
                    continue
                running[key] = (proc, f, time.time())
                f.write(f"=== pid {proc.pid}\n")
                f.flush()
                print(f"  started  {key}  (log {log})", flush=True)
            time.sleep(poll)
            for key, (proc, f, t0) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                f.close()
                del running[key]
                wall = time.time() - t0
                results[key] = {"returncode": rc, "wall_s": round(wall, 1), "status": "ok" if rc == 0 else "failed"}
                print(f"  {'finished' if rc == 0 else 'FAILED  '} {key}  ({wall:.0f} s, exit {rc})", flush=True)
        return results, False
    except (KeyboardInterrupt, _Stop):
        print(f"\ninterrupted: stopping {len(running)} running process(es) ...", flush=True)
        _stop_children(running, grace)
        for key, (proc, f, t0) in running.items():
            f.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')}  stopped by reproduce.py (interrupted)\n")
            f.close()
            results[key] = {"returncode": proc.returncode, "wall_s": round(time.time() - t0, 1),
                            "status": "interrupted"}
        return results, True
    finally:
        signal.signal(signal.SIGTERM, old_term)


def _stop_children(running, grace):
    def send(sig):
        for proc, _, _ in running.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, sig)  # each child leads its own process group
                except (ProcessLookupError, PermissionError):
                    pass

    for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        send(sig)
        deadline = time.time() + wait
        while time.time() < deadline and any(p.poll() is None for p, _, _ in running.values()):
            try:
                time.sleep(0.1)
            except KeyboardInterrupt:  # a second Ctrl-C: go to the next, harder signal now
                break
        if all(p.poll() is not None for p, _, _ in running.values()):
            return


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="variants: " + ", ".join(f"{v.name} ({v.slug}: {v.script} {' '.join(v.flags)})"
                                                              for v in VARIANTS.values()))
    p.add_argument("--variants", nargs="+", default=[v.slug for v in VARIANTS.values()],
                   help="BC TD3+BC +GP +CR TD3BC++ BEAR-QL BEAR++ (default: all)")
    p.add_argument("--datasets", nargs="+", default=None,
                   help=f"TASK:SETTING, SETTING in ER1/ER3/ER5/ER7/EM or a random share (walker2d:0.4); "
                        f"default {' '.join(DEFAULT_DATASETS)} (none when only --dataset-file is given)")
    p.add_argument("--dataset-file", action="append", default=[], metavar="TASK:SETTING=PATH",
                   help="use a prebuilt dataset file for TASK:SETTING (repeatable)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    s = Scale()
    p.add_argument("--updates", type=int, default=s.updates, help="training updates per run (paper: 1M)")
    p.add_argument("--eval-every", type=int, default=s.eval_every)
    p.add_argument("--eval-episodes", type=int, default=s.eval_episodes)
    p.add_argument("--save-every", type=int, default=s.save_every, help="checkpoint interval (resume points)")
    p.add_argument("--dataset-size", type=int, default=s.dataset_size,
                   help="expert dataset size N of the built datasets (make_contaminated.py --size)")
    p.add_argument("--data-dir", type=str, default=os.path.join(ROOT, "data"), help="where built datasets go")
    p.add_argument("--jobs", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                   else os.cpu_count(), help="parallel processes (default: the number of cores)")
    p.add_argument("--out", type=str, default=os.path.join(ROOT, "runs", "study"),
                   help="study folder (default runs/study, inside the git-ignored runs/)")
    p.add_argument("--gp-closed-form", action="store_true",
                   help="pass --gp-closed-form (same GP, faster) to the trainers that have it")
    p.add_argument("--preset", type=str, default=None, choices=["paper"], help="pass --preset paper (Table 6)")
    p.add_argument("--device", type=str, default=None, choices=["auto", "cpu", "cuda"], help="pass --device")
    p.add_argument("--extra", action="append", default=[], metavar="FLAGS",
                   help="flags for every training command, one quoted string: --extra='--batch-size 128'")
    p.add_argument("--extra-td3bc", action="append", default=[], metavar="FLAGS", help="flags for td3bc_pp.py only")
    p.add_argument("--extra-bear", action="append", default=[], metavar="FLAGS", help="flags for bear_pp.py only")
    p.add_argument("--dry-run", action="store_true", help="print the commands and what would be skipped; run nothing")
    args = p.parse_args(argv)
    for name in ("extra", "extra_td3bc", "extra_bear"):
        setattr(args, name, [tok for text in getattr(args, name) for tok in shlex.split(text)])
    return args


def check_args(args):
    for name in ("updates", "eval_every", "dataset_size", "jobs"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("eval_episodes", "save_every"):
        if getattr(args, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if len(set(args.seeds)) != len(args.seeds):
        raise UsageError(f"--seeds repeats a seed: {args.seeds}")
    files = []
    for item in args.dataset_file:
        spec, sep, path = item.partition("=")
        if not sep or not path:
            raise UsageError(f"bad --dataset-file {item!r}; write TASK:SETTING=PATH")
        if not os.path.isfile(path):
            raise UsageError(f"--dataset-file {item!r}: no such file {path}")
        files.append((spec, path))
    args.variants = list(dict.fromkeys(parse_variant(v) for v in args.variants))
    specs = args.datasets if args.datasets is not None else ([] if files else DEFAULT_DATASETS)
    for slug in args.variants:
        if not os.path.isfile(os.path.join(ROOT, VARIANTS[slug].script)):
            raise UsageError(f"{VARIANTS[slug].name} needs {VARIANTS[slug].script}, which is not in {ROOT}")
    return specs, files


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    specs, files = check_args(args)
    scale = Scale(args.updates, args.eval_every, args.eval_episodes, args.save_every, args.dataset_size)
    datasets = plan_datasets(specs, files, args.dataset_size, args.data_dir)
    if not datasets:
        raise UsageError("no datasets; pass --datasets TASK:SETTING ... or --dataset-file TASK:SETTING=PATH")
    out = os.path.abspath(args.out)
    runs = build_commands(args.variants, datasets, args.seeds, scale, out, args.extra, args.extra_td3bc,
                          args.extra_bear, args.gp_closed_form, args.preset, args.device)
    if args.gp_closed_form:
        lacking = sorted({VARIANTS[s].script for s in args.variants
                          if not script_supports(VARIANTS[s].script, "--gp-closed-form")})
        if lacking:
            print(f"note: {', '.join(lacking)} has no --gp-closed-form; its runs use the default GP", flush=True)

    by_name = {run.name: run for run in runs}
    builds = [d for d in datasets if d.build and not os.path.isfile(abs_path(d.path))]
    plan = [(run, *next_command(run)) for run in runs]
    n_state = {k: sum(1 for _, s, _ in plan if s == k) for k in ("fresh", "restart", "resume", "extend", "done")}
    print(f"study {cmd_path(out)}: {len(args.variants)} variant(s) x {len(datasets)} dataset(s) x "
          f"{len(args.seeds)} seed(s) = {len(runs)} runs ({n_state['done']} finished, {n_state['resume']} to resume, "
          f"{n_state['extend']} to extend to {scale.updates} updates, "
          f"{n_state['fresh'] + n_state['restart']} to start); {len(builds)} dataset(s) to build; {args.jobs} job(s)")
    if args.dry_run:
        for d in datasets:
            print(f"dataset {d.key}: " + (f"build  {shell(d.build)}" if d in builds else f"exists {d.path}"))
        for run, state, cmd in plan:
            print(f"[{state}] {run.name}: " + (shell(cmd) if cmd else f"skip ({run.run_dir}/policy.pt exists)"))
        for w in scale_warnings(plan, scale):
            print(f"warning: {w}")
        return 0

    os.makedirs(os.path.join(out, "runs"), exist_ok=True)
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    lock = take_lock(out)
    try:
        return _run_study(args, argv, out, scale, datasets, runs, by_name, builds, plan)
    finally:
        os.remove(lock)


def take_lock(out):
    """<out>/.lock holds the pid of the reproduce.py running this study; a second one refuses to start
    (it would train the same runs twice). A lock whose process is gone is taken over."""
    path = os.path.join(out, ".lock")
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                with open(path) as f:
                    pid = int(f.read().strip() or 0)
                os.kill(pid, 0)
            except (OSError, ValueError):
                os.remove(path)  # stale: its process is gone
                continue
            raise UsageError(f"another reproduce.py (pid {pid}) is running the study {cmd_path(out)}; wait for it "
                             f"or stop it (if it is gone, remove {cmd_path(path)})")
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return path
    raise UsageError(f"cannot take the lock {cmd_path(path)}; remove it if no reproduce.py is running")


def _run_study(args, argv, out, scale, datasets, runs, by_name, builds, plan):
    previous = None
    manifest_path = os.path.join(out, "study.json")
    if os.path.isfile(manifest_path):
        try:
            with open(manifest_path) as f:
                previous = json.load(f)
        except (OSError, ValueError):
            previous = None
    hardware = hardware_info(args.jobs)
    records, started = {}, time.strftime("%Y-%m-%d %H:%M:%S")

    def save():
        write_json(manifest_path, manifest(args, argv, scale, datasets, runs, records, hardware, previous, started))

    save()
    t0, interrupted = time.time(), False
    # 1. datasets
    failed_data = {}
    if builds:
        print(f"building {len(builds)} dataset(s) ...", flush=True)
        for d in builds:
            os.makedirs(os.path.dirname(abs_path(d.path)), exist_ok=True)
        tasks = [("build__" + d.key, d.build, cmd_path(os.path.join(out, "logs", f"build__{d.key}.log")))
                 for d in builds]
        results, interrupted = run_pool(tasks, args.jobs)
        for (key, _, log), d in zip(tasks, builds):
            res = results.get(key, {"status": "interrupted" if interrupted else "failed", "returncode": None})
            ok = res["status"] == "ok" and os.path.isfile(abs_path(d.path))
            records[key] = dict(res, log=log, status="ok" if ok else res["status"])
            if not ok:
                failed_data[d.path] = log
    # 2. runs
    tasks, warnings = [], scale_warnings(plan, scale)
    for run, state, cmd in plan:
        rec = records.setdefault(run.name, {"state": state, "log": run.log})
        if state == "done":
            rec["status"] = "skipped (finished)"
            continue
        if interrupted:
            rec["status"] = "not started (interrupted)"
            continue
        if run.dataset in failed_data:
            rec["status"] = "failed (dataset build failed)"
            rec["log"] = failed_data[run.dataset]
            continue
        if state == "restart":
            try:
                clear_stale(run.run_dir)
            except OSError as e:
                rec.update(status="failed", error=str(e))
                continue
        tasks.append((run.name, cmd, run.log))
    # The slow trainer first (BEAR-QL takes ~8x TD3+BC per update, docs/performance.md), so the pool ends evenly.
    tasks.sort(key=lambda t: VARIANTS[by_name[t[0]].variant].script != "bear_pp.py")
    save()
    if tasks and not interrupted:
        print(f"running {len(tasks)} run(s), {args.jobs} at a time ...", flush=True)
        results, interrupted = run_pool(tasks, args.jobs, describe=lambda k: progress_text(by_name[k].run_dir))
        for key, _, _ in tasks:
            res = results.get(key, {"status": "not started (interrupted)"})
            records[key].update(res)
            if res.get("status") == "ok":
                done = run_state(by_name[key].run_dir, by_name[key].updates) == "done"
                records[key]["status"] = "finished" if done else "failed (exit 0 but no policy.pt)"
    save()

    # 3. summary
    failed = [(k, r) for k, r in records.items() if str(r.get("status", "")).startswith("failed")]
    counts = {}
    for r in records.values():
        counts[r.get("status", "pending")] = counts.get(r.get("status", "pending"), 0) + 1
    print(f"\nstudy {cmd_path(out)} after {time.time() - t0:.0f} s: "
          + ", ".join(f"{n} {k}" for k, n in sorted(counts.items())))
    for w in warnings:
        print(f"warning: {w}")
    for key, r in failed:
        why = r.get("error") or (r["status"] if r.get("returncode") is None else f"exit {r['returncode']}")
        tail = last_line(r.get("log"))
        print(f"FAILED {key}: {why}; log {r.get('log')}" + (f"\n    {tail}" if tail else ""))
    print(f"manifest {cmd_path(manifest_path)}; report: python benchmarks/report.py {cmd_path(out)}")
    if interrupted:
        print("interrupted: run the same command again to resume (finished runs are skipped)")
        return 130
    return 1 if failed else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
