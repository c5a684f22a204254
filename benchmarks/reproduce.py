"""Reproduce Gao et al. (2022), Table 1 and Figures 3-6, on locally built data: plan the grid, run it.

A grid of variants x datasets (TASK:SETTING) x seeds, one run of td3bc_pp.py or bear_pp.py per cell (one
torch thread), on a local pool (--jobs at a time, default 1) or on Ray (--ray auto | local | HOST:PORT; each run
a task with num_cpus=1). The run folders are the state on both: rerunning the command skips finished
runs, resumes checkpointed ones, restarts those without a checkpoint and extends runs to a larger
--updates. Ctrl-C / SIGTERM passes SIGINT to the trainers (each saves a checkpoint); exit code 130.
A dataset is built by the first run that needs it, once per machine (a file lock), in --data-dir.

    python benchmarks/reproduce.py --variants TD3+BC TD3BC++ --datasets walker2d:ER5 --seeds 0 1 2 \
        --updates 150000 --eval-every 10000 --jobs 2 --out runs/study   # --dry-run: plan, cost
    python benchmarks/report.py runs/study

--out holds study.json (commands, scale, hardware, statuses), runs/<variant>__<task>-<setting>__s<seed>/
and logs/. Cluster set-up and costs: docs/reproduce.md.
"""
import argparse
import dataclasses
import fcntl
import json
import os
import platform
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA_DIR = os.path.join(ROOT, "data")  # where built datasets go by default (--data-dir)


@dataclasses.dataclass(frozen=True)
class Variant:
    slug: str  # folder-name form
    name: str  # the paper's name (table column)
    script: str
    flags: tuple
    top_percent: bool = False  # %BC / %TD3+BC: add --top-percent X, X the dataset's expert share (paper Sec. 6.1)


VARIANTS = {v.slug: v for v in (  # the paper's variants in table order (README, "The lab"; docs/bear.md)
    Variant("bc", "BC", "td3bc_pp.py", ("--alpha", "0", "--gp-lambda", "0", "--no-cr")),
    Variant("td3bc", "TD3+BC", "td3bc_pp.py", ("--gp-lambda", "0", "--no-cr")),
    Variant("td3bc_gp", "TD3+BC+GP", "td3bc_pp.py", ("--no-cr",)),
    Variant("td3bc_cr", "TD3+BC+CR", "td3bc_pp.py", ("--gp-lambda", "0")),
    Variant("td3bc_pp", "TD3BC++", "td3bc_pp.py", ()),
    Variant("bear_ql", "BEAR-QL", "bear_pp.py", ("--gp-lambda", "0", "--no-cr")),
    Variant("bear_pp", "BEAR++", "bear_pp.py", ()),
    Variant("pct_bc", "%BC", "td3bc_pp.py", ("--alpha", "0", "--gp-lambda", "0", "--no-cr"), top_percent=True),
    Variant("pct_td3bc", "%TD3+BC", "td3bc_pp.py", ("--gp-lambda", "0", "--no-cr"), top_percent=True),
)}
DEFAULT_VARIANTS = [s for s in VARIANTS if not VARIANTS[s].top_percent]  # the percentile baselines on request
_ALIASES = {"%bc": "pct_bc", "%td3+bc": "pct_td3bc", "pctbc": "pct_bc", "pcttd3bc": "pct_td3bc", "+gp": "td3bc_gp", "+cr": "td3bc_cr", "gp": "td3bc_gp", "cr": "td3bc_cr",
            "td3bc+gp": "td3bc_gp", "td3bc+cr": "td3bc_cr", "bear": "bear_ql", "bearql": "bear_ql"}
# Updates per second of one run (one torch thread, evaluations included, the closed-form GP), the median of
# the finished runs in docs/results/studies/ (150k updates, walker2d and halfcheetah): a 2-core Intel Xeon
# (AVX-512) with one or two study runs at a time beside other jobs, torch 2.13.0+cpu. BEAR from one run each.
# tests/test_repository.py recomputes them from those files. docs/results.md's "Measured speed" pools the Table 1
# grid's runs too (docs/results/table1/), which ran at about half these speeds on a later host of the same type.
MEASURED_UPDATES_PER_S = {"bc": 128, "td3bc": 88, "td3bc_gp": 50, "td3bc_cr": 123, "td3bc_pp": 52,
                          "bear_ql": 16, "bear_pp": 13}
MEASURED_UPDATES_PER_S.update(pct_bc=MEASURED_UPDATES_PER_S["bc"], pct_td3bc=MEASURED_UPDATES_PER_S["td3bc"])  # same update
MEASURED_ON = "a 2-core Intel Xeon (AVX-512), one or two runs at a time beside other jobs, one torch thread each"

# ER-k: the final k*10 % of the expert data replaced by random transitions; EM: expert + medium data.
PAPER_SETTINGS = {"ER1": 0.1, "ER3": 0.3, "ER5": 0.5, "ER7": 0.7, "EM": None}
LOCAL_TASKS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5", "halfcheetah": "HalfCheetah-v5"}
TASK_ALIASES = {"walker": "walker2d", "cheetah": "halfcheetah"}
DEFAULT_DATASETS = ["walker2d:ER5", "walker2d:ER7", "halfcheetah:ER7"]
STALE_OK = ("config.json", "progress.csv", "q_values.npz", "run.lock")  # what a run writes before its first checkpoint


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
    path: str  # as the commands name it
    build: list = None  # make_contaminated.py argv; None for a prebuilt --dataset-file
    needs: "Dataset" = None  # the dataset whose file the build reads (the task's Expert file, ER0)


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
    updates: int = 0


# ---------------------------------------------------------------- the grid and its commands
def cmd_path(path):
    """A path as the commands give it: relative to the repository root (the children's working folder)
    when it lies inside it, else absolute."""
    path = os.path.abspath(path)
    rel = os.path.relpath(path, ROOT)
    return path if rel == ".." or rel.startswith(".." + os.sep) else rel


def abs_path(path):
    return path if os.path.isabs(path) else os.path.join(ROOT, path)


def shell(cmd):
    return " ".join(shlex.quote(c) for c in cmd)


def parse_variant(text):
    key = _ALIASES.get(text.strip().lower(), text.strip().lower())
    for v in VARIANTS.values():
        if key in (v.slug, v.name.lower(), v.name.lower().replace("+", "p")):
            return v.slug
    raise UsageError(f"unknown variant {text!r}; choose from {', '.join(v.name for v in VARIANTS.values())} "
                     f"(or {', '.join(VARIANTS)})")


def parse_dataset(spec):
    """'walker2d:ER5' -> ('walker2d', 'ER5', 0.5); 'walker2d:EM' -> (.., 'EM', None); the free forms
    'walker2d:0.4', 'walker2d:40%' and 'walker2d:ER4' -> ('walker2d', 'ER4', 0.4)."""
    task, sep, setting = spec.partition(":")
    task, setting = TASK_ALIASES.get(task.strip().lower(), task.strip().lower()), setting.strip()
    if not sep or not task or not setting or "-" in task or "_" in task:
        raise UsageError(f"bad dataset {spec!r}; write TASK:SETTING, e.g. walker2d:ER5 (settings "
                         f"{'/'.join(PAPER_SETTINGS)}, or a random share such as walker2d:0.4)")
    if setting.upper() == "EM":
        return task, "EM", None
    m = re.fullmatch(r"ER(\d+(?:\.\d+)?)", setting.upper())
    try:
        ratio = float(m.group(1)) / 10 if m else float(setting[:-1]) / 100 if setting.endswith("%") else float(setting)
    except ValueError:
        ratio = None
    if ratio is None or not 0 <= ratio <= 1:
        raise UsageError(f"bad setting {setting!r} in {spec!r}; use ER1/ER3/ER5/ER7/EM or a random share "
                         f"in [0, 1] such as 0.4 (or 40%)")
    return task, f"ER{round(ratio * 10, 4):g}", ratio


def plan_datasets(specs, files, size, data_dir=DATA_DIR):
    """The study's datasets: `files` [(TASK:SETTING, path)] are prebuilt (--dataset-file); any other
    spec is built into <data_dir>/<task>-<setting>-<size>.npz. Where the study also has the task's
    Expert dataset (TASK:ER0, the bundled expert's N transitions alone), the task's other builds read
    their expert part from that file instead of rolling the expert out again: make_contaminated.py
    keeps its first N - n rows, which are the rows `--paper TASK SETTING --local` rolls out (the same
    policy, seed 0 and noise; tests/test_study.py checks that the arrays are equal). The expert's
    rollout is what a build costs (54 min per 1M steps on a loaded 2-core Xeon), so a task's ER1-ER7
    and EM then cost only their random or medium part."""
    prebuilt = {}
    for spec, path in files:
        task, setting, _ = parse_dataset(spec)
        prebuilt[f"{task}-{setting}"] = cmd_path(path)
    out = {}
    for spec in list(specs) + [spec for spec, _ in files]:
        task, setting, ratio = parse_dataset(spec)
        key = f"{task}-{setting}"
        if key in out:
            continue
        if key in prebuilt:
            out[key] = Dataset(key, task, setting, ratio, prebuilt[key])
            continue
        if task not in LOCAL_TASKS:
            raise UsageError(f"no bundled policies to build {spec!r} locally (tasks: {', '.join(LOCAL_TASKS)}); "
                             f"build it with make_contaminated.py and pass --dataset-file {spec}=PATH")
        path = cmd_path(os.path.join(data_dir, f"{key}-{size}.npz"))
        if setting in PAPER_SETTINGS:
            build = ["python", "make_contaminated.py", "--paper", task, setting, "--local", "--size", str(size)]
        else:  # the --paper ... --local recipe at a share the paper did not use
            build = ["python", "make_contaminated.py", "--expert", f"policy:experts/{task}_expert.pt"]
            build += ["--non-expert", f"random:{LOCAL_TASKS[task]}"] if ratio > 0 else []
            build += ["--ratio", f"{ratio:g}", "--task", task, "--size", str(size)]
        out[key] = Dataset(key, task, setting, ratio, path, build + ["--out", path])
    for d in out.values():  # the same datasets, their expert part read from the task's Expert file
        expert = out.get(f"{d.task}-ER0")
        if d.build and expert and expert.build and d is not expert:
            other = (f"policy:experts/{d.task}_medium.pt" if d.setting == "EM" else f"random:{LOCAL_TASKS[d.task]}")
            mix = ["--setting", d.setting] if d.setting in PAPER_SETTINGS else ["--ratio", f"{d.ratio:g}"]
            d.build = ["python", "make_contaminated.py", "--expert", f"npz:{expert.path}", "--non-expert", other,
                       *mix, "--task", d.task, "--size", str(size), "--out", d.path]
            d.needs = expert
    return list(out.values())


def script_supports(script, flag):
    """Whether a trainer defines `flag` (read from its source; nothing is imported)."""
    try:
        with open(os.path.join(ROOT, script)) as f:
            return f'"{flag}"' in f.read()
    except OSError:
        return False


def expert_percent(setting, ratio):
    """X of %BC / %TD3+BC: the share of expert transitions in the dataset, in percent (paper Sec. 6.1).
    ER-r: 100 (1 - r); EM: 50 (the expert's N transitions followed by the medium policy's N)."""
    return 50.0 if setting == "EM" else round(100 * (1 - ratio), 6)


def run_name(variant, dataset_key, seed):
    return f"{variant}__{dataset_key}__s{seed}"


def build_commands(variants, datasets, seeds, scale, out, extra=(), extra_td3bc=(), extra_bear=(),
                   gp_closed_form=True, preset=None, device=None):
    """One Run per dataset x variant x seed with its fresh and resume argv (run in the repository root)."""
    runs_dir, logs_dir, runs = os.path.join(out, "runs"), os.path.join(out, "logs"), []
    for ds in datasets:
        for slug in variants:
            v = VARIANTS[slug]
            if v.top_percent and expert_percent(ds.setting, ds.ratio) >= 100:
                continue  # X = 100 keeps every transition: %BC is BC there, run for run (tests/test_td3bc_pp.py)
            for seed in seeds:
                name = run_name(slug, ds.key, seed)
                cmd = ["python", v.script, *v.flags]
                cmd += ["--top-percent", f"{expert_percent(ds.setting, ds.ratio):g}"] if v.top_percent else []
                cmd += ["--dataset", ds.path, "--seed", str(seed),
                       "--total-updates", str(scale.updates), "--eval-every", str(scale.eval_every),
                       "--eval-episodes", str(scale.eval_episodes), "--save-every", str(scale.save_every),
                       "--threads", "1"]
                cmd += ["--preset", preset] if preset else []
                # the closed-form GP is the trainers' default; double backward is asked for
                cmd += ["--no-gp-closed-form"] if not gp_closed_form and script_supports(v.script, "--gp-closed-form") else []
                cmd += ["--device", device] if device else []
                cmd += [*extra, *(extra_td3bc if v.script == "td3bc_pp.py" else extra_bear)]
                cmd += ["--runs-dir", cmd_path(runs_dir), "--run-name", name]
                run_dir = cmd_path(os.path.join(runs_dir, name))
                resume = ["python", v.script, "--resume", run_dir] + (["--device", device] if device else [])
                runs.append(Run(name, slug, ds.task, ds.setting, seed, ds.path, run_dir,
                                cmd_path(os.path.join(logs_dir, name + ".log")), cmd, resume, scale.updates))
    return runs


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


def run_state(run_dir, updates=None):
    """'done' (skip), 'extend' (made with fewer --total-updates than `updates`: continued to it),
    'resume' (checkpoint.pt, not finished), 'restart' (stopped before its first checkpoint: cleared and
    started again) or 'fresh'. A run made longer than asked keeps its own length (scale_warnings).
    A folder whose progress.csv reached its own length is done without policy.pt too: that is how a
    finished run is committed (config.json and progress.csv only), and such a folder is never cleared."""
    run_dir = abs_path(run_dir)
    has_ckpt = os.path.isfile(os.path.join(run_dir, "checkpoint.pt"))
    made, last = saved_updates(run_dir), last_update(run_dir)
    if has_ckpt and updates is not None and made is not None and made < updates:
        return "extend"
    if not has_ckpt and made is not None and last is not None and last >= made:
        return "done"
    if os.path.isfile(os.path.join(run_dir, "policy.pt")):
        # an extension stopped half-way still holds the shorter run's policy.pt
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
    """Remove a run folder that has no checkpoint yet (only the files a run writes before its first
    checkpoint; a folder with anything else is left alone and reported)."""
    run_dir = abs_path(run_dir)
    unknown = [n for n in os.listdir(run_dir) if n not in STALE_OK and not n.endswith(".tmp")
               and not n.startswith("events.out.tfevents")]
    if unknown:
        raise OSError(f"{run_dir} has no checkpoint.pt but holds {', '.join(sorted(unknown))}; "
                      f"remove the folder to start that run again")
    shutil.rmtree(run_dir)


def last_line(log):
    """The last line of a log that is not one of reproduce.py's own '===' lines ('' if none)."""
    try:
        with open(abs_path(log), errors="replace") as f:
            lines = [ln.strip() for ln in f.read().splitlines()[-50:] if ln.strip() and not ln.startswith("=== ")]
        return lines[-1][:300] if lines else ""
    except (OSError, TypeError):
        return ""


def scale_warnings(plan, scale):
    out = []
    for run, state, _ in plan:
        made = saved_updates(run.run_dir) if state in ("done", "resume") else None
        if made is not None and made != scale.updates:
            out.append(f"{run.name} was made with --total-updates {made} (this study asks {scale.updates}); "
                       f"it {'is kept' if state == 'done' else 'resumes'} at {made}; delete "
                       f"{run.run_dir} to rerun it at the new scale")
    return out


def estimate(plan, jobs, ray):
    """The grid's cost from MEASURED_UPDATES_PER_S: (text, cpu_hours)."""
    seconds = 0.0
    for run, state, cmd in plan:
        if cmd:
            left = run.updates - (last_update(run.run_dir) or 0 if state in ("resume", "extend") else 0)
            seconds += max(left, 0) / MEASURED_UPDATES_PER_S[run.variant]
    hours = seconds / 3600
    where = "spread over the Ray cluster's CPUs" if ray else f"≈ {hours / jobs:.1f} h with --jobs {jobs}"
    return (f"estimate: ≈ {hours:.1f} CPU-hours of training ({where}), at the speeds measured on {MEASURED_ON} "
            "(datasets not counted: their policy rollouts cost the most, 54 min for 1M expert steps "
            "on a loaded 2-core Xeon; with TASK:ER0 in the grid, a task's other datasets reuse its rollout)"), hours


# ---------------------------------------------------------------- one run (local pool or Ray task)
STOPPED = (130, -signal.SIGINT, -signal.SIGTERM)  # exit codes of a trainer stopped by SIGINT/SIGTERM


def _unblock():  # in the child: Ray workers block SIGINT and a child inherits the mask, so undo it; a
    # runner started with `&` from a script ignores SIGINT and a child inherits that too, so undo it as well
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _spawn(argv, log):
    real = [sys.executable if i == 0 and a == "python" else a for i, a in enumerate(argv)]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')}  {shell(argv)}\n")
    log.flush()
    proc = subprocess.Popen(real, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=env,
                            start_new_session=True, preexec_fn=_unblock)
    log.write(f"=== pid {proc.pid}\n")
    log.flush()
    return proc


def build_job(d, out):
    """What ensure_dataset needs to build dataset `d` (and the dataset its build reads)."""
    return {"dataset": d.path, "build": d.build, "build_log": cmd_path(os.path.join(out, "logs", f"build__{d.key}.log")),
            "needs": build_job(d.needs, out) if d.needs else None}


def ensure_dataset(job, register):
    """Build the run's dataset unless its file exists; one build per machine (flock on <path>.lock).
    A build that reads another dataset's file (job["needs"]) builds that one first."""
    path = abs_path(job["dataset"])
    if not job["build"] or os.path.isfile(path):
        return 0
    if job.get("needs"):
        rc = ensure_dataset(job["needs"], register)
        if rc != 0 or not os.path.isfile(abs_path(job["needs"]["dataset"])):
            return rc or 1
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if os.path.isfile(path):
            return 0
        os.makedirs(os.path.dirname(abs_path(job["build_log"])), exist_ok=True)
        with open(abs_path(job["build_log"]), "a") as log:
            return register(_spawn(job["build"], log))


def execute(job, register=None):
    """Run one job {name, argv, log, dataset, build, build_log, needs}: its dataset first where needed, then the
    trainer. register(proc) -> exit code waits for the process (the local pool tracks it there to stop
    it on Ctrl-C); by default the wait loop here passes a KeyboardInterrupt (Ray's cancel) on as SIGINT."""
    register = register or _wait
    rc = ensure_dataset(job, register)
    if rc != 0 or not os.path.isfile(abs_path(job["dataset"])):
        status = "interrupted" if rc in STOPPED else "failed (dataset build failed)"
        return {"status": status, "returncode": rc, "wall_s": 0.0, "log": job["build_log"]}
    t0 = time.time()  # the run's own time, not its dataset's
    os.makedirs(os.path.dirname(abs_path(job["log"])), exist_ok=True)
    with open(abs_path(job["log"]), "a") as log:
        rc = register(_spawn(job["argv"], log))
    status = "ok" if rc == 0 else "interrupted" if rc in STOPPED else "failed"
    return {"status": status, "returncode": rc, "wall_s": round(time.time() - t0, 1), "log": job["log"]}


def _wait(proc):
    while True:  # a timed wait: Ray's cancel raises KeyboardInterrupt only between Python bytecodes
        try:
            return proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            pass
        except KeyboardInterrupt:
            proc.send_signal(signal.SIGINT)


def local_pool(jobs, n, on_done):
    """Run the jobs, n at a time, in threads; Ctrl-C passes SIGINT to the running children and starts
    nothing new. Returns True when interrupted."""
    lock, running, stop = threading.Lock(), set(), threading.Event()

    def register(proc):
        with lock:
            running.add(proc)
            if stop.is_set():
                proc.send_signal(signal.SIGINT)
        try:
            return proc.wait()
        finally:
            with lock:
                running.discard(proc)

    def one(job):
        if stop.is_set():
            return {"status": "not started (interrupted)"}
        return execute(job, register)

    reported, interrupted = set(), False
    with ThreadPoolExecutor(max_workers=n) as pool:
        futures = {pool.submit(one, job): job for job in jobs}
        try:
            for fut in as_completed(futures):
                reported.add(fut)
                on_done(futures[fut], fut.result())
        except KeyboardInterrupt:
            print("\ninterrupted: passing SIGINT to the running trainers (each saves a checkpoint) ...", flush=True)
            interrupted = True
            with lock:
                stop.set()
                for proc in running:
                    proc.send_signal(signal.SIGINT)
            try:
                for fut in futures:
                    if fut not in reported:
                        on_done(futures[fut], fut.result())
            except KeyboardInterrupt:  # a second Ctrl-C: no more waiting
                with lock:
                    for proc in running:
                        proc.kill()
                raise
    return interrupted


def connect_ray(address, n_local):
    """The ray module, connected: address 'auto' = the running cluster, else a local Ray with n_local CPUs;
    'local' = always a new private local Ray with n_local CPUs (it never joins a cluster running on the
    machine, which 'auto' would, even another user's); or HOST:PORT. UsageError (nothing written yet)
    when Ray is missing or the address is unreachable."""
    try:
        import ray
    except ImportError:
        raise UsageError("--ray needs Ray: pip install ray (see requirements-extra.txt), or leave out --ray")
    host, _, port = address.rpartition(":")
    if address not in ("auto", "local") and "://" not in address:  # Ray itself retries an unreachable address for minutes
        try:
            socket.create_connection((host, int(port)), timeout=10).close()
        except (OSError, ValueError):
            raise UsageError(f"cannot reach a Ray cluster at {address}; start one there (ray start --head) "
                             f"or pass --ray auto")
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 **({"num_cpus": n_local} if address == "local" else {}))
    except ConnectionError:
        if address != "auto":
            raise UsageError(f"cannot reach a Ray cluster at {address}; start one (ray start --head) or pass --ray auto")
        ray.init(num_cpus=n_local, include_dashboard=False, log_to_driver=False)
    print(f"Ray: {ray.cluster_resources().get('CPU', 0):.0f} CPU(s)", flush=True)
    return ray


def ray_pool(ray, jobs, on_done):
    """Each job a Ray task with num_cpus=1. Ctrl-C cancels the tasks; a running one passes SIGINT to its trainer."""
    if __name__ != "__main__":  # imported (not run as a script): send the module's code with the tasks
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    task = ray.remote(num_cpus=1, max_retries=0)(execute)
    refs = {task.remote(job): job for job in jobs}
    interrupted, pending = False, list(refs)
    try:
        while pending:
            try:
                done, pending = ray.wait(pending, num_returns=1)
            except KeyboardInterrupt:
                print("\ninterrupted: cancelling the Ray tasks (each running trainer gets SIGINT) ...", flush=True)
                interrupted = True
                for ref in pending:
                    ray.cancel(ref)
                done, pending = pending, []
            for ref in done:
                try:
                    res = ray.get(ref)
                except (ray.exceptions.TaskCancelledError, ray.exceptions.RayTaskError) as e:
                    res = {"status": "not started (interrupted)" if interrupted else f"failed ({type(e).__name__})"}
                on_done(refs[ref], res)
    finally:
        ray.shutdown()
    return interrupted


# ---------------------------------------------------------------- hardware and the manifest
def hardware_info(jobs):
    from importlib.metadata import PackageNotFoundError, version
    info = {"cpu_model": platform.processor() or platform.machine(), "cpu_cores": os.cpu_count(), "cpu_vector_isa": None}
    try:
        with open("/proc/cpuinfo") as f:
            lines = [ln.partition(":") for ln in f.read().splitlines()]
        info["cpu_model"] = next(v.strip() for k, _, v in lines if k.strip() == "model name")
        info["cpu_vector_isa"] = sorted(x for x in next(v for k, _, v in lines if k.strip() == "flags").split()
                                        if x.startswith("avx"))  # the AVX levels decide torch's CPU kernels
    except (OSError, StopIteration):
        pass
    info.update(platform=platform.platform(), python=platform.python_version())
    for name in ("torch", "numpy", "gymnasium", "mujoco"):
        try:
            info[name] = version(name)
        except PackageNotFoundError:
            info[name] = None
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        gpu = None
    return {**info, "gpu": gpu, "threads_per_run": 1, "jobs": jobs}


def write_json(path, obj):
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def manifest(args, argv, scale, datasets, runs, records, previous):
    """study.json: everything needed to rerun the study and each of its rows (format study-v1)."""
    prev = {r["name"]: r for r in previous.get("runs", [])}
    out_runs = []
    for run in runs:
        rec = records.get(run.name, {})
        out_runs.append({"name": run.name, "variant": run.variant, "variant_name": VARIANTS[run.variant].name,
                         "task": run.task, "setting": run.setting, "seed": run.seed, "dataset": run.dataset,
                         "run_dir": run.run_dir, "log": run.log, "command": shell(run.command),
                         "resume_command": shell(run.resume_command), "state_before": rec.get("state"),
                         "status": rec.get("status", "pending"), "returncode": rec.get("returncode"),
                         "wall_s": rec.get("wall_s", 0.0),
                         "wall_s_total": round(rec.get("wall_s", 0.0) + prev.get(run.name, {}).get("wall_s_total", 0.0), 1)})
    names, keys = {r.name for r in runs}, {d.key for d in datasets}
    out_runs += [r for r in previous.get("runs", []) if r.get("name") not in names]  # earlier invocations' runs stay
    data = [{"key": d.key, "task": d.task, "setting": d.setting, "ratio": d.ratio, "path": d.path,
             "build_command": shell(d.build) if d.build else None,
             "build_reads": d.needs.path if d.needs else None,
             "build_log": cmd_path(os.path.join(args.out, "logs", f"build__{d.key}.log")) if d.build else None,
             "build_status": ("ok" if os.path.isfile(abs_path(d.path)) else "pending") if d.build else None}
            for d in datasets] + [d for d in previous.get("datasets", []) if d.get("key") not in keys]
    slugs = list(args.variants) + [v["slug"] for v in previous.get("variants", [])
                                   if v.get("slug") in VARIANTS and v["slug"] not in args.variants]
    cwd = os.getcwd()
    cmd = shell(["python", cmd_path(__file__) if os.path.samefile(cwd, ROOT) else os.path.abspath(__file__), *argv])
    return {"format": "study-v1", "tool": "benchmarks/reproduce.py",
            "command": cmd if os.path.samefile(cwd, ROOT) else f"cd {shlex.quote(cwd)} && {cmd}",
            "command_cwd": cwd, "runs_cwd": ROOT, "python": sys.executable,
            "note": "the run and build commands start with `python` and run in runs_cwd (the repository root)",
            "scale": dataclasses.asdict(scale), "seeds": list(args.seeds),
            "variants": [{"slug": s, "name": VARIANTS[s].name, "script": VARIANTS[s].script,
                          "flags": list(VARIANTS[s].flags), "top_percent": VARIANTS[s].top_percent} for s in slugs],
            "datasets": data,
            "extra": {"all": args.extra, "td3bc_pp.py": args.extra_td3bc, "bear_pp.py": args.extra_bear,
                      "gp_closed_form": args.gp_closed_form, "preset": args.preset, "device": args.device},
            "hardware": hardware_info(args.jobs), "backend": f"ray {args.ray}" if args.ray else "local",
            "invocations": previous.get("invocations", []) + [{"argv": argv, "time": time.strftime("%Y-%m-%d %H:%M:%S"),
                                                               "jobs": args.jobs, "ray": args.ray}],
            "runs": out_runs}


# ---------------------------------------------------------------- main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="variants: " + ", ".join(f"{v.name} ({v.slug}: {v.script} {' '.join(v.flags)}"
                                                              f"{' --top-percent X' if v.top_percent else ''})"
                                                              for v in VARIANTS.values()))
    p.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS,
                   help="BC TD3+BC +GP +CR TD3BC++ BEAR-QL BEAR++ %%BC %%TD3+BC (default: all but the last two, the "
                        "paper's percentile baselines: BC and TD3+BC on the top X %% of transitions by reward, X the "
                        "dataset's expert share)")
    p.add_argument("--datasets", nargs="+", default=None,
                   help=f"TASK:SETTING, SETTING in ER1/ER3/ER5/ER7/EM or a random share (walker2d:0.4); "
                        f"default {' '.join(DEFAULT_DATASETS)} (none when only --dataset-file is given)")
    p.add_argument("--dataset-file", action="append", default=[], metavar="TASK:SETTING=PATH",
                   help="a prebuilt dataset file for TASK:SETTING (repeatable; on a cluster a path every node sees)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    s = Scale()
    p.add_argument("--updates", type=int, default=s.updates, help="training updates per run (paper: 1M)")
    p.add_argument("--eval-every", type=int, default=s.eval_every)
    p.add_argument("--eval-episodes", type=int, default=s.eval_episodes)
    p.add_argument("--save-every", type=int, default=s.save_every, help="checkpoint interval (resume points)")
    p.add_argument("--dataset-size", type=int, default=s.dataset_size, help="expert dataset size N (make_contaminated.py --size)")
    p.add_argument("--data-dir", type=str, default=DATA_DIR,
                   help="where built datasets go (per node, or a shared folder)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (local pool; the CPUs of a local Ray); default 1")
    p.add_argument("--ray", type=str, default=None, metavar="auto|local|ADDRESS",
                   help="run on Ray: 'auto' = the running cluster, else a local Ray with --jobs CPUs; 'local' = "
                        "always a new local Ray with --jobs CPUs; or HOST:PORT")
    p.add_argument("--out", type=str, default=os.path.join(ROOT, "runs", "study"), help="study folder (default runs/study)")
    p.add_argument("--gp-closed-form", action=argparse.BooleanOptionalAction, default=True,
                   help="the trainers' closed-form GP (their default); --no-gp-closed-form passes --no-gp-closed-form "
                        "(double backward: the same GP, slower)")
    p.add_argument("--preset", type=str, default=None, choices=["paper"], help="pass --preset paper (Table 7)")
    p.add_argument("--device", type=str, default=None, choices=["auto", "cpu", "cuda"], help="pass --device")
    p.add_argument("--extra", action="append", default=[], metavar="FLAGS",
                   help="flags for every training command, one quoted string: --extra='--batch-size 128'")
    p.add_argument("--extra-td3bc", action="append", default=[], metavar="FLAGS", help="flags for td3bc_pp.py only")
    p.add_argument("--extra-bear", action="append", default=[], metavar="FLAGS", help="flags for bear_pp.py only")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the estimate; run nothing")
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
    return (args.datasets if args.datasets is not None else [] if files else DEFAULT_DATASETS), files


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    specs, files = check_args(args)
    scale = Scale(args.updates, args.eval_every, args.eval_episodes, args.save_every, args.dataset_size)
    datasets = plan_datasets(specs, files, args.dataset_size, args.data_dir)
    if not datasets:
        raise UsageError("no datasets; pass --datasets TASK:SETTING ... or --dataset-file TASK:SETTING=PATH")
    out = args.out = os.path.abspath(args.out)
    runs = build_commands(args.variants, datasets, args.seeds, scale, out, args.extra, args.extra_td3bc,
                          args.extra_bear, args.gp_closed_form, args.preset, args.device)
    plan = [(run, *next_command(run)) for run in runs]
    n = {k: sum(s == k for _, s, _ in plan) for k in ("fresh", "restart", "resume", "extend", "done")}
    builds, wanted = [], [d for d in datasets if any(cmd and r.dataset == d.path for r, _, cmd in plan)]
    while wanted:  # the files the runs still to go need and do not find, with the files their builds read
        d = wanted.pop()
        if d.build and not os.path.isfile(abs_path(d.path)) and d not in builds:
            builds.append(d)
            wanted += [d.needs] if d.needs else []
    print(f"study {cmd_path(out)}: {len(args.variants)} variant(s) x {len(datasets)} dataset(s) x {len(args.seeds)} "
          f"seed(s) = {len(runs)} runs ({n['done']} finished, {n['resume']} to resume, {n['extend']} to extend to "
          f"{scale.updates} updates, {n['fresh'] + n['restart']} to start); {len(builds)} dataset(s) to build; "
          + (f"Ray {args.ray}" if args.ray else f"{args.jobs} job(s)"), flush=True)
    print(estimate(plan, args.jobs, args.ray)[0], flush=True)
    warnings = scale_warnings(plan, scale)
    if args.dry_run:
        for d in datasets:
            print(f"dataset {d.key}: " + (f"build  {shell(d.build)}" if d in builds else f"exists {d.path}"
                                          if os.path.isfile(abs_path(d.path)) else "not needed (its runs are done)"))
        for run, state, cmd in plan:
            print(f"[{state}] {run.name}: " + (shell(cmd) if cmd else f"skip (finished: {run.run_dir})"))
        for w in warnings:
            print(f"warning: {w}")
        return 0

    ray = connect_ray(args.ray, args.jobs) if args.ray and any(cmd for _, _, cmd in plan) else None
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    path = os.path.join(out, "study.json")
    try:
        with open(path) as f:
            previous = json.load(f)
    except (OSError, ValueError):
        previous = {}
    records, by_name, jobs = {}, {r.name: r for r in runs}, []
    ds_of = {d.path: d for d in datasets}
    for run, state, cmd in plan:
        rec = records[run.name] = {"state": state}
        if state == "done":
            rec["status"] = "skipped (finished)"
            continue
        if state == "restart":
            try:
                clear_stale(run.run_dir)
            except OSError as e:
                rec.update(status="failed", error=str(e))
                continue
        d = ds_of[run.dataset]
        jobs.append({"name": run.name, "argv": cmd, "log": run.log, **build_job(d, out)})
    jobs.sort(key=lambda j: VARIANTS[by_name[j["name"]].variant].script != "bear_pp.py")  # the slow trainer first
    write_json(path, manifest(args, argv, scale, datasets, runs, records, previous))

    ended = []

    def on_done(job, res):
        run = by_name[job["name"]]
        if res.get("status") == "ok":
            res["status"] = "finished" if run_state(run.run_dir, run.updates) == "done" else "failed (exit 0 but no policy.pt)"
        records[run.name].update(res)
        ended.append(run.name)
        print(f"  [{len(ended)}/{len(jobs)} {time.strftime('%H:%M')}] {res['status']:<10} {run.name}"
              + (f"  ({res['wall_s']:.0f} s, exit {res['returncode']})" if "wall_s" in res else ""), flush=True)

    t0 = time.time()
    # SIGTERM stops the grid as Ctrl-C does, and so does SIGINT even where the runner was started with
    # `&` from a script (the shell then starts it with SIGINT ignored, and Python keeps it ignored)
    old = {sig: signal.signal(sig, signal.default_int_handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if jobs:
            print(f"running {len(jobs)} run(s) ...", flush=True)
        interrupted = bool(jobs) and (ray_pool(ray, jobs, on_done) if ray else local_pool(jobs, args.jobs, on_done))
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        write_json(path, manifest(args, argv, scale, datasets, runs, records, previous))
    counts = {}
    for r in records.values():
        counts[r.get("status", "pending")] = counts.get(r.get("status", "pending"), 0) + 1
    print(f"\nstudy {cmd_path(out)} after {time.time() - t0:.0f} s: " + ", ".join(f"{c} {k}" for k, c in sorted(counts.items())))
    for w in warnings:
        print(f"warning: {w}")
    failed = [(k, r) for k, r in records.items() if str(r.get("status", "")).startswith("failed")]
    for key, r in failed:
        why = r.get("error") or (r["status"] if r.get("returncode") is None else f"exit {r['returncode']}")
        log = r.get("log", by_name[key].log)
        print(f"FAILED {key}: {why}; log {log}" + (f"\n    {last_line(log)}" if last_line(log) else ""))
    print(f"manifest {cmd_path(path)}; report: python benchmarks/report.py {cmd_path(out)}")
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
