"""Run folders of both trainers, and make_contaminated.py's action box, as a user meets them: a damaged
checkpoint.pt on --resume, a damaged config.json or progress.csv (records, written again from the
checkpoint), a runs directory that cannot be written, a folder whose path needs quoting, and a folder
that a live process is writing. Each ends in one line (`error: ...`, exit code 2) with nothing in the
folder changed, in a run that goes on as if nothing happened, or in a command that works when pasted.
Wrong edits these tests catch: tests/mutations.py."""
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(__file__))
import bear_pp as B  # noqa: E402
import make_contaminated as MC  # noqa: E402
import td3bc_pp as T  # noqa: E402
from helpers import HANG_GUARD_S, write_dataset  # noqa: E402

TRAINERS = pytest.mark.parametrize("module", [T, B], ids=["td3bc_pp", "bear_pp"])
FAST = ["--batch-size", "32", "--gp-repeats", "2", "--eval-episodes", "1", "--diag-size", "10", "--eval-every", "10"]
OWN = {T: [], B: ["--eval-samples", "2", "--warmup-steps", "5"]}


def script(module):
    return os.path.join(ROOT, module.__name__ + ".py")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return str(write_dataset(tmp_path_factory.mktemp("data") / "d.npz", n=300))


def new_run(module, data, runs, name, *flags):
    argv = ["--dataset", data, "--runs-dir", str(runs), "--run-name", name, *FAST, *OWN[module], *flags]
    assert module.main(argv) == 0
    return os.path.join(str(runs), name)


@pytest.fixture(scope="module")
def finished(data, tmp_path_factory):
    """Per trainer: a run of 20 updates (rows at 10 and 20) and one of 10 (checkpoint at 10)."""
    runs = tmp_path_factory.mktemp("runs")
    return {m: {n: new_run(m, data, runs, f"{m.__name__}-{n}", "--total-updates", str(n), "--save-every", "10")
                for n in (10, 20)} for m in (T, B)}


def copy_run(folder, tmp_path, name="copy"):
    dst = str(tmp_path / name)
    shutil.copytree(folder, dst)
    return dst


def snapshot(folder):
    """Every file's bytes but the lock's (which holds the pid of the process that last opened the folder)."""
    out = {}
    for name in sorted(os.listdir(folder)):
        if name != T.LOCK_FILE:
            with open(os.path.join(folder, name), "rb") as f:
                out[name] = f.read()
    return out


def refused(module, argv, match):
    with pytest.raises(module.UsageError, match=match) as e:
        module.main(argv)
    return str(e.value)


def cli(module, *argv, cwd=None):
    p = subprocess.run([sys.executable, script(module), *argv], capture_output=True, text=True, cwd=cwd, timeout=HANG_GUARD_S)
    return p.returncode, p.stdout, p.stderr


def one_line_exit_2(rc, err, words):
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    assert words in lines[0], lines[0]


# ---------------------------------------------------------------- damaged parts on --resume
CONFIG_DAMAGE = {
    "cut short": lambda text, cfg: text[: len(text) // 2],
    "not UTF-8": lambda text, cfg: "\udcff" + text,
    "a JSON list": lambda text, cfg: "[1, 2]",
    "batch_size edited": lambda text, cfg: json.dumps(dict(cfg, batch_size=25.5)),
}


@TRAINERS
def test_resume_takes_its_flags_from_the_checkpoint_and_writes_config_json_again(module, finished, tmp_path):
    """Pins --resume reading the run's flags from checkpoint.pt: config.json is the run's record, not its input.

    A damaged or edited config.json neither stops --resume nor changes the run: the resumed run is the
    run made in one go, and config.json is written again from the checkpoint (with the new length)."""
    with open(os.path.join(finished[module][20], "progress.csv"), newline="") as f:
        one_go = f.read()
    for name, damage in CONFIG_DAMAGE.items():
        d = copy_run(finished[module][10], tmp_path, name.replace(" ", "_"))
        path = os.path.join(d, "config.json")
        with open(path) as f:
            text = f.read()
        with open(path, "w", errors="surrogateescape") as f:
            f.write(damage(text, json.loads(text)))
        assert module.main(["--resume", d, "--total-updates", "20"]) == 0, name
        with open(os.path.join(d, "progress.csv"), newline="") as f:
            assert f.read() == one_go, name
        with open(path) as f:
            assert json.load(f) == dict(json.loads(text), total_updates=20, resume=d), name


def torch_file(path, obj):
    torch.save(obj, path)
    with open(path, "rb") as f:
        return f.read()


@TRAINERS
def test_damaged_checkpoint_is_refused_and_nothing_changes(module, finished, tmp_path):
    """Pins --resume refusing a damaged or too-long checkpoint.pt in one line, config.json untouched.

    A checkpoint.pt that is no checkpoint, lacks keys or holds broken logs, or one past the
    --total-updates asked for, is refused in one line; config.json keeps its length."""
    d = copy_run(finished[module][10], tmp_path)
    path = os.path.join(d, "checkpoint.pt")
    good = torch.load(path, weights_only=True)
    damages = {"garbage": b"not a checkpoint",
               "no logs": torch_file(path, {k: v for k, v in good.items() if k != "rows"}),
               "no RNG state": torch_file(path, {k: v for k, v in good.items() if k != "rng_cpu"}),
               "logs not rows": torch_file(path, dict(good, rows="[{")),
               "step not a number": torch_file(path, dict(good, step="ten"))}
    for name, content in damages.items():
        with open(path, "wb") as f:
            f.write(content)
        before = snapshot(d)
        refused(module, ["--resume", d, "--total-updates", "20"], "cannot load")
        assert snapshot(d) == before, name
    torch.save(good, path)
    before = snapshot(d)
    refused(module, ["--resume", d, "--total-updates", "5"], "at update 10, past --total-updates 5")
    assert snapshot(d) == before


@TRAINERS
def test_progress_csv_is_written_again_from_the_checkpoint(module, finished, tmp_path):
    """Pins --resume rebuilding progress.csv from the checkpoint's rows: whatever the file holds, the run's log is kept.

    progress.csv on --resume, damaged, edited, another run's or holding rows past the checkpoint (evaluations
    made after it, made again), is written again from the checkpoint: the resumed run's file is the run's own."""
    path = os.path.join(finished[module][10], "progress.csv")
    with open(path, newline="") as f:
        mine = f.read()
    with open(os.path.join(finished[module][20], "progress.csv"), newline="") as f:
        longer = f.read()
    header, row10 = mine.splitlines(keepends=True)
    row20 = longer.splitlines(keepends=True)[2]
    damages = {"garbage": "damaged", "a value edited": header + row10.replace(",", ",9", 1),
               "another run's": longer.replace(row10, row20), "a row past the checkpoint": mine + row20}
    for name, text in damages.items():
        d = copy_run(finished[module][10], tmp_path, name.replace(" ", "_").replace("'", ""))
        with open(os.path.join(d, "progress.csv"), "w", newline="") as f:
            f.write(text)
        assert module.main(["--resume", d]) == 0  # nothing left to train: the checkpoint's rows alone
        with open(os.path.join(d, "progress.csv"), newline="") as f:
            assert f.read() == mine, name
        assert module.main(["--resume", d, "--total-updates", "20"]) == 0
        with open(os.path.join(d, "progress.csv"), newline="") as f:
            assert f.read() == longer, name  # the same rows as the run made in one go


# ---------------------------------------------------------------- a runs directory that cannot be written
@TRAINERS
def test_unwritable_runs_dir_is_one_line(module, data, tmp_path, monkeypatch):
    """Pins one line and exit 2 for a runs dir or run folder that cannot be written, not an OSError.

    A --runs-dir that cannot hold a folder (under a file; or permission denied) and a run folder
    that cannot be written on --resume end in one line, exit code 2, not an OSError traceback."""
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    rc, _, err = cli(module, "--dataset", data, "--runs-dir", str(blocker / "runs"), *FAST)
    one_line_exit_2(rc, err, "cannot write the run folder")
    makedirs = os.makedirs

    def denied(path, *args, **kwargs):
        if "denied" in str(path):
            raise PermissionError(13, "Permission denied", str(path))
        return makedirs(path, *args, **kwargs)
    monkeypatch.setattr(os, "makedirs", denied)
    refused(module, ["--dataset", data, "--runs-dir", str(tmp_path / "denied"), *FAST], "Permission denied")
    monkeypatch.undo()
    d = new_run(module, data, tmp_path / "runs", "r", "--total-updates", "10", "--save-every", "10")

    def read_only(path, *args, **kwargs):
        if str(path).endswith(T.LOCK_FILE):
            raise PermissionError(13, "Permission denied", str(path))
        return open(path, *args, **kwargs)
    monkeypatch.setattr(module, "open", read_only, raising=False)
    before = snapshot(d)
    refused(module, ["--resume", d, "--total-updates", "20"], "cannot write the run folder")
    assert snapshot(d) == before


# ---------------------------------------------------------------- commands to paste
def pasted(command, cwd):
    """Run `command` as a user pasting it into bash would, with `python` this interpreter.

    `python` is a script that execs this interpreter by its own path: a symlink to a virtual
    environment's interpreter would run as the base Python, without the environment's packages."""
    bin_dir = os.path.join(cwd, "bin")
    os.makedirs(bin_dir, exist_ok=True)
    wrapper = os.path.join(bin_dir, "python")
    if not os.path.exists(wrapper):
        with open(wrapper, "w") as f:
            f.write(f'#!/bin/sh\nexec {shlex.quote(sys.executable)} "$@"\n')
        os.chmod(wrapper, 0o755)
    env = dict(os.environ, PATH=bin_dir + os.pathsep + os.environ["PATH"])
    return subprocess.run(["bash", "-c", command], cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG_GUARD_S)


@TRAINERS
def test_printed_commands_survive_a_path_with_a_space_and_a_quote(module, data, tmp_path, monkeypatch, capsys):
    """Pins shell-quoted commands to paste: a run folder with a space or a quote resumes when pasted.

    The commands the trainers print for the user to paste are shell-quoted: Ctrl-C's 'continue
    with: python ... --resume RUN' resumes the very run when pasted into a shell, and the message
    for an existing run folder names the same command."""
    runs = tmp_path / "my runs"
    update = module.update

    def interrupted(it, *args):
        if it == 5:
            signal.raise_signal(signal.SIGINT)  # what Ctrl-C sends: the update ends, a checkpoint is saved
        return update(it, *args)
    monkeypatch.setattr(module, "update", interrupted)
    argv = ["--dataset", data, "--runs-dir", str(runs), "--run-name", "Ann's run", *FAST, *OWN[module],
            "--total-updates", "10"]
    assert module.main(argv) == 130
    monkeypatch.undo()
    d = str(runs / "Ann's run")
    command = capsys.readouterr().out.split("continue with: ")[1].strip()
    assert shlex.split(command) == ["python", f"{module.__name__}.py", "--resume", d]
    p = pasted(command, str(tmp_path))
    assert p.returncode == 0 and f"resumed {d} at update 5" in p.stdout, p.stderr
    message = refused(module, argv, "exists")
    assert message.split("continue it with: ")[1].split(", or pick")[0] == command


def test_make_contaminated_commands_survive_a_path_with_a_space(tmp_path, capsys):
    """Pins make_contaminated.py's commands to paste shell-quoted: a path with a space stays one argument.

    make_contaminated.py's advice for a missing bundled policy names two commands to paste; each
    is shell-quoted, so a folder with a space stays one argument."""
    experts = tmp_path / "my experts"
    assert MC.main(["--paper", "hopper", "ER3", "--local", "--experts-dir", str(experts),
                    "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err
    commands = err.split("`")[1::2]
    assert len(commands) == 2
    assert shlex.split(commands[0]) == ["python", "experts/train_expert.py", "--env-id", "Hopper-v5", "--seed", "1"]
    assert shlex.split(commands[1])[-2:] == ["--out", str(experts / "hopper_expert.pt")]


# ---------------------------------------------------------------- a run folder a live process writes
@TRAINERS
def test_a_folder_a_live_process_writes_is_left_alone(module, data, tmp_path):
    """Pins the run lock: no restart, --overwrite or --resume touches a folder a live process writes.

    While a run is going, a second start of the same --run-name, with or without --overwrite, and
    --resume of its folder are refused, saying which process holds it and advising neither flag; the
    run goes on untouched. Its lock (run.lock, with its pid) frees itself when the process dies."""
    runs, d = tmp_path / "runs", str(tmp_path / "runs" / "live")
    base = ["--dataset", data, "--runs-dir", str(runs), "--run-name", "live", *FAST, *OWN[module]]
    proc = subprocess.Popen([sys.executable, script(module), *base, "--total-updates", "1000000", "--eval-every", "5"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        for line in proc.stdout:  # its first evaluation: the folder is being written (a condition, no clock)
            if line.startswith("update"):
                break
        with open(os.path.join(d, "config.json"), "rb") as f:
            config = f.read()
        with open(os.path.join(d, T.LOCK_FILE)) as f:
            assert f.read().strip() == str(proc.pid)
        for argv in (base, base + ["--overwrite"], ["--resume", d]):
            message = refused(module, argv, f"being written by process {proc.pid}, which is still running")
            assert "--overwrite" not in message and "--resume" not in message
        assert proc.poll() is None and os.path.isfile(os.path.join(d, "progress.csv"))
        with open(os.path.join(d, "config.json"), "rb") as f:
            assert f.read() == config
    finally:
        proc.kill()  # as a crash would: no handler runs
        proc.communicate()
    refused(module, base, "no checkpoint to resume: start it again in place with --overwrite")
    assert module.main(base + ["--overwrite", "--total-updates", "5", "--eval-every", "5"]) == 0


# ---------------------------------------------------------------- actions outside the action box
def with_actions(path, src, actions):
    z = dict(np.load(src, allow_pickle=False))
    np.savez(path, **dict(z, actions=actions.astype(np.float32)))
    return str(path)


def test_actions_far_outside_the_box_are_refused_like_the_trainers_refuse_them(data, tmp_path, capsys):
    """Pins make_contaminated.py's action box: within 1e-4 clipped and counted, beyond refused as the trainers do.

    make_contaminated.py clips actions at most 1e-4 (the trainers' tolerance) outside the env's
    box and reports how many entries it clipped; further out it refuses the data in one line, as the
    trainers do, unless --clip-actions, which clips them all and counts them."""
    actions = np.load(data, allow_pickle=False)["actions"].copy()
    near, far = actions.copy(), actions.copy()
    near[:3, 0] = [1 + 0.5e-4, -1 - 0.5e-4, 1 + 0.5e-4]
    far[:3, 0], far[3, 1] = near[:3, 0], 1 + 2e-4
    near_src, far_src = with_actions(tmp_path / "near.npz", data, near), with_actions(tmp_path / "far.npz", data, far)
    out = tmp_path / "out"
    out.mkdir()

    def build(src, name, *flags):
        rc = MC.main(["--expert", f"npz:{src}", "--ratio", "0", "--out", str(out / name), *flags])
        return rc, capsys.readouterr().err
    rc, err = build(near_src, "near.npz")
    assert rc == 0 and "clipped 3 action entries" in err
    with np.load(out / "near.npz", allow_pickle=False) as z:
        assert json.loads(str(z["metadata"]))["clipped_actions"] == 3 and np.abs(z["actions"]).max() <= 1
    rc, err = build(far_src, "far.npz")
    one_line_exit_2(rc, err, "1 action entries lie up to 0.0002 outside the action box [-1, 1] of Hopper-v5")
    assert "--clip-actions" in err and sorted(os.listdir(out)) == ["near.npz"]
    rc, err = build(far_src, "far.npz", "--clip-actions")
    assert rc == 0 and "clipped 4 action entries" in err
    with np.load(out / "far.npz", allow_pickle=False) as z:
        assert json.loads(str(z["metadata"]))["clipped_actions"] == 4 and np.abs(z["actions"]).max() <= 1
    for module in (T, B):  # the trainers draw the line at the same place
        runs = str(tmp_path / "runs")
        for src, name in ((near_src, "near"), (far_src, "far")):
            args = module.parse_args(["--dataset", src, "--runs-dir", runs, "--run-name", f"{name}-{module.__name__}"])
            if src == near_src:
                module.open_run(args, module.__name__)
            else:
                with pytest.raises(module.UsageError, match="outside the action bound"):
                    module.open_run(args, module.__name__)
