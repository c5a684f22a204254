"""benchmarks/reproduce.py (the study runner) and benchmarks/report.py (Table 1, verdicts, plots).

The expected commands are written out from the issue's variant list, and the expected table cells
are computed by hand from the hand-written progress.csv values, not by calling the code under test.
"""
import csv
import glob
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time

import mujoco
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import report as RR  # noqa: E402
import reproduce as RP  # noqa: E402
from helpers import HANG_GUARD_S, write_dataset  # noqa: E402

TINY = ["--updates", "20", "--eval-every", "10", "--eval-episodes", "1", "--save-every", "10", "--seeds", "0",
        "--extra=--batch-size 32 --gp-repeats 2 --diag-size 20"]


def flag(cmd, name):
    """The value after `name` in an argv list."""
    return cmd[cmd.index(name) + 1]


# Only against hanging for ever: no test waits for a fixed time or asserts on the clock; each waits
# for a condition (a process's exit, a file appearing) and SAFETY only ends a wait that never would.
SAFETY = HANG_GUARD_S


def run_cli(script, *args):
    return subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", script), *args], capture_output=True,
                          text=True, timeout=SAFETY, cwd=ROOT)


def wait_for(condition, proc, what):
    """Wait until condition() holds (checked every 0.2 s); fail if proc ends first or after SAFETY s."""
    deadline = time.monotonic() + SAFETY
    while not condition():
        if proc.poll() is not None:
            out = proc.stdout.read() if proc.stdout else ""
            pytest.fail(f"the process ended (exit {proc.returncode}) before {what}:\n{out}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"no {what} after {SAFETY} s")
        time.sleep(0.2)


# ---------------------------------------------------------------- grid and commands
# Written out from the issue: variant -> (script, flags).
ISSUE_VARIANTS = {
    "bc": ("td3bc_pp.py", ["--alpha", "0", "--gp-lambda", "0", "--no-cr"]),
    "td3bc": ("td3bc_pp.py", ["--gp-lambda", "0", "--no-cr"]),
    "td3bc_gp": ("td3bc_pp.py", ["--no-cr"]),
    "td3bc_cr": ("td3bc_pp.py", ["--gp-lambda", "0"]),
    "td3bc_pp": ("td3bc_pp.py", []),
    "bear_ql": ("bear_pp.py", ["--gp-lambda", "0", "--no-cr"]),
    "bear_pp": ("bear_pp.py", []),
}


def test_variant_names_and_aliases():
    names = ["BC", "TD3+BC", "+GP", "+CR", "TD3BC++", "BEAR-QL", "BEAR++"]
    assert [RP.parse_variant(n) for n in names] == list(ISSUE_VARIANTS)
    assert RP.parse_variant("td3bc_pp") == "td3bc_pp" and RP.parse_variant("TD3+BC+GP") == "td3bc_gp"
    with pytest.raises(RP.UsageError, match="unknown variant"):
        RP.parse_variant("CQL")


def test_percentile_baselines_train_on_the_expert_share():
    """Paper Sec. 6.1: %BC and %TD3+BC run BC and TD3+BC on the top X % of transitions by reward, X the share
    of expert transitions: 100 (1 - r) on ER-r, 50 on EM; on Expert (X = 100) they are BC and TD3+BC."""
    assert [RP.parse_variant(n) for n in ("%BC", "%TD3+BC")] == ["pct_bc", "pct_td3bc"]
    assert "pct_bc" not in RP.parse_args([]).variants  # asked for by name
    ds = RP.plan_datasets(["hopper:ER0", "hopper:ER3", "hopper:ER7", "hopper:EM"], [], 1000)
    runs = RP.build_commands(["bc", "pct_bc", "pct_td3bc"], ds, [0], RP.Scale(updates=10), "out")
    got = {r.name: (r.command[2:2 + r.command.index("--dataset") - 2]) for r in runs}
    bc = ["--alpha", "0", "--gp-lambda", "0", "--no-cr"]
    assert got["pct_bc__hopper-ER3__s0"] == [*bc, "--top-percent", "70"]
    assert got["pct_td3bc__hopper-ER7__s0"] == ["--gp-lambda", "0", "--no-cr", "--top-percent", "30"]
    assert got["pct_bc__hopper-EM__s0"] == [*bc, "--top-percent", "50"]
    assert "pct_bc__hopper-ER0__s0" not in got and got["bc__hopper-ER0__s0"] == bc


def test_dataset_specs():
    assert RP.parse_dataset("walker2d:ER5") == ("walker2d", "ER5", 0.5)
    assert RP.parse_dataset("walker:er3") == ("walker2d", "ER3", 0.3)
    assert RP.parse_dataset("cheetah:EM") == ("halfcheetah", "EM", None)
    assert RP.parse_dataset("walker2d:0.4") == ("walker2d", "ER4", 0.4)
    assert RP.parse_dataset("hopper:25%") == ("hopper", "ER2.5", 0.25)
    for bad in ("walker2d", "walker2d:ER11", "walker2d:foo", "walker2d:-0.1", ":ER5"):
        with pytest.raises(RP.UsageError):
            RP.parse_dataset(bad)


def test_dataset_build_commands(tmp_path):
    ds = RP.plan_datasets(["walker2d:ER5", "halfcheetah:EM", "walker2d:0.4", "walker2d:ER5"], [], 5000)
    assert [d.key for d in ds] == ["walker2d-ER5", "halfcheetah-EM", "walker2d-ER4"]  # duplicates dropped
    assert ds[0].build == ["python", "make_contaminated.py", "--paper", "walker2d", "ER5", "--local", "--size", "5000",
                           "--out", "data/walker2d-ER5-5000.npz"]
    assert ds[1].build == ["python", "make_contaminated.py", "--paper", "halfcheetah", "EM", "--local",
                           "--size", "5000", "--out", "data/halfcheetah-EM-5000.npz"]
    # the free form: the --paper --local recipe (bundled expert + uniform random actions) at another share
    assert ds[2].build == ["python", "make_contaminated.py", "--expert", "policy:experts/walker2d_expert.pt",
                           "--non-expert", "random:Walker2d-v5", "--ratio", "0.4", "--task", "walker2d",
                           "--size", "5000", "--out", "data/walker2d-ER4-5000.npz"]
    # a prebuilt file replaces the build, for a spec in --datasets or one of its own
    f = write_dataset(tmp_path / "tiny.npz", n=50)
    ds = RP.plan_datasets(["walker2d:ER5"], [("walker2d:ER5", str(f)), ("hopper:ER7", str(f))], 5000)
    assert [(d.key, d.path, d.build) for d in ds] == [("walker2d-ER5", str(f), None), ("hopper-ER7", str(f), None)]
    with pytest.raises(RP.UsageError, match="dataset-file"):
        RP.plan_datasets(["door:ER5"], [], 100)  # nothing bundled to build Adroit data from


def test_grid_commands_match_the_issue(tmp_path):
    out = str(tmp_path / "study")
    ds = RP.plan_datasets(["walker2d:ER5", "walker2d:ER7"], [], 1000)
    scale = RP.Scale(updates=300, eval_every=50, eval_episodes=3, save_every=100, dataset_size=1000)
    runs = RP.build_commands(list(ISSUE_VARIANTS), ds, [0, 1, 2], scale, out)
    assert len(runs) == 7 * 2 * 3 and len({r.name for r in runs}) == 42
    for r in runs:
        script, flags = ISSUE_VARIANTS[r.variant]
        assert r.command[:2 + len(flags)] == ["python", script, *flags]
        for opt in ("--alpha", "--gp-lambda"):
            assert r.command.count(opt) == flags.count(opt)  # nothing else sets them
        assert ("--no-cr" in r.command) == ("--no-cr" in flags)
        assert flag(r.command, "--dataset") == f"data/{r.task}-{r.setting}-1000.npz"
        assert flag(r.command, "--seed") == str(r.seed)
        assert (flag(r.command, "--total-updates"), flag(r.command, "--eval-every"), flag(r.command, "--eval-episodes"),
                flag(r.command, "--save-every"), flag(r.command, "--threads")) == ("300", "50", "3", "100", "1")
        assert r.name == f"{r.variant}__{r.task}-{r.setting}__s{r.seed}"
        assert flag(r.command, "--runs-dir") == os.path.join(out, "runs") and flag(r.command, "--run-name") == r.name
        assert r.run_dir == os.path.join(out, "runs", r.name) and r.log == os.path.join(out, "logs", r.name + ".log")
        assert r.resume_command == ["python", script, "--resume", r.run_dir]


def test_passthrough_flags(tmp_path):
    ds = RP.plan_datasets(["walker2d:ER5"], [], 1000)
    runs = RP.build_commands(["td3bc_pp", "bear_pp"], ds, [0], RP.Scale(), str(tmp_path), extra=["--batch-size", "64"],
                             extra_td3bc=["--gp-every", "3"], extra_bear=["--warmup-steps", "10"],
                             preset="paper")
    td3, bear = runs[0].command, runs[1].command
    assert flag(td3, "--preset") == "paper" and flag(bear, "--preset") == "paper"
    assert flag(td3, "--batch-size") == "64" and flag(bear, "--batch-size") == "64"
    assert flag(td3, "--gp-every") == "3" and "--gp-every" not in bear
    assert flag(bear, "--warmup-steps") == "10" and "--warmup-steps" not in td3
    assert not any("closed-form" in a for a in td3 + bear)  # the closed form is the trainers' default
    double = RP.build_commands(["td3bc_pp", "bear_pp"], ds, [0], RP.Scale(), str(tmp_path), gp_closed_form=False)
    assert "--no-gp-closed-form" in double[0].command
    with open(os.path.join(ROOT, "bear_pp.py")) as f:  # passed to bear_pp.py only if it defines the flag
        assert ("--no-gp-closed-form" in double[1].command) == ('"--gp-closed-form"' in f.read())
    assert RP.parse_args([]).gp_closed_form and RP.parse_args(["--gp-closed-form"]).gp_closed_form
    assert not RP.parse_args(["--no-gp-closed-form"]).gp_closed_form


def test_skip_resume_restart(tmp_path):
    ds = RP.plan_datasets(["walker2d:ER5"], [], 1000)
    (run,) = RP.build_commands(["td3bc"], ds, [0], RP.Scale(), str(tmp_path))
    assert RP.next_command(run) == ("fresh", run.command)
    os.makedirs(run.run_dir)
    for name in ("config.json", "progress.csv"):  # stopped before its first checkpoint
        open(os.path.join(run.run_dir, name), "w").close()
    assert RP.next_command(run) == ("restart", run.command)
    RP.clear_stale(run.run_dir)
    assert not os.path.exists(run.run_dir)
    # a finished run as it is committed (config.json and progress.csv, no policy.pt): skipped, never cleared
    os.makedirs(run.run_dir)
    with open(os.path.join(run.run_dir, "config.json"), "w") as f:
        json.dump({"total_updates": run.updates}, f)
    with open(os.path.join(run.run_dir, "progress.csv"), "w") as f:
        f.write(f"step,score\n{run.updates - 1},0.5\n")
    assert RP.next_command(run) == ("restart", run.command)  # one row short of its length: not finished
    with open(os.path.join(run.run_dir, "progress.csv"), "a") as f:
        f.write(f"{run.updates},1.0\n")
    assert RP.next_command(run) == ("done", None)
    shutil.rmtree(run.run_dir)
    os.makedirs(run.run_dir)
    open(os.path.join(run.run_dir, "checkpoint.pt"), "w").close()
    assert RP.next_command(run) == ("resume", ["python", "td3bc_pp.py", "--resume", run.run_dir])
    open(os.path.join(run.run_dir, "policy.pt"), "w").close()
    assert RP.next_command(run) == ("done", None)
    # made shorter than this study asks: extended from its last checkpoint
    with open(os.path.join(run.run_dir, "config.json"), "w") as f:
        json.dump({"total_updates": run.updates // 2}, f)
    with open(os.path.join(run.run_dir, "progress.csv"), "w") as f:
        f.write(f"step,score\n{run.updates // 2},1.0\n")
    assert RP.next_command(run) == ("extend", ["python", "td3bc_pp.py", "--resume", run.run_dir,
                                               "--total-updates", str(run.updates)])
    # an extension stopped half-way: config says the new length, progress.csv and policy.pt the old
    with open(os.path.join(run.run_dir, "config.json"), "w") as f:
        json.dump({"total_updates": run.updates}, f)
    assert RP.next_command(run) == ("resume", ["python", "td3bc_pp.py", "--resume", run.run_dir])
    with open(os.path.join(run.run_dir, "progress.csv"), "a") as f:
        f.write(f"{run.updates},2.0\n")
    assert RP.next_command(run) == ("done", None)
    # made longer than asked: kept at its own length
    with open(os.path.join(run.run_dir, "config.json"), "w") as f:
        json.dump({"total_updates": run.updates * 2}, f)
    assert RP.next_command(run)[0] == "resume"
    # a folder with files the runner does not know is left alone
    other = tmp_path / "runs" / "x"
    other.mkdir(parents=True)
    (other / "config.json").write_text("{}")
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(OSError, match="notes.txt"):
        RP.clear_stale(str(other))
    assert (other / "notes.txt").read_text() == "keep me"


def test_dry_run_prints_plan_and_writes_nothing(tmp_path, capsys):
    data = write_dataset(tmp_path / "tiny.npz", n=50)
    out = tmp_path / "study"
    for name, files in (("td3bc__hopper-ER5__s1", ["config.json", "checkpoint.pt"]),
                        ("td3bc__hopper-ER5__s2", ["config.json", "checkpoint.pt", "policy.pt"])):
        (out / "runs" / name).mkdir(parents=True)
        for f in files:
            (out / "runs" / name / f).write_text("")
    rc = RP.main(["--dry-run", "--variants", "TD3+BC", "--seeds", "0", "1", "2", "--dataset-file", f"hopper:ER5={data}",
                  "--datasets", "walker2d:ER3", "--data-dir", str(tmp_path / "data"), "--dataset-size", "777",
                  "--updates", "40", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "6 runs (1 finished, 1 to resume, 0 to extend to 40 updates, 4 to start); 1 dataset(s) to build" in text
    assert (f"build  python make_contaminated.py --paper walker2d ER3 --local --size 777 --out "
            f"{tmp_path / 'data' / 'walker2d-ER3-777.npz'}") in text
    assert f"dataset hopper-ER5: exists {data}" in text
    assert f"[fresh] td3bc__hopper-ER5__s0: python td3bc_pp.py --gp-lambda 0 --no-cr --dataset {data} --seed 0 " \
           f"--total-updates 40" in text
    s1 = out / "runs" / "td3bc__hopper-ER5__s1"
    assert f"[resume] td3bc__hopper-ER5__s1: python td3bc_pp.py --resume {s1}" in text
    assert "[done] td3bc__hopper-ER5__s2: skip" in text
    assert sorted(os.listdir(out)) == ["runs"] and not (tmp_path / "data").exists()
    # the walker2d ER3 runs finished and committed (config.json, progress.csv): their missing file is not built
    for seed in (0, 1, 2):
        (out / "runs" / f"td3bc__walker2d-ER3__s{seed}").mkdir()
        (out / "runs" / f"td3bc__walker2d-ER3__s{seed}" / "config.json").write_text('{"total_updates": 40}')
        (out / "runs" / f"td3bc__walker2d-ER3__s{seed}" / "progress.csv").write_text("step,score\n40,1.0\n")
    RP.main(["--dry-run", "--variants", "TD3+BC", "--seeds", "0", "1", "2", "--datasets", "walker2d:ER3",
             "--data-dir", str(tmp_path / "data"), "--dataset-size", "777", "--updates", "40", "--out", str(out)])
    text = capsys.readouterr().out
    assert "3 runs (3 finished, 0 to resume, 0 to extend to 40 updates, 0 to start); 0 dataset(s) to build" in text
    assert "dataset walker2d-ER3: not needed" in text


def test_bad_flags_exit_2():
    res = run_cli("reproduce.py", "--variants", "CQL", "--dry-run")
    assert res.returncode == 2 and res.stderr.startswith("error: unknown variant 'CQL'")
    res = run_cli("reproduce.py", "--dataset-file", "hopper:ER5=/nonexistent.npz", "--dry-run")
    assert res.returncode == 2 and "no such file" in res.stderr


# ---------------------------------------------------------------- a real tiny study
@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    data = write_dataset(tmp / "hopper.npz", n=600)
    out = tmp / "study"
    args = ["--variants", "TD3+BC", "TD3BC++", "--dataset-file", f"hopper:ER5={data}", "--jobs", "2", *TINY,
            "--out", str(out)]
    res = run_cli("reproduce.py", *args)
    return out, args, res


def test_study_runs_end_to_end(tiny_study):
    out, args, res = tiny_study
    assert res.returncode == 0, res.stdout + res.stderr
    for name, algo in (("td3bc__hopper-ER5__s0", "TD3+BC"), ("td3bc_pp__hopper-ER5__s0", "TD3BC++")):
        run = out / "runs" / name
        assert {"config.json", "progress.csv", "checkpoint.pt", "q_values.npz", "policy.pt"} <= set(os.listdir(run))
        cfg = json.loads((run / "config.json").read_text())
        got = (cfg["algo"], cfg["total_updates"], cfg["eval_every"], cfg["threads"], cfg["seed"])
        assert got == (algo, 20, 10, 1, 0)
        assert [r["step"] for r in RR.read_progress(str(run / "progress.csv"))] == [10, 20]
        assert f"{run}/policy.pt" in (out / "logs" / f"{name}.log").read_text()  # the trainer's last line
    m = json.loads((out / "study.json").read_text())
    assert m["scale"] == {"updates": 20, "eval_every": 10, "eval_episodes": 1, "save_every": 10,
                          "dataset_size": 1_000_000}
    assert m["hardware"]["threads_per_run"] == 1 and m["hardware"]["cpu_model"] and m["hardware"]["torch"]
    assert m["hardware"]["mujoco"] == mujoco.__version__ and m["hardware"]["numpy"] == np.__version__
    cmds = {r["name"]: r["command"] for r in m["runs"]}
    assert "td3bc_pp.py --gp-lambda 0 --no-cr --dataset" in cmds["td3bc__hopper-ER5__s0"]
    assert "--batch-size 32 --gp-repeats 2 --diag-size 20" in cmds["td3bc_pp__hopper-ER5__s0"]
    assert {r["status"] for r in m["runs"]} == {"finished"}

    # rerun: both finished, nothing runs
    again = run_cli("reproduce.py", *args)
    assert again.returncode == 0 and "2 skipped (finished)" in again.stdout and "started" not in again.stdout

    # a run without policy.pt (as if interrupted after its last checkpoint, at update 20) is resumed,
    # with the same result
    run = out / "runs" / "td3bc__hopper-ER5__s0"
    before = (run / "progress.csv").read_text()
    os.remove(run / "policy.pt")
    resumed = run_cli("reproduce.py", *args)
    assert resumed.returncode == 0, resumed.stdout
    assert "1 finished, 1 skipped (finished)" in resumed.stdout
    log = (out / "logs" / "td3bc__hopper-ER5__s0.log").read_text()
    assert f"python td3bc_pp.py --resume {run}" in log and "resumed" in log and "at update 20" in log
    assert (run / "policy.pt").exists() and (run / "progress.csv").read_text() == before


def test_a_larger_updates_extends_finished_runs(tmp_path):
    data = write_dataset(tmp_path / "hopper.npz", n=600)
    out = tmp_path / "study"
    args = ["--variants", "TD3+BC", "--dataset-file", f"hopper:ER5={data}", "--jobs", "1", *TINY, "--out", str(out)]
    assert run_cli("reproduce.py", *args).returncode == 0
    run = out / "runs" / "td3bc__hopper-ER5__s0"
    short = (run / "progress.csv").read_text()
    longer = [a if a != "20" else "30" for a in args]  # --updates 20 -> 30
    res = run_cli("reproduce.py", *longer)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "1 to extend to 30 updates" in res.stdout and "1 finished" in res.stdout
    assert f"python td3bc_pp.py --resume {run} --total-updates 30" in (out / "logs" / "td3bc__hopper-ER5__s0.log").read_text()
    assert [r["step"] for r in RR.read_progress(str(run / "progress.csv"))] == [10, 20, 30]
    assert (run / "progress.csv").read_text().startswith(short)  # the rows already written stay
    assert json.loads((run / "config.json").read_text())["total_updates"] == 30
    again = run_cli("reproduce.py", *longer)
    assert again.returncode == 0 and "1 skipped (finished)" in again.stdout


def test_report_of_the_tiny_study(tiny_study):
    out, _, res = tiny_study
    assert res.returncode == 0
    rep = run_cli("report.py", str(out), "--no-plots")
    assert rep.returncode == 0, rep.stderr
    md = (out / "report.md").read_text()
    # by hand: the default K of a run with 2 evaluations is 1 (a fifth, at least 1): the final evaluation
    row = table1_cells(md)[("hopper", "ER5")]
    for name, variant in (("td3bc__hopper-ER5__s0", "TD3+BC"), ("td3bc_pp__hopper-ER5__s0", "TD3BC++")):
        s = [r["eval/normalized_score"] for r in RR.read_progress(str(out / "runs" / name / "progress.csv"))]
        assert len(s) == 2
        assert row[variant].startswith(f"{s[1]:.1f} ± 0.0 (1) ")
    assert row["BC"] == "not run · 15.8"  # not run here; the paper's value beside it
    assert "| Task | Setting | BC | %BC | BEAR-QL | TD3+BC | %TD3+BC | BEAR++ | TD3BC++ |" in md
    assert "| TD3+BC | 1 |" in md and "| TD3BC++ | 1 |" in md  # measured speed, from study.json


def test_failed_run_is_reported(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_text("not an npz")
    out = tmp_path / "study"
    res = run_cli("reproduce.py", "--variants", "BC", "--dataset-file", f"hopper:ER5={bad}", *TINY, "--out", str(out))
    assert res.returncode == 1
    log = out / "logs" / "bc__hopper-ER5__s0.log"
    assert f"FAILED bc__hopper-ER5__s0: exit 2; log {log}" in res.stdout
    assert "error: cannot read" in log.read_text()
    assert "\n    error: cannot read" in res.stdout  # the failed run's last line, under its FAILED line
    assert json.loads((out / "study.json").read_text())["runs"][0]["status"] == "failed"


def test_export_is_a_small_study_the_report_reads(tiny_study, tmp_path):
    out, _, res = tiny_study
    assert res.returncode == 0
    dest = tmp_path / "committed" / "study-a"
    exp = run_cli("report.py", str(out), "--export", str(dest))
    assert exp.returncode == 0, exp.stderr
    assert sorted(os.listdir(dest)) == ["runs", "study.json"]
    for name in ("td3bc__hopper-ER5__s0", "td3bc_pp__hopper-ER5__s0"):
        assert sorted(os.listdir(dest / "runs" / name)) == sorted(RR.EXPORT_FILES)  # no checkpoint.pt
        assert (dest / "runs" / name / "progress.csv").read_bytes() == (out / "runs" / name / "progress.csv").read_bytes()
    a, _, _ = RR.build_report(str(out), plots=False, md_path=str(tmp_path / "a.md"))
    b, _, _ = RR.build_report(str(dest), plots=False, md_path=str(tmp_path / "b.md"))
    assert table1_cells(a) == table1_cells(b)
    assert "| TD3+BC | 1 |" in b  # the wall clocks, found inside the moved folder
    again = run_cli("report.py", str(out), "--export", str(dest))
    assert again.returncode == 2 and "exists and is not empty" in again.stderr and len(again.stderr.splitlines()) == 1
    assert not list((tmp_path / "committed").glob("*.tmp"))


def test_expert_policy_file_is_the_bundled_one_unless_the_named_file_is_the_recorded_one(tmp_path):
    """A dataset names its expert by the path of the clone that built it; the report reads that path only
    where it is the very file the dataset recorded (sha256) and the bundled experts/<name> is not, so a
    page reads the same from every clone; else the bundled file (held-out scores may have been added since)."""
    bundled = os.path.join(ROOT, "experts", "walker2d_expert.pt")
    with open(bundled, "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    other = tmp_path / "clone" / "experts" / "walker2d_expert.pt"
    other.parent.mkdir(parents=True)
    shutil.copy(bundled, other)
    assert RR._policy_file(str(other), sha) == bundled  # the same file in another clone: the bundled copy
    other.write_bytes(b"their own expert")
    mine = hashlib.sha256(b"their own expert").hexdigest()
    assert RR._policy_file(str(other), mine) == str(other)  # another expert, the recorded one: that file
    assert RR._policy_file(str(other), "0" * 64) == bundled  # neither is the recorded file (an older version)
    assert RR._policy_file(str(other), None) == bundled
    other.unlink()
    assert RR._policy_file(str(other), mine) == bundled  # the named path is gone
    lone = tmp_path / "lone_expert.pt"  # no bundled file of that name
    assert RR._policy_file(str(lone), None) is None
    lone.write_bytes(b"x")
    assert RR._policy_file(str(lone), None) == str(lone)


@pytest.mark.parametrize("page", ["docs/results.md", "investigations/long/report.md"])
def test_committed_pages_are_what_report_py_makes_of_the_committed_runs(page, tmp_path, monkeypatch):
    """Every number on the results pages comes from the committed run files: the command on a page's
    "Written by" line, run again on them (into a scratch folder), writes the same page, line for line."""
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(ROOT)
    with open(page) as f:
        committed = f.read()
    command = re.search(r"Written by `python benchmarks/report\.py ([^`]*)`", committed).group(1)
    argv = [a for arg in shlex.split(command) for a in (sorted(glob.glob(arg)) if "*" in arg else [arg])]
    assert "--no-dataset-files" in argv  # else the page would depend on dataset files that are not committed
    for flag in ("--md", "--plots"):  # the same paths below tmp_path, so the figure links read the same
        i = argv.index(flag) + 1
        argv[i] = str(tmp_path / argv[i])
    assert RR.main(argv) == 0
    with open(tmp_path / page) as f:
        assert f.read().replace(f"{tmp_path}{os.sep}", "") == committed


@pytest.mark.skipif(not os.path.isdir(os.path.join(ROOT, ".git")) or shutil.which("git") is None,
                    reason="needs the git checkout and git")
def test_exported_studies_in_docs_are_not_git_ignored():
    # An export under docs/results/studies/ holds a runs/ folder; an ignore rule for runs/ anywhere
    # (instead of the top-level /runs/) once kept a whole exported study out of the repository.
    for name in RR.EXPORT_FILES:
        path = os.path.join("docs", "results", "studies", "a-study-not-made", "runs", "td3bc__walker2d-ER5__s0", name)
        res = subprocess.run(["git", "check-ignore", "-q", path], cwd=ROOT)
        assert res.returncode == 1, f"{path} is git-ignored: an exported study would not be committed"
    assert subprocess.run(["git", "check-ignore", "-q", "runs/study/study.json"], cwd=ROOT).returncode == 0


def test_report_over_several_studies(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_run(a, "td3bc__walker2d-ER5__s0", [20, 80, 10, 20, 30])
    write_run(b, "td3bc__walker2d-ER5__s1", [40, 50, 20])
    write_run(b, "td3bc_pp__walker2d-ER7__s0", [60, 70], step=50_000)  # 100k updates: the paper's row is shown
    md, _, _ = RR.build_report([str(a), str(b)], final_evals=3, plots=False, md_path=str(tmp_path / "r.md"))
    pooled = [10, 20, 30, 40, 50, 20]  # the final 3 of each seed, from both studies
    mean = sum(pooled) / 6
    std = (sum((v - mean) ** 2 for v in pooled) / 6) ** 0.5
    t1 = table1_cells(md)
    # no expert level (no expert policy file, no dataset): holds and partial cannot be told apart, and it says so
    assert t1[("walker2d", "ER5")]["TD3+BC"] == f"{mean:.1f} ± {std:.1f} (2) fails · 8.6"  # two seeds, pooled
    assert t1[("walker2d", "ER7")]["TD3BC++"] == "65.0 ± 5.0 (1) no expert level · 100.2"
    assert t1[("walker2d", "ER7")]["TD3+BC"] == "not run · 19.6"
    write_run(tmp_path / "c", "td3bc__walker2d-ER5__s0", [1, 2])
    with pytest.raises(RP.UsageError, match="is in both"):
        RR.build_report([str(a), str(tmp_path / "c")], plots=False)
    res = run_cli("report.py", str(a), str(tmp_path / "c"), "--no-plots")
    assert res.returncode == 2 and "is in both" in res.stderr and len(res.stderr.splitlines()) == 1


# ---------------------------------------------------------------- report on hand-written runs
CSV_HEAD = ["step", "eval/normalized_score", "diag/grad_norm_policy_expert", "diag/grad_norm_policy_nonexpert",
            "gp/grad_norm_mean", "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
            "diag/q_expert_mean", "diag/q_nonexpert_mean"]


def write_run(study, name, scores, done=True, diag=True, q=False, step=1000):
    run = study / "runs" / name
    run.mkdir(parents=True)
    head = CSV_HEAD if diag else CSV_HEAD[:2]
    lines = [",".join(head)]
    for i, s in enumerate(scores):
        vals = [step * (i + 1), s] + ([0.5 + i, 2.0 * (i + 1), "" if "gp" not in name and "pp" not in name else 1.0,
                                       0.1, 0.2 * (i + 1), 3.0, 1.0] if diag else [])
        lines.append(",".join(map(str, vals)))
    (run / "progress.csv").write_text("\n".join(lines) + "\n")
    if done:
        (run / "policy.pt").write_text("")
    if q:
        rng = np.random.default_rng(0)
        n = len(scores)
        np.savez(run / "q_values.npz", step=1000 * np.arange(1, n + 1),
                 q_expert=rng.normal(3, 1, (n, 30)).astype(np.float32),
                 q_nonexpert=rng.normal(1, 1, (n, 40)).astype(np.float32))
    return run


def test_a_run_is_done_when_evaluated_at_its_planned_updates(tmp_path):
    """Committed runs carry no policy.pt: a run is done when its progress.csv reaches config.json's
    total_updates (the trainers evaluate at their last update); a run extended by --resume --total-updates
    is not, though its policy.pt of the shorter length is there; without total_updates, policy.pt decides."""
    run = write_run(tmp_path, "td3bc__walker2d-ER5__s0", [10, 20, 30], done=False)
    rows = RR.read_progress(str(run / "progress.csv"))  # steps 1000, 2000, 3000
    assert RR.finished(str(run), {"total_updates": 3000}, rows)
    (run / "policy.pt").write_text("")
    assert not RR.finished(str(run), {"total_updates": 4000}, rows)
    assert RR.finished(str(run), None, rows) and not RR.finished(str(tmp_path), {}, rows)


@pytest.fixture
def hand_study(tmp_path):
    study = tmp_path / "hand"
    write_run(study, "td3bc__walker2d-ER5__s0", [20, 80, 10, 20, 30], q=True)
    write_run(study, "td3bc__walker2d-ER5__s1", [30, 70, 30, 10, 20])
    write_run(study, "td3bc_pp__walker2d-ER5__s0", [20, 60, 90, 95, 100], done=False, q=True)
    write_run(study, "td3bc__walker2d-ER7__s0", [10, 12], diag=False)
    (study / "runs" / "bear_ql__walker2d-ER5__s0").mkdir(parents=True)  # started, no evaluation yet
    (study / "runs" / "bear_ql__walker2d-ER5__s0" / "progress.csv").write_text("step,eval/normalized_score\n")
    (study / "runs" / "scratch").mkdir()  # not a run folder: ignored
    return study


def table1_cells(md):
    """{(task, setting): {column: cell}} of Table 1, the Total row under ("Total", "")."""
    part = md.split("## Table 1", 1)[1].split("\n\n", 2)[1]
    head, _, *body = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in part.splitlines()]
    return {("Total", "") if r[0] == "**Total**" else (r[0], r[1]): dict(zip(head[2:], r[2:])) for r in body}


def test_table1_the_papers_seven_columns_totals_and_verdicts_by_hand(tmp_path):
    """Table 1 as the paper lays it out: per cell our score (mean ± population std over the final K = 3 of every
    seed, the seeds in brackets), the verdict against the one expert level of the task (84.7 here: holds =
    score >= 74.7 and no seed falls, i.e. no 3-evaluation stretch > 30 points below an earlier 3-evaluation
    plateau; fails = score < 50; partial otherwise) and the paper's value; a Total row with each ++ variant's
    change against its base. Every number below is worked out by hand."""
    study = tmp_path / "grid"
    write_run(study, "td3bc__hopper-ER1__s0", [80, 82, 84, 83, 85])  # final 84.0: holds
    write_run(study, "td3bc_pp__hopper-ER1__s0", [80, 81, 82, 80, 81])  # 81.0: holds, 3 below: costs nothing
    write_run(study, "td3bc__hopper-ER3__s0", [90, 90, 90, 20, 20, 20])  # 20.0 < 50: fails
    write_run(study, "td3bc_pp__hopper-ER3__s0", [85] * 6)
    write_run(study, "td3bc__hopper-ER5__s0", [85, 85, 85, 40, 40, 40, 80, 80, 80])  # fell 45 points, ends at 80
    write_run(study, "td3bc_pp__hopper-ER5__s0", [80] * 9)
    write_run(study, "td3bc__hopper-ER7__s0", [70] * 5)  # 70 < 74.7: partial
    write_run(study, "td3bc_pp__hopper-ER7__s0", [65, 65, 60, 70, 65])  # {60, 70, 65}: 65.0 ± 4.1, partial
    write_run(study, "td3bc_pp__hopper-ER7__s1", [55] * 5)  # pooled with seed 0's 3: 60.0 ± sqrt(200 / 6) = 5.8
    write_run(study, "bc__hopper-ER7__s0", [5, 9, 10, 11])  # 10.0 ± 0.8: fails
    write_run(study, "td3bc__hopper-EM__s0", [90] * 5)
    write_run(study, "td3bc_pp__hopper-EM__s0", [80] * 5)  # holds, 10 below TD3+BC
    write_run(study, "td3bc__hopper-ER0__s0", [85] * 5)
    write_run(study, "td3bc_pp__hopper-ER0__s0", [85] * 3, done=False)  # unfinished: running
    write_run(study, "bear_ql__hopper-ER3__s0", [40] * 3)
    write_run(study, "bear_pp__hopper-ER3__s0", [80] * 3)
    md, _, _ = RR.build_report(str(study), final_evals=3, plots=False, expert_levels={"hopper": 84.7})
    t1 = table1_cells(md)
    assert list(t1) == [("hopper", s) for s in ("Expert", "EM", "ER1", "ER3", "ER5", "ER7")] + [("Total", "")]
    assert t1[("hopper", "ER1")]["TD3+BC"] == "84.0 ± 0.8 (1) holds · 112.2"
    assert t1[("hopper", "ER3")]["TD3+BC"] == "20.0 ± 0.0 (1) fails · 112.1"
    assert t1[("hopper", "ER5")]["TD3+BC"] == "80.0 ± 0.0 (1) falls · 112.2"
    assert t1[("hopper", "ER7")]["TD3BC++"] == "60.0 ± 5.8 (2) partial · 112.1"
    assert t1[("hopper", "ER7")]["BC"] == "10.0 ± 0.8 (1) fails · 9.6"
    assert t1[("hopper", "ER3")]["BEAR++"] == "80.0 ± 0.0 (1) holds · 104.8"
    assert t1[("hopper", "Expert")]["TD3BC++"] == "85.0 ± 0.0 (1) running · 112.3"
    assert t1[("hopper", "ER1")]["%BC"] == "not run · 104.5"
    # on Expert %TD3+BC is TD3+BC run for run (X = 100): the TD3+BC cell, marked; %BC has no BC run to show
    assert t1[("hopper", "Expert")]["%TD3+BC"] == "85.0 ± 0.0 (1) holds, = TD3+BC · 112.3"
    assert t1[("hopper", "Expert")]["%BC"] == "not run · 111.8"
    # Total: ours over the cells finished; TD3+BC 85 + 90 + 84 + 20 + 80 + 70 = 429; TD3BC++'s Expert cell is
    # still running, shown but not summed: 80 + 81 + 85 + 80 + 60 = 386 over 5 cells, against TD3+BC's 344 on
    # the same cells, +12.2 %; BEAR-QL 40 and BEAR++ 80 on one cell, +100 %; the paper's sums over these six rows
    total = t1[("Total", "")]
    assert total["TD3+BC"] == "429.0 · 672.7"
    assert total["TD3BC++"] == "386.0 (5 of 6 cells; +12.2 % there; 1 running, not summed) · 673.2 (+0.1 %)"
    assert total["BEAR++"] == "80.0 (1 of 6 cells; +100.0 % there) · 575.9 (+55.6 %)"  # 575.9 / 370.1
    assert total["%BC"] == "not run · 273.4"
    assert "Expert level: hopper 84.7 (given with --expert-level)." in " ".join(md.split())


def test_the_papers_two_claims_cell_by_cell_by_hand(tmp_path):
    """The section that checks both of the paper's claims (TD3BC++ holds where TD3+BC fails; GP and CR cost
    nothing, TD3BC++ >= TD3+BC - 5, where TD3+BC holds), from the verdicts of Table 1 (rules as above)."""
    study = tmp_path / "grid"
    write_run(study, "td3bc__hopper-ER1__s0", [80, 82, 84, 83, 85])  # holds
    write_run(study, "td3bc_pp__hopper-ER1__s0", [80, 81, 82, 80, 81])  # holds, 3.0 below
    write_run(study, "td3bc__hopper-ER3__s0", [90, 90, 90, 20, 20, 20])  # fails
    write_run(study, "td3bc_pp__hopper-ER3__s0", [85] * 6)
    write_run(study, "td3bc__hopper-ER5__s0", [85, 85, 85, 40, 40, 40, 80, 80, 80])  # falls
    write_run(study, "td3bc_pp__hopper-ER5__s0", [80] * 9)
    write_run(study, "td3bc__hopper-ER7__s0", [70] * 5)  # partial
    write_run(study, "td3bc_pp__hopper-ER7__s0", [65] * 5)  # partial
    write_run(study, "td3bc__hopper-EM__s0", [90] * 5)
    write_run(study, "td3bc_pp__hopper-EM__s0", [80] * 5)  # both hold, TD3BC++ 10 below
    write_run(study, "td3bc__hopper-ER0__s0", [85] * 5)
    write_run(study, "td3bc_pp__hopper-ER0__s0", [85] * 3, done=False)  # running: no verdict yet
    write_run(study, "bear_ql__hopper-ER3__s0", [40] * 3)  # fails
    write_run(study, "bear_pp__hopper-ER3__s0", [80] * 3)  # holds
    md, _, _ = RR.build_report(str(study), final_evals=3, plots=False, expert_levels={"hopper": 84.7})
    part = " ".join(md.split("## The paper's two claims", 1)[1].split("\n## ", 1)[0].split())
    assert ("Verdicts per column: BEAR-QL fails 1; TD3+BC holds 3, partial 1, falls 1, fails 1; BEAR++ holds 1; "
            "TD3BC++ holds 4, partial 1.") in part
    for line in ("- TD3+BC fails, TD3BC++ holds: 1 (hopper ER3)", "- TD3+BC falls, TD3BC++ holds: 1 (hopper ER5)",
                 "- both hold, TD3BC++ ≥ TD3+BC − 5: 1 (hopper ER1)", "- both hold, TD3BC++ lower: 1 (hopper EM)",
                 "- neither TD3+BC nor TD3BC++ holds: 1 (hopper ER7)", "- BEAR-QL fails, BEAR++ holds: 1 (hopper ER3)"):
        assert line in part
    assert "hopper Expert" not in part  # a run is unfinished


def test_a_new_folder_of_runs_is_one_more_entry_and_fills_only_missing_cells(tmp_path):
    """The results page's command lists its folders; a folder given with --fill gives only the cells (task,
    setting, variant) no folder before it has. A fake baselines grid: its BC run of a cell the study already has
    is left out (the study's seeds make that cell), its %BC and %TD3+BC runs are read (the names and config.json
    of reproduce.py's pct_bc / pct_td3bc), and the cells it lacks stay "not run"."""
    study, base = tmp_path / "studies" / "walker2d-ER5", tmp_path / "baselines"
    write_run(study, "bc__walker2d-ER5__s0", [2, 3, 4])
    write_run(study, "bc__walker2d-ER5__s1", [4, 5, 6])
    write_run(study, "td3bc__walker2d-ER0__s0", [90, 91, 92])
    write_run(base, "bc__walker2d-ER5__s0", [50, 60, 70])  # the same cell at another horizon: left out
    write_run(base, "bc__walker2d-ER1__s0", [10, 20, 30])
    write_run(base, "pct_bc__walker2d-ER5__s0", [6, 7, 8])
    write_run(base, "pct_td3bc__walker2d-ER5__s0", [30, 40, 50])
    for name, algo in (("pct_bc__walker2d-ER5__s0", "%BC"), ("pct_td3bc__walker2d-ER5__s0", "%TD3+BC")):
        (base / "runs" / name / "config.json").write_text(json.dumps({"algo": algo, "seed": 0}))
    md_path = tmp_path / "r.md"
    res = run_cli("report.py", str(study), "--fill", str(base), "--no-plots", "--md", str(md_path), "--final-evals", "1",
                  "--expert-level", "walker2d=85.2")
    assert res.returncode == 0, res.stderr
    assert "1 run(s) left out, their cells come from the folders before it" in res.stderr
    t1 = table1_cells(md_path.read_text())
    assert t1[("walker2d", "ER5")]["BC"] == "5.0 ± 1.0 (2) fails · 1.0"  # the study's two seeds, not the fill's
    assert t1[("walker2d", "ER5")]["%BC"] == "8.0 ± 0.0 (1) fails · 1.2"
    assert t1[("walker2d", "ER5")]["%TD3+BC"] == "50.0 ± 0.0 (1) partial · 19.9"
    assert t1[("walker2d", "ER1")]["BC"] == "30.0 ± 0.0 (1) fails · 7.1"
    assert t1[("walker2d", "ER1")]["%BC"] == "not run · 2.6"
    assert t1[("walker2d", "Expert")]["%TD3+BC"] == "92.0 ± 0.0 (1) holds, = TD3+BC · 101.3"
    assert t1[("walker2d", "Expert")]["%BC"] == "not run · 60.9"  # no BC run on Expert to stand for it
    # without the fill folder every baseline cell of the grid is "not run"
    md, _, _ = RR.build_report([str(study)], final_evals=1, plots=False, md_path=str(tmp_path / "s.md"))
    assert table1_cells(md)[("walker2d", "ER5")]["%TD3+BC"] == "not run · 19.9"
    with pytest.raises(RP.UsageError, match="is in both"):  # pooled folders still may not share a run
        RR.build_report([str(study), str(base)], plots=False, md_path=str(tmp_path / "t.md"))


def test_the_papers_table_is_its_table_1():
    """PAPER holds the paper's Table 1 (MuJoCo, its seven columns of ours): each column sums to the paper's Total
    row (BEAR-QL and %TD3+BC to 952.3 and 561.9, where the paper prints 952.1 and 561.8), and the totals give the
    paper's +21.6 % (TD3BC++ over TD3+BC) and +78.3 % (BEAR++ over BEAR-QL)."""
    cells = [(t, s) for t in ("walker2d", "hopper", "halfcheetah") for s in ("ER0", "EM", "ER1", "ER3", "ER5", "ER7")]
    sums = {v: round(sum(RR.PAPER[(t, s, v)] for t, s in cells), 1) for v in RR.COLUMNS}
    assert sums == {"bc": 796.2, "pct_bc": 704.1, "bear_ql": 952.3, "td3bc": 1577.8, "pct_td3bc": 561.9,
                    "bear_pp": 1697.9, "td3bc_pp": 1918.5}
    assert round(100 * (sums["td3bc_pp"] / sums["td3bc"] - 1), 1) == 21.6
    assert round(100 * (sums["bear_pp"] / sums["bear_ql"] - 1), 1) == 78.3
    assert len(RR.PAPER) == 18 * 7


def test_the_results_page_opens_with_table1_and_names_one_expert_level_per_task():
    """docs/results.md: at most 300 lines, Table 1 with the seven columns and its Total row in the first 40 lines,
    and one expert level per task, the one every verdict uses (the Expert files' own scores)."""
    with open(os.path.join(ROOT, "docs", "results.md")) as f:
        page = f.read()
    lines = page.splitlines()
    assert len(lines) <= 300
    head = "| Task | Setting | BC | %BC | BEAR-QL | TD3+BC | %TD3+BC | BEAR++ | TD3BC++ |"
    assert head in lines[:40] and any(ln.startswith("| **Total** | 18 cells |") for ln in lines[:40])
    total = table1_cells(page)[("Total", "")]
    assert total["TD3+BC"].startswith("948.3 · ") and total["TD3BC++"].startswith("1,402.6 (+47.9 %) · 1,918.5 (+21.6 %)")
    flat = " ".join(page.split())
    assert "Expert level: walker2d 85.2, hopper 84.7, halfcheetah 76.0 (given with --expert-level)." in flat
    prose = " ".join(ln for ln in lines if not ln.startswith("|"))  # the tables hold scores, the prose the levels
    for other in ("89.1", "85.9", "81.4", "84.4", "86.1"):  # the experts' held-out scores, the datasets' expert parts
        assert other not in prose, other


def test_report_table_by_hand(hand_study):
    md, _, notes = RR.build_report(str(hand_study), final_evals=3, plots=False, expert_levels={"walker2d": 100.0})
    t1 = table1_cells(md)
    # TD3+BC ER5, final 3 of each seed: {10, 20, 30} and {30, 10, 20} -> mean 20, std sqrt(400/6) = 8.165
    # TD3BC++ ER5, one seed, unfinished: {90, 95, 100} -> 95, sqrt(50/3) = 4.08; TD3+BC ER7 has 2 < 3 evals: 11 ± 1
    assert t1[("walker2d", "ER5")]["TD3+BC"] == "20.0 ± 8.2 (2) fails · 8.6"
    assert t1[("walker2d", "ER5")]["TD3BC++"] == "95.0 ± 4.1 (1) running · 104.4"
    assert t1[("walker2d", "ER5")]["BEAR-QL"] == "running · 5.2"  # started, not evaluated yet
    assert t1[("walker2d", "ER7")]["TD3+BC"] == "11.0 ± 1.0 (1) fails · 19.6"
    assert t1[("walker2d", "ER7")]["TD3BC++"] == "not run · 100.2"
    assert any("scratch" in n for n in notes)
    # default K: a fifth of each run's 5 evaluations, at least 1 -> the last one: {30, 20} -> 25.0 ± 5.0
    # (not the whole curves: K = 10 gave 32.0 ± 22.7); no expert level to be found: said, not invented
    md_auto, _, _ = RR.build_report(str(hand_study), plots=False)
    assert table1_cells(md_auto)[("walker2d", "ER5")]["TD3+BC"] == "25.0 ± 5.0 (2) fails · 8.6"
    assert "no expert level found" in " ".join(md_auto.split()) and "pass --expert-level TASK=SCORE" in " ".join(md_auto.split())


def test_report_without_matplotlib(hand_study, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    md, pngs, _ = RR.build_report(str(hand_study), final_evals=3)
    assert pngs == [] and not (hand_study / "plots").exists()
    assert "matplotlib is not installed. `pip install matplotlib`" in md
    assert table1_cells(md)[("walker2d", "ER5")]["TD3+BC"].startswith("20.0 ± 8.2 (2) ")


def test_report_plots(hand_study, tmp_path):
    pytest.importorskip("matplotlib")
    plots, md_path = tmp_path / "figs", tmp_path / "out" / "r.md"
    res = run_cli("report.py", str(hand_study), "--final-evals", "3", "--plots", str(plots), "--md", str(md_path))
    assert res.returncode == 0, res.stderr
    # one grid of curves per task, Figs. 3 and 4 over the cells with diagnostics (ER7 has none), Fig. 6
    want = ["curves_walker2d.png", "gradnorm.png", "divergence.png", "qhist.png"]
    assert sorted(os.listdir(plots)) == sorted(want)
    for name in want:
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = md_path.read_text()
    assert "](../figs/qhist.png)" in md and "](../figs/curves_walker2d.png)" in md


def test_report_hist_settings(hand_study, tmp_path):
    # --hist-setting repeats; a setting without a with/without-GP pair is named, not silently skipped
    pytest.importorskip("matplotlib")
    plots = tmp_path / "figs"
    res = run_cli("report.py", str(hand_study), "--plots", str(plots), "--md", str(tmp_path / "r.md"),
                  "--hist-setting", "walker2d:ER7", "--hist-setting", "walker2d:ER5")
    assert res.returncode == 0, res.stderr
    assert [n for n in os.listdir(plots) if n.startswith("qhist")] == ["qhist.png"]
    assert "note: no Q histogram for walker2d ER7: it needs q_values.npz of a TD3+BC run" in res.stderr
    res = run_cli("report.py", str(hand_study), "--no-plots", "--md", str(tmp_path / "r.md"),
                  "--hist-setting", "walker2d")
    assert res.returncode == 2 and res.stderr.startswith("error: bad dataset 'walker2d'")


def test_report_preamble(hand_study, tmp_path):
    pre, md_path = tmp_path / "pre.md", tmp_path / "page.md"
    pre.write_text("# Results\n\nWhat we saw.\n")
    res = run_cli("report.py", str(hand_study), "--no-plots", "--preamble", str(pre), "--md", str(md_path))
    assert res.returncode == 0, res.stderr
    assert md_path.read_text().startswith("# Results\n\nWhat we saw.\n\nWritten by `")
    # The report names the whole command that wrote it, so the page can be regenerated as it is.
    assert (f"Written by `python benchmarks/report.py {hand_study} --no-plots --preamble {pre} --md {md_path}`"
            in md_path.read_text())
    bad = run_cli("report.py", str(hand_study), "--preamble", str(tmp_path / "nope.md"), "--md", str(md_path))
    assert bad.returncode == 2 and "cannot read --preamble" in bad.stderr and len(bad.stderr.splitlines()) == 1


# ---------------------------------------------------------------- the expert score
def test_expert_score_from_dataset_episodes(tmp_path):
    # episodes: expert, 3 steps, terminates (return 3); expert, 4 steps, time limit (8); expert, 2 steps,
    # cut by the non-expert part (left out); non-expert, 2 steps. ref (0, 10): (3 + 8) / 2 -> 55.
    rew = np.array([1, 1, 1, 2, 2, 2, 2, 5, 5, 0, 0], np.float32)
    term = np.zeros(11, bool)
    term[2] = True
    tout = np.zeros(11, bool)
    tout[[6, 8, 10]] = True
    exp = np.arange(11) < 9
    np.savez(tmp_path / "d.npz", rewards=rew, terminals=term, timeouts=tout, is_expert=exp)
    assert RR._dataset_expert_score(str(tmp_path / "d.npz"), 0.0, 10.0) == (55.0, 2)


def test_expert_score_from_policy_file(tmp_path):
    torch = pytest.importorskip("torch")
    # the picking score (eval_normalized, eval_pick) is never the reference; eval_heldout is
    pick = {"normalized": 97.5, "return_mean": 1.0, "return_std": 0.0, "episodes": 10, "seeds": [1, 10]}
    torch.save({"format": "policy-v1", "eval_normalized": 97.5, "eval_pick": pick}, tmp_path / "expert.pt")
    cfg = {"dataset_metadata": {"sources": [{"role": "expert", "spec": f"policy:{tmp_path / 'expert.pt'}"}]}}
    run = RR.RunData("td3bc__walker2d-ER5__s0", "td3bc", "walker2d", "ER5", 0, str(tmp_path), [], cfg, True)
    assert RR.expert_reference("walker2d", [run])["score"] is None
    held = dict(pick, normalized=93.25, episodes=50, seeds=[20000, 20049])
    torch.save({"format": "policy-v1", "eval_normalized": 97.5, "eval_pick": pick, "eval_heldout": held},
               tmp_path / "expert.pt")
    ref = RR.expert_reference("walker2d", [run])
    assert ref["score"] == 93.25 and "held-out evaluation, 50 episodes" in ref["label"] and "expert.pt" in ref["label"]


# ---------------------------------------------------------------- one study at a time, scale changes, Ctrl-C
def test_dry_run_warns_about_a_run_made_at_another_scale(tmp_path, capsys):
    data = write_dataset(tmp_path / "tiny.npz", n=50)
    run = tmp_path / "study" / "runs" / "bc__hopper-ER5__s0"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"total_updates": 10}))
    (run / "policy.pt").write_text("")
    RP.main(["--dry-run", "--variants", "BC", "--seeds", "0", "--dataset-file", f"hopper:ER5={data}", "--updates", "20",
             "--out", str(tmp_path / "study")])
    assert "warning: bc__hopper-ER5__s0 was made with --total-updates 10 (this study asks 20); it is kept at 10" \
        in capsys.readouterr().out


def test_dry_run_prints_the_cost_estimate(tmp_path):
    data = write_dataset(tmp_path / "tiny.npz", n=50)
    res = run_cli("reproduce.py", "--dry-run", "--variants", "TD3BC++", "BEAR-QL", "--seeds", "0", "1",
                  "--dataset-file", f"hopper:ER5={data}", "--updates", "360000", "--jobs", "2", "--out", str(tmp_path / "s"))
    assert res.returncode == 0, res.stderr
    # by hand from the measured speeds stated in reproduce.py: 2 x 360k / 52 + 2 x 360k / 16 updates/s
    hours = (2 * 360_000 / RP.MEASURED_UPDATES_PER_S["td3bc_pp"] + 2 * 360_000 / RP.MEASURED_UPDATES_PER_S["bear_ql"]) / 3600
    assert f"estimate: ≈ {hours:.1f} CPU-hours of training (≈ {hours / 2:.1f} h with --jobs 2)" in res.stdout
    assert "1 job(s)" in run_cli("reproduce.py", "--dry-run", "--dataset-file", f"hopper:ER5={data}",
                                 "--out", str(tmp_path / "s")).stdout  # --jobs defaults to 1


def start_study(args, sigint=signal.SIG_DFL):
    # As from a terminal, where Ctrl-C reaches the program: SIGINT at its default even when pytest itself
    # was started with SIGINT ignored (`nohup pytest ... &`), which Python would pass on to the runner.
    # sigint=SIG_IGN: as `python benchmarks/reproduce.py ... &` from a script, which starts it ignored.
    return subprocess.Popen([sys.executable, os.path.join(ROOT, "benchmarks", "reproduce.py"), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))


def interrupt_and_check(tmp_path, backend, sigint=signal.SIG_DFL):
    """Start a long run, wait for its first checkpoint, send SIGINT to reproduce.py: it must pass the
    signal to the trainer, wait for it, record the run as interrupted and exit 130; the next call resumes it."""
    data = write_dataset(tmp_path / "hopper.npz", n=600)
    out = tmp_path / "study"
    args = ["--variants", "TD3+BC", "--seeds", "0", "--dataset-file", f"hopper:ER5={data}", "--updates", "10000000",
            "--eval-every", "5000000", "--eval-episodes", "1", "--save-every", "10",
            "--extra=--batch-size 32 --diag-size 20", "--out", str(out), *backend]
    proc = start_study(args, sigint)
    ckpt = out / "runs" / "td3bc__hopper-ER5__s0" / "checkpoint.pt"
    wait_for(ckpt.exists, proc, "checkpoint.pt")
    proc.send_signal(signal.SIGINT)
    text, _ = proc.communicate(timeout=SAFETY)
    assert proc.returncode == 130, text
    assert "interrupted: run the same command again to resume" in text
    log = (out / "logs" / "td3bc__hopper-ER5__s0.log").read_text()
    child = int(log.split("=== pid ", 1)[1].split()[0])
    assert not os.path.exists(f"/proc/{child}"), "the training process outlived the runner"
    assert json.loads((out / "study.json").read_text())["runs"][0]["status"] == "interrupted"
    res = run_cli("reproduce.py", *args, "--dry-run")
    assert f"[resume] td3bc__hopper-ER5__s0: python td3bc_pp.py --resume {ckpt.parent}" in res.stdout


def test_ctrl_c_stops_the_children(tmp_path):
    interrupt_and_check(tmp_path, [])


def test_sigint_stops_a_runner_started_in_the_background(tmp_path):
    """`reproduce.py ... &` from a script starts with SIGINT ignored; `kill -INT` must still stop it as Ctrl-C does."""
    interrupt_and_check(tmp_path, [], sigint=signal.SIG_IGN)


def _need_ray():
    pytest.importorskip("ray", reason="the Ray backend needs `pip install ray` (requirements-extra.txt)")


def test_ray_gives_the_local_pool_files_and_resumes(tiny_study, tmp_path):
    # The same 2-run grid on a local Ray (2 CPUs) as on the local pool (tiny_study) gives the same files;
    # one of its runs starts as a copy of the local run stopped after its last checkpoint (no policy.pt),
    # so the same call shows that Ray resumes from the run folder as the local pool does.
    _need_ray()
    local, args, res = tiny_study
    assert res.returncode == 0
    out = tmp_path / "ray-study"
    resumed = out / "runs" / "td3bc__hopper-ER5__s0"
    shutil.copytree(local / "runs" / "td3bc__hopper-ER5__s0", resumed)
    os.remove(resumed / "policy.pt")
    # `--ray local`: a new local Ray of its own; `auto` would join any cluster running on the machine, and on a
    # shared machine that may be another test session's, which can stop mid-test.
    args = [a if a != str(local) else str(out) for a in args] + ["--ray", "local"]  # --jobs 2: 2 CPUs
    got = run_cli("reproduce.py", *args)
    assert got.returncode == 0, got.stdout + got.stderr
    assert "1 to resume" in got.stdout and "1 to start" in got.stdout and "Ray: 2 CPU(s)" in got.stdout, got.stdout
    assert "2 finished" in got.stdout
    assert f"python td3bc_pp.py --resume {resumed}" in (out / "logs" / "td3bc__hopper-ER5__s0.log").read_text()
    for name in ("td3bc__hopper-ER5__s0", "td3bc_pp__hopper-ER5__s0"):
        assert (out / "runs" / name / "policy.pt").exists()
        assert (out / "runs" / name / "progress.csv").read_bytes() == (local / "runs" / name / "progress.csv").read_bytes()
        with np.load(out / "runs" / name / "q_values.npz") as a, np.load(local / "runs" / name / "q_values.npz") as b:
            assert all(np.array_equal(a[k], b[k]) for k in b.files)
    assert json.loads((out / "study.json").read_text())["backend"] == "ray local"


def test_ray_addresses(monkeypatch):
    """--ray auto joins the running cluster, else starts a local Ray with --jobs CPUs; --ray local always
    starts a new one (never joining another's). A stand-in ray module records what is asked of Ray."""
    calls, running = [], []

    class FakeRay:
        def init(self, address=None, num_cpus=None, **kw):
            calls.append((address, num_cpus))
            if address == "auto" and not running:
                raise ConnectionError("no cluster")

        def cluster_resources(self):
            return {"CPU": 3}

    monkeypatch.setitem(sys.modules, "ray", FakeRay())
    RP.connect_ray("auto", 3)
    assert calls == [("auto", None), (None, 3)]
    calls.clear()
    running.append(True)
    RP.connect_ray("auto", 3)
    RP.connect_ray("local", 3)
    assert calls == [("auto", None), ("local", 3)]


def test_ray_ctrl_c_stops_the_children(tmp_path):
    _need_ray()
    interrupt_and_check(tmp_path, ["--ray", "local"])


# ---------------------------------------------------------------- report: plain run folders, the rule, labels
def test_report_reads_plain_run_folders(tmp_path):
    runs = tmp_path / "runs"
    for i, (algo, seed, scores) in enumerate((("TD3+BC", 0, [20, 80, 10]), ("TD3BC++", 0, [50, 90, 95]),
                                              ("TD3+BC", 1, [40, 60, 20]), ("%BC", 0, [1, 2]), ("CQL", 0, [3]))):
        run = runs / ("nested" if i == 2 else "") / f"expert-random-50__run{i}"  # found at any depth
        run.mkdir(parents=True)
        cfg = {"algo": algo, "seed": seed, "dataset_metadata": {"task": "walker2d", "ratio": 0.5,
                                                                 "setting": "expert-random-50"}}
        (run / "config.json").write_text(json.dumps(cfg))
        # the string column eval/episode_returns (space-separated returns) is read as no number
        (run / "progress.csv").write_text("step,eval/normalized_score,eval/episode_returns\n"
                                          + "".join(f"{1000 * (j + 1)},{v},{v} {v}\n" for j, v in enumerate(scores)))
    res = run_cli("report.py", str(runs), "--no-plots", "--md", str(tmp_path / "r.md"), "--final-evals", "3")
    assert res.returncode == 0, res.stderr
    t1 = table1_cells((tmp_path / "r.md").read_text())[("walker2d", "ER5")]
    vals = [20, 80, 10, 40, 60, 20]
    mean = sum(vals) / 6
    std = (sum((v - mean) ** 2 for v in vals) / 6) ** 0.5
    assert t1["TD3+BC"].startswith(f"{mean:.1f} ± {std:.1f} (2) ")
    assert t1["TD3BC++"].startswith("78.3 ± 20.1 (1) ")  # {50, 90, 95}: population std 20.1
    assert t1["%BC"].startswith("1.5 ± 0.5 (1) ")  # the percentile baseline is a column of the paper's table
    assert "ignored run folder" in res.stderr and "'CQL' is no Table 1 variant" in res.stderr
    one = run_cli("report.py", str(runs / "expert-random-50__run1"), "--no-plots", "--md", str(tmp_path / "one.md"),
                  "--final-evals", "3")
    assert one.returncode == 0
    assert table1_cells((tmp_path / "one.md").read_text())[("walker2d", "ER5")]["TD3BC++"].startswith("78.3 ± 20.1 (1) ")


def test_report_refuses_a_folder_without_runs(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    res = run_cli("report.py", str(tmp_path / "empty"), "--no-plots")
    assert res.returncode == 2 and res.stderr.startswith("error: no runs in") and len(res.stderr.splitlines()) == 1
    assert not (tmp_path / "empty" / "report.md").exists()


def test_default_final_evals_are_a_fifth_of_the_run():
    # K = a fifth of a run's evaluations, at least 1 and at most 10: the paper's K = 10 at its 200 evaluations
    assert [RR.final_k(n) for n in (1, 2, 5, 9, 10, 14, 15, 30, 49, 50, 200)] == [1, 1, 1, 1, 2, 2, 3, 6, 9, 10, 10]


def test_a_short_run_is_scored_by_its_end_not_its_whole_curve(tmp_path):
    """Two 5k-update runs of 5 evaluations: TD3+BC peaks early and falls, TD3BC++ is still rising. Whole
    curves (K = 10 > 5) put TD3BC++ (21.6) below TD3+BC (24.0); the default K (1 of 5) scores their ends."""
    study = tmp_path / "s"
    write_run(study, "td3bc__walker2d-ER3__s0", [30, 50, 25, 10, 5])
    write_run(study, "td3bc_pp__walker2d-ER3__s0", [-1, 2, 10, 40, 57])
    res = run_cli("report.py", str(study), "--no-plots", "--md", str(tmp_path / "r.md"))
    assert res.returncode == 0, res.stderr
    md = (tmp_path / "r.md").read_text()
    row = table1_cells(md)[("walker2d", "ER3")]
    assert (row["TD3+BC"].split(" (")[0], row["TD3BC++"].split(" (")[0]) == ("5.0 ± 0.0", "57.0 ± 0.0")
    assert f"{RR.FINAL_RULE}; here K = 1," in " ".join(md.split())
    assert f"Written by `python benchmarks/report.py {study} --no-plots --md" in md  # no --final-evals added
    whole, _, _ = RR.build_report(str(study), final_evals=10, plots=False, md_path=str(tmp_path / "k10.md"))
    row = table1_cells(whole)[("walker2d", "ER3")]
    assert (row["TD3+BC"].split(" (")[0], row["TD3BC++"].split(" (")[0]) == ("24.0 ± 15.9", "21.6 ± 22.9")
    # each seed its own K: 10 evaluations -> the last 2 (40, 60), 5 -> the last 1 (80); pooled 60.0 ± 16.3
    write_run(study, "td3bc__walker2d-ER5__s0", [0] * 8 + [40, 60])
    write_run(study, "td3bc__walker2d-ER5__s1", [1, 2, 3, 4, 80])
    md, _, _ = RR.build_report(str(study), plots=False, md_path=str(tmp_path / "r2.md"))
    assert table1_cells(md)[("walker2d", "ER5")]["TD3+BC"].startswith("60.0 ± 16.3 (2) ")
    assert "here K = 1–2," in md


def figure_texts(monkeypatch):
    """{png name: (every title, label, legend and figure text, number of shaded bands)} of the figures saved."""
    import matplotlib.figure
    seen, save = {}, matplotlib.figure.Figure.savefig

    def record(fig, path, *a, **k):
        words = [t.get_text() for t in fig.texts] + [fig._suptitle.get_text() if fig._suptitle else ""]
        for ax in fig.axes:
            words += [ax.get_title(), ax.get_ylabel(), *(t.get_text() for t in ax.texts)]
            if ax.get_legend():
                words += [t.get_text() for t in ax.get_legend().get_texts()]
        seen[os.path.basename(str(path))] = (" | ".join(words), sum(len(ax.collections) for ax in fig.axes))
        return save(fig, path, *a, **k)
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", record)
    return seen


def test_one_seed_is_drawn_as_one_seed(tmp_path, monkeypatch):
    """One seed: no min–max band and no "min–max" or "mean over seeds" in titles, legends and captions;
    two seeds: the band and its words."""
    pytest.importorskip("matplotlib")
    seen = figure_texts(monkeypatch)
    study = tmp_path / "one"
    write_run(study, "td3bc__walker2d-ER5__s0", [20, 80, 10, 20, 30], q=True)
    write_run(study, "td3bc_pp__walker2d-ER5__s0", [20, 60, 90, 95, 100], q=True)
    md, _, _ = RR.build_report(str(study), md_path=str(tmp_path / "one.md"), plot_dir=str(tmp_path / "p1"))
    assert set(seen) == {"curves_walker2d.png", "gradnorm.png", "divergence.png", "qhist.png"}
    for name, (words, bands) in seen.items():
        assert bands == 0 and "min–max" not in words and "mean over seeds" not in words, (name, words)
    assert "walker2d ER5: one seed each" in seen["curves_walker2d.png"][0]
    assert "TD3+BC (1 seed)" in seen["curves_walker2d.png"][0]
    flat = " ".join(md.split())
    assert "min–max" not in flat and "mean over seeds" not in flat and "normalised score per evaluation; one seed each" in flat
    seen.clear()
    write_run(study, "td3bc__walker2d-ER5__s1", [30, 70, 30, 10, 20], q=True)
    md, _, _ = RR.build_report(str(study), md_path=str(tmp_path / "two.md"), plot_dir=str(tmp_path / "p2"))
    words, bands = seen["curves_walker2d.png"]
    assert bands == 1 and "mean over seeds, min–max shaded" in words  # TD3+BC's two seeds; TD3BC++ has one
    assert "band: min–max over seeds (none for one seed)" in " ".join(md.split())
    words, bands = seen["qhist.png"]  # mean Q of expert and non-expert actions: TD3+BC's two bands
    assert bands == 2 and "TD3+BC, expert a (2 seeds)" in words and "TD3BC++, non-expert a (1 seed)" in words


def test_past_150k_figure_has_no_band_for_one_seed(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    seen = figure_texts(monkeypatch)
    write_long_run(tmp_path / "long", "s0", [(10_000 * (i + 1), 90.0, 1, 1, 1, 1, 1, 1, 1, (3600.0,)) for i in range(16)])
    RR.build_report(str(tmp_path / "long"), md_path=str(tmp_path / "r.md"), plot_dir=str(tmp_path / "p"))
    words, bands = seen["curves_past_150k.png"]
    assert bands == 0 and "min–max" not in words and "TD3BC++ (1 seed)" in words and ": mean" not in words


def test_divergence_figure_says_cr_diverges_on_non_expert_states_by_design(tmp_path, monkeypatch):
    # Fig. 4: TD3BC++'s larger divergence on non-expert states is CR relaxing the BC term there, not a fault
    pytest.importorskip("matplotlib")
    seen = figure_texts(monkeypatch)
    study = tmp_path / "s"
    write_run(study, "td3bc__walker2d-ER5__s0", [20, 80, 10])
    write_run(study, "td3bc_pp__walker2d-ER5__s0", [20, 60, 90])
    md, _, _ = RR.build_report(str(study), md_path=str(tmp_path / "r.md"), plot_dir=str(tmp_path / "p"))
    note = "TD3BC++ diverging more on non-expert states than TD3+BC is CR's intended effect"
    assert note in seen["divergence.png"][0]  # on the figure itself
    caption = md.split("![Divergence on expert vs non-expert states", 1)[1].split("\n\n", 2)[1]
    assert note in " ".join(caption.split())
    assert note not in seen["gradnorm.png"][0]
    seen.clear()
    write_run(tmp_path / "base", "td3bc__walker2d-ER5__s0", [20, 80, 10])  # no CR variant: no such note
    RR.build_report(str(tmp_path / "base"), md_path=str(tmp_path / "b.md"), plot_dir=str(tmp_path / "pb"))
    assert "intended effect" not in seen["divergence.png"][0]


def test_plot_labels(tmp_path):
    pytest.importorskip("matplotlib")
    import plots as P
    assert (P.seeds_label(1), P.seeds_label(3)) == ("1 seed", "3 seeds")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
    fig, ax = plt.subplots()
    ax.plot([0, 1000, 1200, 2000, 150000], [1.3, 2, 3, 6, 9])
    P._updates_axis(ax, FuncFormatter)
    P._log_axis(ax, LogLocator, FuncFormatter, NullFormatter)
    fig.canvas.draw()
    fmt = ax.xaxis.get_major_formatter()
    assert [fmt(x, 0) for x in (0, 1000, 1200, 2000, 150000)] == ["0", "1k", "1.2k", "2k", "150k"]
    lo, hi = ax.get_ylim()
    labelled = [t for t in ax.yaxis.get_majorticklocs() if lo <= t <= hi]
    assert len(labelled) >= 3, labelled  # a curve within one decade still gets several labelled ticks
    plt.close(fig)


def test_a_dataset_is_built_once_for_the_runs_that_share_it(tmp_path):
    # Two runs start together (--jobs 2) on a dataset that does not exist yet: one builds it (a file
    # lock), the other waits for it and uses it.
    out, data = tmp_path / "study", tmp_path / "data"
    res = run_cli("reproduce.py", "--variants", "BC", "--datasets", "hopper:ER5", "--dataset-size", "200",
                  "--data-dir", str(data), "--jobs", "2", *TINY, "--seeds", "0", "1", "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 finished" in res.stdout and (data / "hopper-ER5-200.npz").exists()
    log = (out / "logs" / "build__hopper-ER5.log").read_text()
    assert log.count("make_contaminated.py --paper hopper ER5 --local --size 200") == 1
    assert json.loads((out / "study.json").read_text())["datasets"][0]["build_status"] == "ok"


def test_a_tasks_datasets_take_their_expert_part_from_its_expert_file(tmp_path):
    # Where the grid has TASK:ER0 (the bundled expert's N transitions alone), the task's ER-r and EM
    # builds read their expert part from that file instead of rolling the expert out again. The
    # arrays must be the ones `--paper TASK SETTING --local` makes: the first N - n rows of the same
    # rollout (policy, seed 0, noise), then the same random (seed 1) or medium (seed 1) rows.
    data = tmp_path / "data"
    plan = {d.key: d for d in RP.plan_datasets(["hopper:ER3", "hopper:EM", "hopper:ER0", "walker2d:ER5"], [],
                                               300, str(data))}
    er0 = str(data / "hopper-ER0-300.npz")
    assert plan["hopper-ER0"].needs is None and plan["hopper-ER0"].build[2:4] == ["--expert",
                                                                                 "policy:experts/hopper_expert.pt"]
    assert plan["hopper-ER3"].needs is plan["hopper-ER0"] and plan["hopper-EM"].needs is plan["hopper-ER0"]
    assert plan["hopper-ER3"].build == ["python", "make_contaminated.py", "--expert", f"npz:{er0}", "--non-expert",
                                        "random:Hopper-v5", "--setting", "ER3", "--task", "hopper", "--size", "300",
                                        "--out", str(data / "hopper-ER3-300.npz")]
    assert plan["hopper-EM"].build[3:8] == [f"npz:{er0}", "--non-expert", "policy:experts/hopper_medium.pt",
                                            "--setting", "EM"]
    assert plan["walker2d-ER5"].needs is None and "--paper" in plan["walker2d-ER5"].build  # no walker2d ER0 here

    # The grid builds ER0 first (the run on ER3 waits for it), then the one that reads it; EM is built here
    # through the same path a run takes (its dataset, after the one it reads).
    out = tmp_path / "study"
    res = run_cli("reproduce.py", "--variants", "BC", "--datasets", "hopper:ER3", "hopper:ER0",
                  "--dataset-size", "300", "--data-dir", str(data), "--jobs", "2", *TINY, "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "2 finished" in res.stdout
    assert RP.ensure_dataset(RP.build_job(plan["hopper-EM"], str(out)), RP._wait) == 0
    study = {d["key"]: d for d in json.loads((out / "study.json").read_text())["datasets"]}
    assert study["hopper-ER3"]["build_reads"] == er0 and study["hopper-ER0"]["build_reads"] is None
    sys.path.insert(0, ROOT)
    import make_contaminated as MC
    for setting in ("ER3", "EM"):
        ref = tmp_path / f"paper-{setting}.npz"
        assert MC.main(["--paper", "hopper", setting, "--local", "--size", "300", "--out", str(ref),
                        "--experts-dir", os.path.join(ROOT, "experts")]) in (0, None)
        with np.load(ref, allow_pickle=False) as a, np.load(data / f"hopper-{setting}-300.npz", allow_pickle=False) as b:
            arrays = [k for k in a.files if k != "metadata"]
            assert sorted(arrays) == sorted(k for k in b.files if k != "metadata")
            for k in arrays:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{setting} {k}")
            # the file names the policy its expert rows came from, through the file it read them from
            inner = json.loads(str(b["metadata"]))["sources"][0]
            assert inner["spec"] == f"npz:{er0}" and inner["sources"][0]["spec"] == "policy:experts/hopper_expert.pt"
    # so the report finds the expert's held-out score for a run on such a file, without the dataset files
    _, runs, _ = RR.load_folders([str(out)])
    on_er3 = [r for r in runs if r.setting == "ER3"]
    assert "held-out evaluation" in RR.expert_reference("hopper", on_er3, read_datasets=False)["label"]


def test_an_unreachable_ray_address_is_one_line_and_writes_nothing(tmp_path):
    _need_ray()
    data = write_dataset(tmp_path / "tiny.npz", n=50)
    res = run_cli("reproduce.py", "--ray", "127.0.0.1:1", "--dataset-file", f"hopper:ER5={data}", "--variants", "BC",
                  "--out", str(tmp_path / "study"))
    assert res.returncode == 2 and res.stderr.startswith("error: cannot reach a Ray cluster at 127.0.0.1:1")
    assert len(res.stderr.splitlines()) == 1 and not (tmp_path / "study").exists()


def test_held_levels_plateau_and_fall_by_hand():
    """The fall rule of the past-150k section: a plateau is the lowest of 3 consecutive evaluations; a fall is a later stretch of 3,
    all more than 30 points below an earlier plateau (not overlapping it)."""
    steps = [10_000 * (i + 1) for i in range(9)]
    #        10k 20k 30k 40k 50k 60k 70k 80k 90k
    values = [50, 90, 95, 92, 99, 60, 55, 58, 97]
    plateau, worst, drop = RR.held_levels(steps, values)
    assert plateau == (92, 30_000)  # windows' minima: 50, 90, 92, 60, 55, 55, 55 -> 92, the window from 30k
    assert worst == (60, 60_000)  # windows' maxima: 95, 95, 99, 99, 99, 60, 97 -> 60 at 60k
    assert drop == (32, 30_000, 60_000)  # plateau 92 (30k-50k) minus max(60, 55, 58)
    # a single bad evaluation, or two, is no stretch: the drop counts the highest of the 3
    assert RR.held_levels(steps, [90, 92, 95, 10, 15, 91, 93, 90, 94])[2][0] == 90 - 91
    # the stretch must not overlap its plateau window, and needs 3 + 3 evaluations at least
    assert RR.held_levels(steps[:5], [90, 90, 90, 10, 10])[2] is None
    assert RR.held_levels(steps[:2], [1, 2]) == (None, None, None)


def test_report_past_150k_section(tmp_path):
    study = tmp_path / "long"
    # 20 evaluations every 10k: a plateau near 90, then from 170k three evaluations below 55 (a fall of > 30)
    write_run(study, "td3bc_pp__walker2d-ER7__s0", [60, 80, 90, 91, 92, 93, 91, 92, 90, 92,
                                                    91, 90, 92, 91, 90, 92, 50, 55, 40, 85], step=10_000)
    write_run(study, "td3bc_pp__walker2d-ER7__s1", [90] * 15, step=10_000)  # stops at 150k: not in the section
    write_run(study, "td3bc_pp__walker2d-ER7__s2", [85, 88, 90, 91, 90, 89, 90, 91, 90, 92,
                                                    91, 90, 92, 91, 90, 92, 89, 90], step=10_000)
    md, _, _ = RR.build_report(str(study), plots=False)
    part = md.split("## Past 150k updates", 1)[1].split("\n## ", 1)[0].split("### At the fall", 1)[0]
    assert RR.FALL_RULE in " ".join(part.split())
    rows = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")[1:]]
            for ln in part.splitlines() if ln.startswith("| TD3BC++")}
    assert set(rows) == {"TD3BC++ walker2d ER7 s0", "TD3BC++ walker2d ER7 s2"}
    # s0: last 5 (92, 50, 55, 40, 85) -> 64.4 +- sqrt(2077.2 / 5) = 20.4; plateau 91 = min(91, 92, 93), first
    # held from 40k; after 150k the windows start at 160k: maxima of (92, 50, 55), (50, 55, 40), (55, 40, 85)
    # -> worst 55 at 170k; the largest drop: 91 - 55 = 36, from the 40k plateau to the 170k stretch
    assert rows["TD3BC++ walker2d ER7 s0"] == ["200k", "64.4 ± 20.4", "91.0 @ 40k", "55.0 @ 170k",
                                               "—", "36.0 (40k → 170k)", "**fall**"]  # no episodes written: —
    assert rows["TD3BC++ walker2d ER7 s2"][-1] == "no fall" and rows["TD3BC++ walker2d ER7 s2"][0] == "180k"


def write_long_run(folder, name, rows, total=500_000):
    """A trainer run folder with config.json (planned updates) and the columns AT_FALL reads; rows:
    (step, score, td_loss, q_expert, q_nonexpert, grad_nonexpert, div_expert, div_nonexpert, cr, episodes)."""
    run = folder / name
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"algo": "TD3BC++", "seed": int(name[-1]), "total_updates": total,
                                                 "dataset_metadata": {"task": "walker2d", "ratio": 0.7, "ref_min_score": 400.0,
                                                                      "ref_max_score": 4400.0}}))
    head = ["step", "eval/normalized_score", "losses/critic", "diag/q_expert_mean", "diag/q_nonexpert_mean",
            "diag/grad_norm_policy_nonexpert", "diag/divergence_p75_expert", "diag/divergence_p75_nonexpert",
            "cr/weight_mean", "eval/episode_returns"]
    with open(run / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(head)
        for row in rows:
            w.writerow([*row[:-1], " ".join(f"{e:.1f}" for e in row[-1])])
    return run


def test_report_past_150k_diagnostics_at_the_fall_and_long_folders(tmp_path):
    """Runs in --long appear only in the past-150k section (not pooled in Table 1), runs started for
    more than 150k appear with "reached of planned", and a run that falls gets the critic, actor and episode
    numbers of its plateau window and its fall stretch, each the mean over the window's 3 evaluations."""
    study = tmp_path / "study"
    write_run(study, "td3bc_pp__walker2d-ER7__s0", [80, 90, 91], step=50_000)
    long = tmp_path / "long"
    scores = [60, 90, 92, 94, 91, 90, 93, 50, 40, 45, 88]  # 10k ... 110k: plateau 91 from 30k, fall from 80k
    rows = [(10_000 * (i + 1), v, 10.0 * (i + 1), 300.0 + i, 100.0 - i, 5.0 + i, 0.1, 1.0 + i, 0.5,
             (v * 40 - 100, v * 40 + 100)) for i, v in enumerate(scores)]
    write_long_run(long, "s0", rows)
    # s1's episodes: normalised (return - 400) / 40 (reference scores 400 and 4400); at 160k, the only evaluation
    # after 150k, 80, 49.975 and 50.025: one episode below 50
    write_long_run(long, "s1", [(10_000 * (i + 1), 90.0, 1, 1, 1, 1, 1, 1, 1,
                                 (3600.0,) if i < 15 else (3600.0, 2399.0, 2401.0)) for i in range(16)])
    md, pngs, _ = RR.build_report(str(study), plots=False, long_folders=[str(long)])
    # Table 1 holds the study's run only: its score is the last of its 3 evaluations (default K = 1), 91.0
    assert table1_cells(md)[("walker2d", "ER7")]["TD3BC++"].startswith("91.0 ± 0.0 (1) ")
    part = md.split("## Past 150k updates", 1)[1].split("\n## ", 1)[0]
    table = {ln.split("|")[1].strip(): [c.strip() for c in ln.strip().strip("|").split("|")[1:]]
             for ln in part.split("### At the fall", 1)[0].splitlines() if ln.startswith("| TD3BC++")}
    # both long runs (s0 never passed 150k but is planned for 500k); the study's 150k-length run is not there
    # last 5: 93, 50, 40, 45, 88 -> 63.2 ± sqrt(2546.8 / 5) = 22.6
    assert table["TD3BC++ walker2d ER7 s0"][:2] == ["110k of 500k", "63.2 ± 22.6"]
    assert table["TD3BC++ walker2d ER7 s0"][-2:] == ["41.0 (30k → 80k)", "**fall**"]  # 91 - max(50, 40, 45)
    assert table["TD3BC++ walker2d ER7 s1"][0] == "160k of 500k" and table["TD3BC++ walker2d ER7 s1"][-1] == "no fall so far"
    # episodes below 50 after 150k: s1 1 of its 3 at 160k (the 30 episodes of 10k ... 150k do not count); s0 none there
    assert table["TD3BC++ walker2d ER7 s1"][4] == "1 of 3 (33.3 %)" and table["TD3BC++ walker2d ER7 s0"][4] == "—"
    assert len(table) == 2
    at = {ln.split("|")[2].strip(): [c.strip() for c in ln.strip().strip("|").split("|")[2:]]
          for ln in part.split("### At the fall", 1)[1].splitlines() if ln.startswith("| TD3BC++")}
    # plateau window 30k-50k = evaluations i = 2, 3, 4 (scores 92, 94, 91; episodes score·40 ± 100); fall
    # stretch 80k-100k = i = 7, 8, 9; TD loss 10(i+1), Q 300+i and 100-i, grad 5+i, divergence 0.1 and 1+i
    assert at["plateau 30k–50k"] == ["92.3", "3,540 – 3,860 (6)", "40.0", "303", "97", "8.0", "0.100", "4.00", "0.50"]
    assert at["fall 80k–100k"] == ["45.0", "1,500 – 2,100 (6)", "90.0", "308", "92", "13.0", "0.100", "9.00", "0.50"]
    assert len(at) == 2  # only the fallen run
    # the same run once in the folders (beyond 150k) and once in --long is an error
    with pytest.raises(RR.R.UsageError, match="both in the folders and in --long"):
        RR.build_report(str(long), plots=False, long_folders=[str(long)])


def test_fork_py_compare_by_hand(tmp_path, capsys):
    """investigations/fork.py compare: over the evaluations after the fork's update up to the last one all of them
    have, the mean score, evaluations below 60, episodes below 50 normalised with the dataset's reference scores
    (400, 4400: return 400 + 40 x scores x) and the largest drop of the whole curve by FALL_RULE."""
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import fork as FK

    def rows(scores, episodes):
        return [(10_000 * (i + 1), v, 0, 0, 0, 0, 0, 0, 0, [400 + 40 * x for x in e])
                for i, (v, e) in enumerate(zip(scores, episodes))]
    head, head_eps = [90, 91, 92, 93], [[90, 90]] * 4  # the run's own evaluations up to the fork at 40k
    run = write_long_run(tmp_path, "run_s0", rows(head + [40, 45, 50, 55],
                                                  head_eps + [[30, 50], [40, 60], [45, 90], [50, 50]]))
    a = write_long_run(tmp_path, "fork_a_s0", rows(head + [88, 90, 89, 91],
                                                   head_eps + [[85, 95], [20, 99], [88, 90], [90, 90]]))
    b = write_long_run(tmp_path, "fork_b_s0", rows(head + [70, 20, 30], head_eps + [[70, 70], [10, 30], [20, 40]]))
    for f, changed in ((a, {"gp_k": [1.0, 3.0]}), (b, {"alpha": [2.5, 0.5]})):
        (f / "fork.json").write_text(json.dumps({"format": "fork-v1", "update": 40_000, "changed": changed}))
    md = str(tmp_path / "forks.md")
    assert FK.main(["compare", str(run), str(a), str(b), "--md", md]) == 0
    table = open(md).read()
    assert "Forked at update 40,000; evaluations after it up to 70,000" in table  # fork b ends at 70k
    # the run at 50k-70k: 40, 45, 50; episodes 30 50 | 40 60 | 45 90 -> 3 below 50; the curve's windows of 3
    # from 10k: the 20k plateau min(91, 92, 93) = 91 against the 50k stretch max(40, 45, 50) = 50: a drop of 41
    assert f"| `{run}` | — | 3 | 45.0 | 3 | 3 of 6 | 41.0 (20k → 50k), **fall** |" in table
    # fork a: 88, 90, 89; one episode (20) below 50; 91 - max(88, 90, 89) = 1
    assert f"| `{a}` | gp_k 1.0 → 3.0 | 3 | 89.0 | 0 | 1 of 6 | 1.0 (20k → 50k) |" in table
    # fork b: 70, 20, 30 (two below 60); episodes 70 70 | 10 30 | 20 40 -> 4 below 50; 91 - 70 = 21, no fall
    assert f"| `{b}` | alpha 2.5 → 0.5 | 3 | 40.0 | 2 | 4 of 6 | 21.0 (20k → 50k) |" in table
    assert table in capsys.readouterr().out
    got = subprocess.run([sys.executable, os.path.join(ROOT, "investigations", "fork.py"), "compare", str(run), str(run)],
                         capture_output=True, text=True)  # a folder that is no fork: one line, exit 2
    assert got.returncode == 2 and got.stderr.strip().count("\n") == 0 and "no readable fork.json" in got.stderr


def test_report_past_150k_figure(tmp_path, monkeypatch):
    """The past-150k figure: per (task, setting) one panel with the seed mean over the seeds evaluated at each update
    (a seed that stopped earlier leaves the mean), the min–max band, each seed thin and labelled at its last
    evaluation, the 150k line, and the x axis to 500k. The drawn data is read back from the figure."""
    pytest.importorskip("matplotlib")
    import matplotlib.figure
    drawn, save = [], matplotlib.figure.Figure.savefig
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), save(fig, *a, **k)))
    long = tmp_path / "long"
    s0 = [90.0 - i for i in range(20)]  # 10k ... 200k
    s1 = [80.0 + (i % 2) for i in range(16)]  # 10k ... 160k
    write_long_run(long, "s0", [(10_000 * (i + 1), v, 1, 1, 1, 1, 1, 1, 1, (3600.0,)) for i, v in enumerate(s0)])
    write_long_run(long, "s1", [(10_000 * (i + 1), v, 1, 1, 1, 1, 1, 1, 1, (3600.0,)) for i, v in enumerate(s1)])
    out = tmp_path / "out"
    md, pngs, _ = RR.build_report(str(long), md_path=str(out / "r.md"), plot_dir=str(out / "plots"))
    fig = str(out / "plots" / "curves_past_150k.png")
    assert fig in pngs and os.path.getsize(fig) > 0
    assert "(plots/curves_past_150k.png)" in md.split("## Past 150k updates", 1)[1].split("\n## ", 1)[0]
    (ax,) = [ax for f in drawn if any("past 150k" in a.get_title() for a in f.axes) for ax in f.axes]
    assert ax.get_title() == "walker2d ER7: past 150k updates"
    steps = [10_000 * (i + 1) for i in range(20)]
    both = [(a + b) / 2 for a, b in zip(s0, s1)] + s0[16:]  # s1 stops at 160k: the mean is s0 alone after it
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    (mean,) = [ln for label, ln in lines.items() if label.endswith(": mean")]
    assert list(mean.get_xdata()) == steps and list(mean.get_ydata()) == pytest.approx(both)
    thin = sorted((list(ln.get_xdata()), list(ln.get_ydata())) for ln in ax.get_lines() if ln.get_linewidth() == 0.7)
    assert thin == sorted([(steps, s0), (steps[:16], s1)])
    band = {tuple(v) for c in ax.collections for p in c.get_paths() for v in p.vertices}
    lo = [min(a, b) for a, b in zip(s0, s1)] + s0[16:]
    hi = [max(a, b) for a, b in zip(s0, s1)] + s0[16:]
    assert all((x, y) in band for x, y in zip(steps, lo)) and all((x, y) in band for x, y in zip(steps, hi))
    assert any(list(ln.get_xdata()) == [150_000, 150_000] for ln in ax.get_lines())  # the study's length
    assert ax.get_xlim()[1] == pytest.approx(500_000 * 1.03)
    assert sorted((t.get_text(), t.xy) for t in ax.texts) == [("s0", (200_000, s0[-1])), ("s1", (160_000, s1[-1]))]
