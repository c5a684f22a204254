"""The bundled behaviour policies (experts/*.pt) and the local datasets rolled out from them."""
import csv
import glob
import hashlib
import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "experts"))
import make_contaminated as M  # noqa: E402
from evaluate_policy import episode_returns, load  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from helpers import HANG_GUARD_S  # noqa: E402

POLICIES = sorted(glob.glob(os.path.join(ROOT, "experts", "*_*.pt")))


def test_policies_are_bundled():
    names = {os.path.basename(p) for p in POLICIES}
    assert any(n.endswith("_expert.pt") for n in names) and any(n.endswith("_medium.pt") for n in names)


@pytest.mark.parametrize("path", POLICIES, ids=os.path.basename)
def test_policy_loads_weights_only_and_runs_an_episode(path):
    pol = torch.load(path, weights_only=True)
    assert pol["format"] == "policy-v1" and pol["output"] == "tanh"
    task, role = os.path.basename(path)[:-3].split("_")
    assert M.TASKS[task].env_id == pol["env_id"] and pol["role"] == role
    pol, net = load(path)
    ret = episode_returns(pol, net, episodes=5, noise=0.0, seed=10_000)
    assert np.isfinite(ret).all()
    # The committed held-out figure (experts/README.md: 50 episodes from env seeds 20000+, same rollout code)
    # is the reference: the mean of 5 other episodes lies within 4 standard errors of it (+10 %). Not one
    # episode against the tighter pick figure: another CPU rounds differently, and a single episode of the
    # hopper expert can fall (1,222 from seed 10000 on an AMD EPYC, 3,000+ on the Intel Xeon that made it).
    h = pol["eval_heldout"]
    assert h["episodes"] == 50 and h["seeds"] == [20_000, 20_049]
    assert abs(np.mean(ret) - h["return_mean"]) < 4 * h["return_std"] / np.sqrt(5) + 0.1 * abs(h["return_mean"]), ret


def test_experts_scripts_import_one_way_without_path_edits():
    """evaluate_policy.py owns the policy file's network and rollout; train_expert.py imports them from it, never
    the other way round, and neither edits sys.path (each runs as `python experts/<script>.py`, whose folder
    Python puts first on the path)."""
    import ast

    def imported(name):
        with open(os.path.join(ROOT, "experts", name)) as f:
            src = f.read()
        tree = ast.parse(src)
        mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        return mods, src

    ev, ev_src = imported("evaluate_policy.py")
    tr, tr_src = imported("train_expert.py")
    assert "train_expert" not in ev and "evaluate_policy" in tr
    assert "sys.path" not in ev_src and "sys.path" not in tr_src


def test_local_dataset_from_bundled_expert(tmp_path):
    experts = [p for p in POLICIES if p.endswith("_expert.pt")]
    task = os.path.basename(experts[0]).split("_")[0]
    out = tmp_path / "er3.npz"
    assert M.main(["--paper", task, "ER3", "--local", "--size", "3000", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"]))
        assert meta["counts"] == {"total": 3000, "expert": 2100, "non_expert": 900}
        assert z["is_expert"][:2100].all() and not z["is_expert"][2100:].any()
        assert z["timeouts"][2099] or z["terminals"][2099]  # the cut where the sources meet
        expert_r, random_r = z["rewards"][:2100].mean(), z["rewards"][2100:].mean()
    # a clearly higher average reward in the expert part than in the random part
    assert expert_r > random_r + 1.0, (expert_r, random_r)


def test_rollout_noise_from_the_policy_file(tmp_path, capsys):
    # The bundled Hopper policies carry rollout_noise 0.05 (experts/README.md: at 0.1 they lose ~25 %
    # of their return); make_contaminated.py uses it unless --policy-noise says otherwise.
    path = os.path.join(ROOT, "experts", "hopper_expert.pt")
    assert torch.load(path, weights_only=True)["rollout_noise"] == 0.05
    out = tmp_path / "h.npz"
    assert M.main(["--paper", "hopper", "ER3", "--local", "--size", "600", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert json.loads(str(z["metadata"]))["sources"][0]["policy_noise"] == 0.05
    assert M.main(["--paper", "hopper", "ER3", "--local", "--size", "600", "--policy-noise", "0.1",
                   "--out", str(out), "--force"]) == 0
    with np.load(out, allow_pickle=False) as z:
        assert json.loads(str(z["metadata"]))["sources"][0]["policy_noise"] == 0.1
    assert M.main(["--paper", "hopper", "ER3", "--local", "--policy-noise", "-0.1", "--out", str(tmp_path / "x.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: --policy-noise must be >= 0") and not (tmp_path / "x.npz").exists()
    # A policy file whose own rollout_noise is not a std is refused unless --policy-noise overrides it.
    bad = torch.load(path, weights_only=True)
    bad["rollout_noise"] = -0.5
    torch.save(bad, tmp_path / "bad.pt")
    spec = ["--expert", f"policy:{tmp_path / 'bad.pt'}", "--non-expert", "random:Hopper-v5", "--size", "300",
            "--setting", "ER5"]
    assert M.main([*spec, "--out", str(tmp_path / "y.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "carries rollout_noise -0.5" in err[-1] and not (tmp_path / "y.npz").exists()
    assert M.main([*spec, "--policy-noise", "0.05", "--out", str(tmp_path / "y.npz")]) == 0


def test_train_expert_resume_rewrites_rows_after_the_checkpoint(tmp_path):
    import train_expert as T
    run = tmp_path / "run"
    tiny = ["--env-id", "Hopper-v5", "--seed", "0", "--start-steps", "100", "--batch-size", "32",
            "--eval-every", "100", "--eval-episodes", "1", "--snapshot-every", "100", "--save-every", "200"]
    T.main([*tiny, "--total-steps", "200", "--run-dir", str(run)])  # checkpoint at 200
    with open(run / "progress.csv", "a") as f:  # as if interrupted after one more evaluation
        f.write("300,-1.00,0.00,-1.00,1.0\n")
    rows = lambda: list(csv.DictReader(open(run / "progress.csv")))  # noqa: E731
    assert [int(r["step"]) for r in rows()] == [100, 200, 300]
    T.main([*tiny, "--total-steps", "400", "--resume", str(run)])
    assert [int(r["step"]) for r in rows()] == [100, 200, 300, 400]  # 300 once, from the resumed run
    assert rows()[2]["return_mean"] != "-1.00"


TINY = ["--env-id", "Hopper-v5", "--seed", "0", "--start-steps", "100", "--batch-size", "32",
        "--eval-every", "50", "--eval-episodes", "1", "--snapshot-every", "50", "--save-every", "1000"]


def overlap(a, b):
    return a[0] <= b[1] and b[0] <= a[1]


def test_picking_and_heldout_seeds_are_disjoint():
    import train_expert as T
    for seed in (-20_000, -3, 0, 1, 2, 9_999, 10_000, 10_001):
        for pick_eps in (1, 10, 10_000, 25_000):
            for held_eps in (1, 50, 20_000):
                pick, held = T.eval_seeds(seed, pick_eps, held_eps)
                assert pick[1] - pick[0] + 1 == pick_eps and held[1] - held[0] + 1 == held_eps
                assert not overlap(pick, held), (seed, pick_eps, held_eps, pick, held)
    # the training loop's evaluations, which the picks choose from, run from env seed 10,000 + seed
    assert T.eval_seeds(1, 10, 50) == ([10_001, 10_010], [20_000, 20_049])


def test_bundled_policies_carry_a_heldout_score():
    for path in POLICIES:
        pol = torch.load(path, weights_only=True)
        pick, held = pol["eval_pick"], pol["eval_heldout"]
        assert held["episodes"] >= 50 and held["seeds"][1] - held["seeds"][0] + 1 == held["episodes"]
        assert pick["seeds"][1] - pick["seeds"][0] + 1 == pick["episodes"]
        assert not overlap(pick["seeds"], held["seeds"]), path
        assert pick["normalized"] == pol["eval_normalized"]  # kept for compatibility: the picking score
        assert len(pol["previous_sha256"]) == 64


def tiny_snapshot(path, step, ret, seed):
    """A snapshot as the training loop writes it (an untrained actor: Hopper episodes end quickly)."""
    import train_expert as T
    torch.manual_seed(seed)
    T.atomic_save(T.policy_file(T.mlp(11, 3), "Hopper-v5", 11, 3, 1.0,
                                {"train_steps": step, "seed": 1, "eval_return_mean": ret, "eval_return_std": 1.0,
                                 "eval_normalized": T.normalized("Hopper-v5", ret)}), str(path))


def test_pick_expert_and_medium(tmp_path, capsys):
    # --pick-expert copies the best-evaluated snapshot; --pick-medium the one closest to a third of the
    # run's best return, or of --reference-return (a medium from a shorter run than the expert's).
    # Each pick is then measured on held-out seeds, disjoint from the ones it was picked on.
    import train_expert as T
    run = tmp_path / "run"
    (run / "snapshots").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"seed": 1, "eval_episodes": 10}))
    returns = {10000: 500.0, 20000: 1100.0, 30000: 2900.0, 40000: 3050.0, 50000: 9000.0}
    with open(run / "progress.csv", "w") as f:
        f.write("step,return_mean,return_std,normalized,sps\n")
        for step, ret in returns.items():
            f.write(f"{step},{ret},1.0,{ret / 100},100\n")
            tiny_snapshot(run / "snapshots" / f"policy_{step}.pt", step, ret, step)
    picked = lambda name: torch.load(tmp_path / name, weights_only=True)  # noqa: E731
    T.main(["--pick-expert", str(run), "--out", str(tmp_path / "e.pt")])
    e = picked("e.pt")
    assert e["train_steps"] == 50000 and e["role"] == "expert"
    assert e["eval_pick"] == {"normalized": e["eval_normalized"], "return_mean": 9000.0, "return_std": 1.0,
                              "episodes": 10, "seeds": [10_001, 10_010]}
    held = e["eval_heldout"]
    assert held["episodes"] == 50 and held["seeds"] == [20_000, 20_049]
    assert not overlap(e["eval_pick"]["seeds"], held["seeds"])
    from evaluate_policy import episode_returns, load
    r = episode_returns(*load(str(tmp_path / "e.pt")), episodes=50, noise=0.0, seed=20_000)
    assert held["return_mean"] == float(r.mean()) and held["return_std"] == float(r.std())
    out = capsys.readouterr().out
    assert "picked on 9000.0" in out and "held out" in out and "<- the score to report" in out
    few = ["--heldout-episodes", "3"]
    T.main(["--pick-medium", str(run), "--out", str(tmp_path / "m.pt"), *few])
    assert picked("m.pt")["train_steps"] == 40000 and picked("m.pt")["role"] == "medium"  # 1/3 of 9000
    assert picked("m.pt")["eval_heldout"]["seeds"] == [20_000, 20_002]
    T.main(["--pick-medium", str(run), "--reference-return", "3600", "--out", str(tmp_path / "m2.pt"), *few])
    assert picked("m2.pt")["train_steps"] == 20000  # 1/3 of 3600 = 1200
    T.main(["--pick-expert", str(run), "--step", "30000", "--out", str(tmp_path / "e2.pt"), *few])
    assert picked("e2.pt")["train_steps"] == 30000 and picked("e2.pt")["role"] == "expert"
    capsys.readouterr()
    for argv, msg in ((["--pick-expert", str(run), "--step", "35000"], "no evaluated snapshot at step 35000"),
                      (["--pick-expert", str(run), "--reference-return", "3600"], "--reference-return is for "),
                      (["--pick-expert", str(tmp_path)], "has no progress.csv")):
        with pytest.raises(SystemExit) as exc:
            T.main([*argv, "--out", str(tmp_path / "x.pt")])
        err = capsys.readouterr().err.strip().splitlines()
        assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("error: ") and msg in err[0]
        assert not (tmp_path / "x.pt").exists()


def test_add_heldout_keeps_the_actor(tmp_path, capsys):
    import train_expert as T
    path = tmp_path / "p.pt"
    tiny_snapshot(path, 1000, 50.0, 0)
    before = torch.load(path, weights_only=True)
    old_sha = hashlib.sha256(path.read_bytes()).hexdigest()
    T.main(["--add-heldout", str(path), "--heldout-episodes", "3", "--eval-episodes", "2"])
    after = torch.load(path, weights_only=True)
    assert set(after) - set(before) == {"eval_pick", "eval_heldout", "previous_sha256"}
    assert after["previous_sha256"] == old_sha != hashlib.sha256(path.read_bytes()).hexdigest()
    assert all(torch.equal(t, after["actor"][k]) for k, t in before["actor"].items())
    assert torch.equal(before["obs_mean"], after["obs_mean"]) and torch.equal(before["obs_std"], after["obs_std"])
    assert after["eval_pick"]["seeds"] == [10_001, 10_002] and after["eval_heldout"]["seeds"] == [20_000, 20_002]
    assert f"sha256 {old_sha} -> " in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:  # a second time would lose the first sha256: refused
        T.main(["--add-heldout", str(path)])
    assert exc.value.code == 2 and "already carries eval_heldout" in capsys.readouterr().err
    assert not os.path.exists(str(path) + ".tmp")


def test_ctrl_c_checkpoints_and_resume_continues_exactly(tmp_path, monkeypatch, capsys):
    # SIGINT at a known step (sent from inside the 3rd evaluation, step 150, mid-episode and between two
    # periodic checkpoints): the step finishes, a checkpoint is written, one line says how to continue,
    # exit 130. Resuming gives the same networks and evaluations as a run never interrupted.
    import train_expert as T
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN under a background shell
    T.main([*TINY, "--total-steps", "200", "--run-dir", str(tmp_path / "a")])
    capsys.readouterr()
    evaluate, calls = T.evaluate, []

    def evaluate_then_signal(*a, **k):
        calls.append(1)
        out = evaluate(*a, **k)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(T, "evaluate", evaluate_then_signal)
    run = str(tmp_path / "b")
    with pytest.raises(SystemExit) as exc:
        T.main([*TINY, "--total-steps", "200", "--run-dir", run])
    assert exc.value.code == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["interrupted at step 150; checkpoint saved; continue with: python experts/train_expert.py "
                   "--env-id Hopper-v5 --seed 0 --total-steps 200 --start-steps 100 --batch-size 32 "
                   f"--eval-every 50 --eval-episodes 1 --snapshot-every 50 --save-every 1000 --resume {run}"]
    assert signal.getsignal(signal.SIGINT) is before  # handlers given back
    ck = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=True)
    assert ck["step"] == 150 and ck["env"]["elapsed_steps"] > 0  # an episode in progress
    monkeypatch.setattr(T, "evaluate", evaluate)
    T.main([*TINY, "--total-steps", "200", "--resume", run])
    assert "resumed at step 150\n" in capsys.readouterr().out
    a, b = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=True) for r in ("a", "b"))
    for k in ("actor", "critic", "actor_t", "critic_t"):
        assert all(torch.equal(t, b[k][n]) for n, t in a[k].items()), k
    assert (a["step"], a["episode"], a["size"]) == (b["step"], b["episode"], b["size"]) and a["step"] == 200
    rows = lambda r: [row[:4] for row in csv.reader(open(tmp_path / r / "progress.csv"))]  # noqa: E731
    assert rows("a") == rows("b") and len(rows("a")) == 5


def test_sigterm_in_a_subprocess_saves_and_exits_130(tmp_path):
    # A real process: wait for its first evaluation line (a condition, not a time), then SIGTERM.
    run = tmp_path / "run"
    cmd = [sys.executable, "-u", os.path.join(ROOT, "experts", "train_expert.py"), *TINY, "--eval-every", "100",
           "--total-steps", "1000000", "--run-dir", str(run)]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        while line and not line.startswith("step 100 "):
            line = proc.stdout.readline()
        assert line.startswith("step 100 "), line
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=HANG_GUARD_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted at step ") and "Traceback" not in err
    step = int(lines[0].split()[3].rstrip(";"))
    assert lines[0].endswith(f"--resume {run}") and step >= 100
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == step


def test_user_errors_are_one_line(tmp_path, capsys):
    import train_expert as T
    for argv, msg in ((["--resume", str(tmp_path / "none")], "no such run folder"),
                      (["--add-heldout", str(tmp_path / "none.pt")], "no such policy file"),
                      (["--pick-expert", str(tmp_path), "--out", str(tmp_path / "x.pt"), "--heldout-episodes", "0"],
                       "--heldout-episodes must be >= 1")):
        with pytest.raises(SystemExit) as exc:
            T.main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.count("\n") == 1 and err.startswith("error: ") and msg in err, err
