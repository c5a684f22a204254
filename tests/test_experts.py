"""The bundled behaviour policies (experts/*.pt) and the local datasets rolled out from them."""
import csv
import glob
import json
import os
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "experts"))
import make_contaminated as M  # noqa: E402
from evaluate_policy import episode_returns, load  # noqa: E402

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
    ret = episode_returns(pol, net, episodes=1, noise=0.0, seed=10_000)
    # the committed figure (experts/README.md) came from the same deterministic rollout code
    assert np.isfinite(ret).all()
    assert abs(ret[0] - pol["eval_return_mean"]) < 3 * pol["eval_return_std"] + 0.1 * abs(pol["eval_return_mean"]) + 50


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


def test_pick_expert_and_medium(tmp_path):
    # --pick-expert copies the best-evaluated snapshot; --pick-medium the one closest to a third of the
    # run's best return, or of --reference-return (a medium from a shorter run than the expert's).
    import train_expert as T
    run = tmp_path / "run"
    (run / "snapshots").mkdir(parents=True)
    returns = {10000: 500.0, 20000: 1100.0, 30000: 2900.0, 40000: 3050.0, 50000: 9000.0}
    with open(run / "progress.csv", "w") as f:
        f.write("step,return_mean,return_std,normalized,sps\n")
        for step, ret in returns.items():
            f.write(f"{step},{ret},1.0,{ret / 100},100\n")
            torch.save({"format": "policy-v1", "train_steps": step}, run / "snapshots" / f"policy_{step}.pt")
    picked = lambda name: torch.load(tmp_path / name, weights_only=True)  # noqa: E731
    T.main(["--pick-expert", str(run), "--out", str(tmp_path / "e.pt")])
    assert picked("e.pt")["train_steps"] == 50000 and picked("e.pt")["role"] == "expert"
    T.main(["--pick-medium", str(run), "--out", str(tmp_path / "m.pt")])
    assert picked("m.pt")["train_steps"] == 40000 and picked("m.pt")["role"] == "medium"  # 1/3 of 9000
    T.main(["--pick-medium", str(run), "--reference-return", "3600", "--out", str(tmp_path / "m2.pt")])
    assert picked("m2.pt")["train_steps"] == 20000  # 1/3 of 3600 = 1200
    T.main(["--pick-expert", str(run), "--step", "30000", "--out", str(tmp_path / "e2.pt")])
    assert picked("e2.pt")["train_steps"] == 30000 and picked("e2.pt")["role"] == "expert"
    with pytest.raises(SystemExit, match="no evaluated snapshot at step 35000"):
        T.main(["--pick-expert", str(run), "--step", "35000", "--out", str(tmp_path / "x.pt")])
    with pytest.raises(SystemExit, match="--reference-return is for --pick-medium"):
        T.main(["--pick-expert", str(run), "--reference-return", "3600", "--out", str(tmp_path / "x.pt")])
