"""Adroit offline: a small AdroitHandDoor-v1 dataset built with make_contaminated.py from local sources
(a policy-v1 file made here, rolled out in the env, and random: rollouts; no download), then a few
updates of td3bc_pp.py and bear_pp.py on it with --preset paper, each run through its command line.
Needs gymnasium-robotics (requirements-extra.txt; CI installs it); skipped where it is not installed."""
import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import make_contaminated as mc  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from helpers import HANG_GUARD_S  # noqa: E402
ENV_ID, OBS_DIM, ACT_DIM = "AdroitHandDoor-v1", 39, 28  # door episodes are 200 steps


def run(*argv, cwd):
    """A script of the project as a user runs it; returns (exit code, stdout + stderr)."""
    p = subprocess.run([sys.executable, *map(str, argv)], cwd=cwd, capture_output=True, text=True, timeout=HANG_GUARD_S)
    return p.returncode, p.stdout + p.stderr


@pytest.fixture(scope="module")
def door_dataset(tmp_path_factory):
    """400 transitions: the first 280 from a random-init door policy (noise 0.1), then 120 random ones."""
    import torch
    import torch.nn as nn

    tmp = tmp_path_factory.mktemp("adroit")
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(OBS_DIM, 64), nn.ReLU(), nn.Linear(64, ACT_DIM))
    torch.save({"format": "policy-v1", "algo": "TD3", "env_id": ENV_ID, "obs_dim": OBS_DIM, "act_dim": ACT_DIM,
                "max_action": 1.0, "hidden": [64], "output": "tanh", "obs_mean": torch.zeros(OBS_DIM),
                "obs_std": torch.ones(OBS_DIM), "actor": net.state_dict()}, tmp / "door_policy.pt")
    out = tmp / "door-er30.npz"
    assert mc.main(["--expert", f"policy:{tmp / 'door_policy.pt'}", "--non-expert", f"random:{ENV_ID}",
                    "--ratio", "0.3", "--size", "400", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"]))
        assert z["observations"].shape == (400, OBS_DIM) and z["actions"].shape == (400, ACT_DIM)
        assert z["is_expert"][:280].all() and not z["is_expert"][280:].any()
        assert np.flatnonzero(z["timeouts"]).tolist() == [199, 279, 399]  # time limit, the cut, the end
    assert meta["env_id"] == ENV_ID and meta["task"] == "door"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-56.512833, 2880.5693087298737)
    return out


def finite_rows(progress_csv):
    with open(progress_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, f"{progress_csv} has no rows"
    for row in rows:
        for key in ("eval/return", "eval/normalized_score", "losses/critic", "losses/actor"):
            assert math.isfinite(float(row[key])), (key, row)
    return rows


# The dataset's metadata names the env; no --env-id, so the trainers evaluate in AdroitHandDoor-v1.
TINY = ["--preset", "paper", "--total-updates", 10, "--eval-every", 10, "--eval-episodes", 1, "--batch-size", 32,
        "--diag-size", 50, "--save-every", 0]


def test_td3bc_pp_on_door(door_dataset, tmp_path):
    rc, log = run(ROOT / "td3bc_pp.py", "--dataset", door_dataset, *TINY, "--runs-dir", tmp_path, "--run-name", "td3",
                  cwd=tmp_path)
    assert rc == 0, log
    assert len(finite_rows(tmp_path / "td3" / "progress.csv")) == 1
    config = json.loads((tmp_path / "td3" / "config.json").read_text())
    assert config["env_id"] == ENV_ID and config["alpha"] == 0.5  # Table 7: door alpha 0.5


def test_bear_pp_on_door(door_dataset, tmp_path):
    # --warmup-steps 5: the last 5 updates take the Q term too.
    rc, log = run(ROOT / "bear_pp.py", "--dataset", door_dataset, *TINY, "--warmup-steps", 5, "--eval-samples", 10,
                  "--runs-dir", tmp_path, "--run-name", "bear", cwd=tmp_path)
    assert rc == 0, log
    assert len(finite_rows(tmp_path / "bear" / "progress.csv")) == 1
    config = json.loads((tmp_path / "bear" / "config.json").read_text())
    assert config["env_id"] == ENV_ID and config["kernel"] == "gaussian"  # d4rl_evaluations: gaussian for Adroit
