"""Tests of make_contaminated.py against the paper (Gao et al. 2022, Appendix A, Tables 3-4), D4RL's
qlearning_dataset rule and the dataset format of docs/datasets.md. Offline and small: HDF5 files in
D4RL's layout, a local Minari dataset and policy files are made here; rollouts are a few hundred steps."""
import hashlib
import json
import os
import platform
import subprocess
import sys
import warnings
from fractions import Fraction
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import make_contaminated as mc  # noqa: E402

sys.path.insert(0, os.path.dirname(__file__))
from helpers import HANG_GUARD_S  # noqa: E402

SCRIPT = str(ROOT / "make_contaminated.py")

# Appendix A, Table 3 (expert-random) and Table 4 (expert-cloned): task, N, percent, expert, non-expert.
PAPER_ROWS = [
    ("hopper", 999_034, 10, 899_131, 99_903), ("hopper", 999_034, 30, 699_324, 299_710),
    ("hopper", 999_034, 50, 499_517, 499_517), ("hopper", 999_034, 70, 299_711, 699_323),
    ("walker2d", 999_304, 10, 899_374, 99_930), ("walker2d", 999_304, 30, 699_513, 299_791),
    ("walker2d", 999_304, 50, 499_652, 499_652), ("walker2d", 999_304, 70, 299_792, 699_512),
    ("halfcheetah", 998_999, 10, 899_100, 99_899), ("halfcheetah", 998_999, 30, 699_300, 299_699),
    ("halfcheetah", 998_999, 50, 499_500, 499_499), ("halfcheetah", 998_999, 70, 299_700, 699_299),
] + [(t, 995_000, p, e, n) for t in ("door", "hammer", "relocate") for p, e, n in
     ((10, 895_500, 99_500), (30, 696_500, 298_500), (50, 497_500, 497_500), (70, 298_500, 696_500))] + [
    ("pen", 495_000, 10, 445_500, 49_500), ("pen", 495_000, 30, 346_500, 148_500),
    ("pen", 495_000, 50, 247_500, 247_500), ("pen", 495_000, 70, 148_500, 346_500)]

DIMS = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6), "door": (39, 28)}


# ---------------------------------------------------------------------------------------------------
# helpers


def mc_tiny(n, start=0.0):
    """n transitions with obs dim 1 holding their row number (+ start), one continuous trajectory."""
    obs = (start + np.arange(n, dtype=np.float64)).astype(np.float32)[:, None]
    return {"observations": obs, "actions": np.zeros((n, 1), np.float32), "rewards": np.ones(n, np.float32),
            "next_observations": obs + 1, "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}


def mc_d4rl_file(path, episodes, task="hopper", timeouts=True, terminal=(), float64=False, reward=1.0,
                 scalar_meta=False, next_obs=False, drop=(), nan=False, dims=None):
    """An HDF5 file in D4RL's layout: `episodes` lengths; episode j ends with a terminal if j in
    `terminal`, else at the time limit (timeouts=True there when `timeouts`). obs[:, 0] = row number."""
    obs_dim, act_dim = dims or DIMS[task]
    n = sum(episodes)
    rng = np.random.default_rng(len(str(path)))
    obs = rng.normal(size=(n, obs_dim))
    obs[:, 0] = np.arange(n)
    act = rng.uniform(-1, 1, (n, act_dim))
    ends = np.cumsum(episodes) - 1
    term, tout = np.zeros(n, bool), np.zeros(n, bool)
    for j, e in enumerate(ends):
        (term if j in terminal else tout)[e] = True
    if nan:
        obs[3, 1] = np.nan
    dt = np.float64 if float64 else np.float32
    with h5py.File(path, "w") as f:
        arrays = {"observations": obs.astype(dt), "actions": act.astype(dt),
                  "rewards": np.full((n, 1) if float64 else n, reward, dt), "terminals": term}
        if timeouts:
            arrays["timeouts"] = tout
        if next_obs:
            nxt = np.roll(obs, -1, axis=0)
            nxt[term] = -7.0  # a real final state, not the next episode's first row
            arrays["next_observations"] = nxt.astype(dt)
        for k, v in arrays.items():
            if k not in drop:
                f.create_dataset(k, data=v)
        f.create_dataset("infos/qpos", data=rng.normal(size=(n, 3)))
        if scalar_meta:  # v1/v2 files carry scalar metadata/* keys
            f.create_dataset("metadata/algorithm", data=b"SAC")
            f.create_dataset("metadata/iteration", data=np.int64(1000))
            f.create_dataset("metadata/policy/fc0/weight", data=np.ones((4, 4)))
    return path


def mc_policy_file(path, env_id, obs_dim, act_dim, hidden=(64, 32), output="tanh", fmt="policy-v1", seed=0):
    """A random-init policy.pt in the documented policy-v1 format; returns the network and obs stats."""
    import torch
    import torch.nn as nn
    torch.manual_seed(seed)
    layers, d = [], obs_dim
    for h in hidden:
        layers += [nn.Linear(d, h), nn.ReLU()]
        d = h
    layers.append(nn.Linear(d, act_dim * (2 if output == "tanh_gaussian" else 1)))
    net = nn.Sequential(*layers)
    mean, std = 0.1 * torch.randn(obs_dim), 0.5 + torch.rand(obs_dim)
    torch.save({"format": fmt, "algo": "TD3", "env_id": env_id, "obs_dim": obs_dim, "act_dim": act_dim,
                "max_action": 1.0, "hidden": list(hidden), "output": output, "obs_mean": mean,
                "obs_std": std, "actor": net.state_dict()}, path)
    return net, mean, std


def mc_load(path):
    """The output file, checked against the format of docs/datasets.md; returns (arrays, metadata)."""
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("metadata")))
    n = len(arrays["rewards"])
    for k in ("observations", "actions", "next_observations"):
        assert arrays[k].dtype == np.float32 and arrays[k].ndim == 2 and len(arrays[k]) == n, k
    assert arrays["rewards"].dtype == np.float32 and arrays["rewards"].shape == (n,)
    for k in ("terminals", "timeouts", "is_expert"):
        assert arrays[k].dtype == np.bool_ and arrays[k].shape == (n,), k
    assert arrays["observations"].shape == arrays["next_observations"].shape
    assert np.abs(arrays["actions"]).max() <= 1.0
    assert meta["format"] == "contaminated-v1" and meta["version"] == mc.VERSION
    assert meta["libraries"]["numpy"] == np.__version__ and meta["libraries"]["python"] == platform.python_version()
    assert set(meta["libraries"]) == {"python", "numpy", "torch", "gymnasium", "mujoco"}
    for k in ("env_id", "ref_min_score", "ref_max_score", "setting", "ratio", "counts", "average_reward",
              "sources", "seed"):
        assert k in meta, k
    c = meta["counts"]
    assert c == {"total": n, "expert": int(arrays["is_expert"].sum()), "non_expert": n - int(arrays["is_expert"].sum())}
    assert meta["average_reward"] == pytest.approx(float(arrays["rewards"].mean()), rel=1e-5, abs=1e-6)
    # A trajectory goes on (next_obs == the next row's obs) unless it terminates or times out there,
    # and the last transition ends one; a transition is never both.
    t, to = arrays["terminals"], arrays["timeouts"]
    assert not np.any(t & to)
    go_on = ~(t | to)[:-1]
    assert np.array_equal(arrays["next_observations"][:-1][go_on], arrays["observations"][1:][go_on])
    assert t[-1] or to[-1]
    return arrays, meta


def mc_main(capsys, *argv):
    rc = mc.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def mc_cli(*argv, env=None):
    full = {k: v for k, v in os.environ.items() if k != "D4RL_MIRROR"}
    full.update(env or {})
    p = subprocess.run([sys.executable, SCRIPT, *map(str, argv)], capture_output=True, text=True, env=full,
                       timeout=HANG_GUARD_S)
    return p.returncode, p.stdout, p.stderr


def mc_assert_error(rc, err, folder, before, *words):
    """Bad input: exit code 2, one line `error: <what>; <what to do>`, no traceback, no file left."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "; " in lines[0], lines[0]
    assert "Traceback" not in err
    for w in words:
        assert w.lower() in lines[0].lower(), (w, lines[0])
    assert sorted(os.listdir(folder)) == before


@pytest.fixture
def outdir(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    return d


# ---------------------------------------------------------------------------------------------------
# The counting rule: Tables 3 and 4


@pytest.mark.parametrize("task,n_total,pct,n_expert,n_non", PAPER_ROWS)
def test_paper_tables_3_and_4(task, n_total, pct, n_expert, n_non):
    cloned = task not in mc.MUJOCO
    assert mc.split_counts(n_total, Fraction(pct, 100)) == (n_expert, n_non)
    assert mc.split_counts(n_total, pct / 100) == (n_expert, n_non)  # float ratios too (0.7, 0.3, ...)
    expert, other = mc_tiny(n_total), mc_tiny(n_total + 123, start=1e7)
    d = mc.mix_replace(expert, other, pct / 100, "last" if cloned else "first")
    assert len(d["rewards"]) == n_total == n_expert + n_non
    assert int(d["is_expert"].sum()) == n_expert and not d["is_expert"][n_expert:].any()
    # The expert's first N - n transitions, then the first n random (ER) / last n cloned (EC) ones.
    assert np.array_equal(d["observations"][:n_expert, 0], np.arange(n_expert, dtype=np.float32))
    first = n_total + 123 - n_non if cloned else 0
    assert np.array_equal(d["observations"][n_expert:, 0], 1e7 + np.arange(first, first + n_non, dtype=np.float32))
    # The cut where the sources meet, and the end, are marked as timeouts.
    assert d["timeouts"][n_expert - 1] and d["timeouts"][-1] and d["timeouts"].sum() == 2


def test_split_counts_is_exact():
    assert int(0.29 * 100) == 28  # why a float product is not good enough
    assert mc.split_counts(100, 0.29) == (71, 29)
    assert mc.split_counts(100, "0.29") == (71, 29)
    assert mc.split_counts(7, 0) == (7, 0) and mc.split_counts(7, 1) == (0, 7)
    assert mc.split_counts(3, Fraction(1, 3)) == (2, 1)


def test_mix_concat_expert_then_medium():
    d = mc.mix_concat(mc_tiny(5), mc_tiny(3, start=100))
    assert d["is_expert"].tolist() == [True] * 5 + [False] * 3
    assert d["observations"][:, 0].tolist() == [0, 1, 2, 3, 4, 100, 101, 102]
    assert d["timeouts"].tolist() == [False] * 4 + [True] + [False] * 2 + [True]


# ---------------------------------------------------------------------------------------------------
# D4RL's qlearning_dataset rule and the HDF5 reader


@pytest.mark.parametrize("episodes,limit,expected", [(5000, 200, 995_000), (5000, 100, 495_000)])
def test_qlearning_rule_gives_the_paper_sizes(episodes, limit, expected):
    """door/hammer/relocate: 5,000 episodes x 200 steps -> 995,000; pen: x 100 -> 495,000 (Tables 3-4),
    with the episode limit from the step counter (no timeouts) or from timeouts."""
    n = episodes * limit
    obs = np.arange(n, dtype=np.float32)[:, None]
    act, rew, term = np.zeros((n, 1), np.float32), np.zeros(n, np.float32), np.zeros(n, bool)
    by_counter = mc.qlearning_transitions(obs, act, rew, term, max_episode_steps=limit)
    tout = (np.arange(n) % limit) == limit - 1
    by_flag = mc.qlearning_transitions(obs, act, rew, term, timeouts=tout)
    for d in (by_counter, by_flag):
        assert len(d["rewards"]) == expected
        kept = d["observations"][:, 0].astype(np.int64)
        assert not np.any(kept % limit == limit - 1)  # the last step of each episode is dropped
        assert np.array_equal(d["next_observations"][:, 0], d["observations"][:, 0] + 1)
        assert d["timeouts"].sum() == episodes and not d["terminals"].any()


def test_qlearning_rule_follows_d4rl_step_counter_on_terminals():
    """D4RL's loop: the counter restarts at 0 on a terminal row, which still counts one step, so with
    limit 4 the episode after a terminal loses its 3rd row, not its 4th."""
    n = 9
    obs = np.arange(n, dtype=np.float32)[:, None]
    term = np.zeros(n, bool)
    term[2] = True
    d = mc.qlearning_transitions(obs, np.zeros((n, 1)), np.arange(n), term, max_episode_steps=4)
    assert d["observations"][:, 0].tolist() == [0, 1, 2, 3, 4, 6, 7]
    assert d["terminals"].tolist() == [False, False, True, False, False, False, False]
    assert d["timeouts"].tolist() == [False, False, False, False, True, False, True]
    assert d["rewards"].tolist() == [0, 1, 2, 3, 4, 6, 7]


def test_d4rl_v0_file_without_timeouts_float64(tmp_path):
    """v0 layout: no timeouts (MuJoCo limit 1000 from the file name), float64 arrays, rewards (N, 1)."""
    path = mc_d4rl_file(tmp_path / "hopper_expert.hdf5", [1000, 1000, 1000], timeouts=False, float64=True)
    d, info = mc.read_d4rl(str(path))
    assert len(d["rewards"]) == 3 * 999 and info["rows"] == 3000
    assert d["observations"].dtype == np.float32 and d["actions"].dtype == np.float32
    assert d["rewards"].shape == (2997,) and d["observations"].shape == (2997, 11)
    assert not np.isin(d["observations"][:, 0], [999, 1999, 2999]).any()
    with h5py.File(path) as f:
        raw = f["observations"][()]
    assert np.array_equal(d["next_observations"], raw[d["observations"][:, 0].astype(int) + 1].astype(np.float32))


def test_d4rl_v2_file_with_timeouts_terminals_metadata_next_obs(tmp_path):
    """v1/v2 layout: timeouts, terminals, scalar metadata/* keys, infos/*, next_observations."""
    path = mc_d4rl_file(tmp_path / "walker2d_medium-v2.hdf5", [300, 1000, 50, 1000], task="walker2d",
                        terminal=(0, 2), scalar_meta=True, next_obs=True)
    d, _ = mc.read_d4rl(str(path))
    # Terminal rows 299 and 1349 are kept, timeout rows 1299 and 2349 (the last row) dropped.
    assert len(d["rewards"]) == 2350 - 2
    rows = d["observations"][:, 0].astype(int)
    assert not np.isin(rows, [1299, 2349]).any() and np.isin([299, 1349], rows).all()
    assert rows[d["terminals"]].tolist() == [299, 1349]
    assert np.all(d["next_observations"][d["terminals"]] == -7.0)  # the file's next_observations
    assert rows[d["timeouts"]].tolist() == [1298, 2348]


def test_d4rl_medium_expert_file_split_and_labels(tmp_path, outdir, capsys):
    """One medium-expert file: split at --medium-expert-split; the half with the higher mean reward is
    the expert half and comes first (our documented rule)."""
    path = tmp_path / "walker2d_medium_expert.hdf5"
    n = 4000
    obs_dim, act_dim = DIMS["walker2d"]
    obs = np.random.default_rng(0).normal(size=(n, obs_dim)).astype(np.float32)
    obs[:, 0] = np.arange(n)
    tout = np.zeros(n, bool)
    tout[[999, 1999, 2999, 3999]] = True
    with h5py.File(path, "w") as f:  # medium rows first (reward 1), expert rows after (reward 5)
        f["observations"], f["actions"] = obs, np.zeros((n, act_dim), np.float32)
        f["rewards"] = np.where(np.arange(n) < 2000, 1.0, 5.0).astype(np.float32)
        f["terminals"], f["timeouts"] = np.zeros(n, bool), tout
    out = outdir / "em.npz"
    rc, text, err = mc_main(capsys, "--expert", f"d4rl:{path}", "--setting", "EM", "--medium-expert-split", 2000,
                            "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 2 * 1998, "expert": 1998, "non_expert": 1998}
    assert np.all(a["rewards"][:1998] == 5.0) and a["is_expert"][:1998].all()
    assert np.all(a["rewards"][1998:] == 1.0) and not a["is_expert"][1998:].any()
    assert a["observations"][0, 0] == 2000 and meta["setting"] == "expert-medium"
    assert meta["env_id"] == "Walker2d-v5" and "expert-medium" in text.lower()


def test_d4rl_and_random_rollout_end_to_end(tmp_path, outdir, capsys):
    path = mc_d4rl_file(tmp_path / "hopper_expert.hdf5", [1000, 1000, 1000], timeouts=False)
    out = outdir / "hopper-ER3.npz"
    rc, text, err = mc_main(capsys, "--expert", f"d4rl:{path}", "--non-expert", "random:Hopper-v5",
                            "--setting", "ER3", "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 2997, "expert": 2997 - 899, "non_expert": 899}  # floor(0.3 * 2997)
    assert meta["setting"] == "expert-random-30" and meta["ratio"] == pytest.approx(0.3)
    assert meta["env_id"] == "Hopper-v5" and meta["task"] == "hopper"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-20.272305, 3234.3)
    e, r = meta["sources"]
    assert e["role"] == "expert" and e["transitions"] == 2098 and e["available"] == 2997
    assert e["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert r == {**r, "role": "non-expert", "spec": "random:Hopper-v5", "transitions": 899, "seed": 1}
    assert "2,997" in text and "2,098" in text and "899" in text and str(out) in text
    assert sorted(os.listdir(outdir)) == ["hopper-ER3.npz"]  # no temp file left


def test_expert_cloned_takes_the_last_cloned_transitions(tmp_path, outdir, capsys):
    exp = mc_d4rl_file(tmp_path / "door_expert.hdf5", [200] * 10, task="door", timeouts=False)
    clo = mc_d4rl_file(tmp_path / "door_cloned.hdf5", [200] * 12, task="door", timeouts=False, float64=True,
                       reward=0.5)
    out = outdir / "door.npz"
    rc, _, err = mc_main(capsys, "--expert", f"d4rl:{exp}", "--non-expert", f"d4rl:{clo}", "--setting", "EC3",
                         "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 1990, "expert": 1393, "non_expert": 597}
    assert meta["env_id"] == "AdroitHandDoor-v1" and meta["setting"] == "expert-cloned-30"
    rows = a["observations"][1393:, 0].astype(int)  # rows of the cloned file: its last 597 transitions
    assert rows[-1] == 2398 and len(rows) == 597 and not np.any(rows % 200 == 199)


# ---------------------------------------------------------------------------------------------------
# Minari, npz


def test_minari_local_dataset(tmp_path, outdir, capsys, monkeypatch):
    minari = pytest.importorskip("minari")
    from minari.data_collector import EpisodeBuffer
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    rng = np.random.default_rng(0)
    lengths, ends = [7, 12, 5], ["term", "trunc", "trunc"]
    bufs = []
    for i, (T, how) in enumerate(zip(lengths, ends)):
        flags = np.zeros(T, bool)
        flags[-1] = True
        bufs.append(EpisodeBuffer(id=i, observations=rng.normal(size=(T + 1, 11)).astype(np.float32),
                                  actions=rng.uniform(-1, 1, (T, 3)).astype(np.float32),
                                  rewards=list(rng.normal(size=T)),
                                  terminations=list(flags & (how == "term")),
                                  truncations=list(flags & (how == "trunc")), infos={}))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("mctest/hopper/unit-v0", bufs, env="Hopper-v5",
                                           ref_min_score=-1.5, ref_max_score=123.0)
    out = outdir / "m.npz"
    rc, _, err = mc_main(capsys, "--expert", "minari:mctest/hopper/unit-v0", "--ratio", 0, "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert len(a["rewards"]) == 24 and meta["env_id"] == "Hopper-v5"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-1.5, 123.0)  # the dataset's own scores
    assert a["terminals"].tolist() == [False] * 6 + [True] + [False] * 17
    assert np.flatnonzero(a["timeouts"]).tolist() == [18, 23]
    np.testing.assert_array_equal(a["observations"][:7], bufs[0].observations[:-1])
    np.testing.assert_array_equal(a["next_observations"][7:19], bufs[1].observations[1:])
    np.testing.assert_allclose(a["rewards"][19:], np.asarray(bufs[2].rewards, np.float32))


def test_npz_roundtrip_and_user_made_file(tmp_path, outdir, capsys):
    """A file written the way docs/datasets.md tells users (minimal metadata) converts unchanged."""
    n, rng = 50, np.random.default_rng(3)
    obs = rng.normal(size=(n + 1, 17)).astype(np.float32)
    term = np.zeros(n, bool)
    term[-1] = True
    mine = tmp_path / "mine.npz"
    np.savez_compressed(mine, observations=obs[:-1], actions=rng.uniform(-1, 1, (n, 6)).astype(np.float32),
                        rewards=rng.normal(size=n).astype(np.float32), next_observations=obs[1:],
                        terminals=term, timeouts=np.zeros(n, bool), is_expert=np.arange(n) < 20,
                        metadata=np.array(json.dumps({"format": "contaminated-v1", "env_id": "Walker2d-v5"})))
    out = outdir / "copy.npz"
    rc, _, err = mc_main(capsys, "--expert", f"npz:{mine}", "--ratio", 0, "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    with np.load(mine) as z:
        for k in ("observations", "actions", "rewards", "next_observations", "terminals", "is_expert"):
            np.testing.assert_array_equal(a[k], z[k])
    assert meta["env_id"] == "Walker2d-v5" and meta["counts"]["expert"] == 20
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (1.629008, 4592.3)


def mc_npz_file(path, env_id, n=40, dims=(17, 6), seed=0):
    """A small file in this format whose metadata records `env_id`."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, dims[0])).astype(np.float32)
    term = np.zeros(n, bool)
    term[-1] = True
    np.savez_compressed(path, observations=obs[:-1], actions=rng.uniform(-1, 1, (n, dims[1])).astype(np.float32),
                        rewards=rng.normal(size=n).astype(np.float32), next_observations=obs[1:], terminals=term,
                        timeouts=np.zeros(n, bool), is_expert=np.ones(n, bool),
                        metadata=np.array(json.dumps({"format": "contaminated-v1", "env_id": env_id})))
    return path


def test_sources_of_different_envs_are_refused(tmp_path, outdir, capsys):
    """Walker2d-v5 and HalfCheetah-v5 share their dims (17/6), so only the envs the sources record tell
    their data apart: a mix of the two is refused (one line, exit 2, no file), whatever the source types."""
    walker = mc_npz_file(tmp_path / "a.npz", "Walker2d-v5")
    cheetah = mc_npz_file(tmp_path / "b.npz", "HalfCheetah-v5", seed=1)
    rc, _, err = mc_cli("--expert", f"npz:{walker}", "--non-expert", f"npz:{cheetah}", "--ratio", 0.5,
                        "--out", outdir / "x.npz")
    mc_assert_error(rc, err, outdir, [], "different envs", f"npz:{walker} from Walker2d-v5",
                    f"npz:{cheetah} from HalfCheetah-v5", "use sources of one env")
    d4rl_walker = mc_d4rl_file(tmp_path / "walker2d_expert.hdf5", [100, 100], task="walker2d")
    pol = tmp_path / "w.pt"
    mc_policy_file(pol, "Walker2d-v5", 17, 6)
    for argv in (["--expert", f"npz:{walker}", "--non-expert", f"npz:{cheetah}", "--setting", "EM"],
                 # a D4RL file's env comes from its name; random: is refused before it rolls out (no
                 # progress line on stderr, which mc_assert_error would count)
                 ["--expert", f"d4rl:{d4rl_walker}", "--non-expert", "random:HalfCheetah-v5", "--setting", "ER5"],
                 ["--expert", f"npz:{cheetah}", "--non-expert", f"policy:{pol}", "--ratio", 0.5]):
        rc, _, err = mc_main(capsys, *argv, "--out", outdir / "x.npz")
        mc_assert_error(rc, err, outdir, [], "different envs", "Walker2d-v5", "HalfCheetah-v5")
    rc, _, err = mc_main(capsys, "--expert", f"policy:{pol}", "--non-expert", f"npz:{cheetah}", "--ratio", 0.5,
                         "--size", 80, "--out", outdir / "x.npz")  # the expert is rolled out first (progress)
    assert rc == 2 and err.splitlines()[-1].startswith("error: the sources come from different envs")
    assert "Traceback" not in err and os.listdir(outdir) == []
    # Sources of one env still mix, whatever their types.
    rc, _, err = mc_main(capsys, "--expert", f"d4rl:{d4rl_walker}", "--non-expert", f"npz:{walker}", "--ratio", 0.1,
                         "--out", outdir / "ok.npz")
    assert rc == 0, err
    assert mc_load(outdir / "ok.npz")[1]["env_id"] == "Walker2d-v5"


def test_a_build_gives_the_same_bytes_in_any_folder(tmp_path, capsys, monkeypatch):
    """A dataset is named by its sources' specs and sha256 (docs/datasets.md's `sources`), not by the folder
    they lay in: the same command on the same input files, run in two folders, writes the same bytes, for
    npz and D4RL sources and for a file built from a file built here (its sources' sources)."""
    built = []
    for place in ("first", "second"):
        home = tmp_path / place / "work"
        home.mkdir(parents=True)
        monkeypatch.chdir(home)
        mc_npz_file(Path("walker.npz"), "Walker2d-v5")  # relative: the same inputs in both folders
        mc_d4rl_file(Path("walker2d_expert.hdf5"), [100, 100], task="walker2d")
        for argv in (["--expert", "d4rl:walker2d_expert.hdf5", "--non-expert", "npz:walker.npz", "--ratio", 0.1,
                      "--out", "mix.npz"],
                     ["--expert", "npz:mix.npz", "--ratio", 0, "--out", "copy.npz"]):
            rc, _, err = mc_main(capsys, *argv)
            assert rc == 0, err
        built.append([(home / f).read_bytes() for f in ("mix.npz", "copy.npz")])
    assert built[0] == built[1]
    assert str(tmp_path) not in json.dumps(mc_load(tmp_path / "first" / "work" / "copy.npz")[1])


# ---------------------------------------------------------------------------------------------------
# Rollouts in real gymnasium MuJoCo envs


def test_random_rollout_hopper_terminations(outdir, capsys):
    out = outdir / "r.npz"
    rc, _, err = mc_main(capsys, "--expert", "random:Hopper-v5", "--ratio", 0, "--size", 400, "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert a["observations"].shape == (400, 11) and a["actions"].shape == (400, 3)
    t = a["terminals"]
    assert t.sum() >= 3  # uniform random actions make the hopper fall within a few dozen steps
    # Hopper-v5 terminates when unhealthy: z <= 0.7, |angle| >= 0.2, or a joint angle / velocity beyond
    # 100 (velocities appear clipped to 10 in the observation).
    nxt = a["next_observations"]
    upright = (nxt[:, 0] > 0.7) & (np.abs(nxt[:, 1]) < 0.2)
    extreme = (np.abs(nxt[:, 2:5]) >= 100).any(1) | (np.abs(nxt[:, 5:]) >= 10).any(1)
    assert upright[~t].all() and (~upright | extreme)[t].all()
    assert not np.allclose(a["observations"][1:][t[:-1]], a["next_observations"][:-1][t[:-1]])  # resets
    assert a["actions"].min() < -0.95 and a["actions"].max() > 0.95 and abs(a["actions"].mean()) < 0.1
    assert a["timeouts"].tolist() == [False] * 399 + [not t[-1]]
    assert meta["sources"][0]["episodes"] == t.sum() + (not t[-1])
    rc, _, err = mc_main(capsys, "--expert", "random:Hopper-v5", "--ratio", 0, "--size", 400, "--out", out, "--force")
    b, _ = mc_load(out)
    assert rc == 0 and all(np.array_equal(a[k], b[k]) for k in a)  # seeded
    rc, _, _ = mc_main(capsys, "--expert", "random:Hopper-v5", "--ratio", 0, "--size", 400, "--out", out,
                       "--force", "--seed", 5)
    c, meta = mc_load(out)
    assert rc == 0 and not np.array_equal(a["actions"], c["actions"]) and meta["seed"] == 5


def test_random_rollout_halfcheetah_truncation(tmp_path, outdir, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes a deprecation warning for HalfCheetah to ./MUJOCO_LOG.TXT
    out = outdir / "c.npz"
    rc, _, err = mc_main(capsys, "--expert", "random:HalfCheetah-v5", "--ratio", 0, "--size", 1100, "--out", out)
    assert rc == 0, err
    a, _ = mc_load(out)
    assert not a["terminals"].any()
    assert np.flatnonzero(a["timeouts"]).tolist() == [999, 1099]  # the 1000-step limit, and the cut
    assert not np.allclose(a["observations"][1000], a["next_observations"][999])


@pytest.mark.parametrize("output,hidden", [("tanh", (64, 32)), ("tanh_gaussian", (48,))])
def test_policy_rollout_follows_the_policy_format(tmp_path, outdir, capsys, output, hidden):
    import torch
    pol = tmp_path / "p.pt"
    net, mean, std = mc_policy_file(pol, "Hopper-v5", 11, 3, hidden, output)
    out = outdir / "p.npz"
    rc, _, err = mc_main(capsys, "--expert", f"policy:{pol}", "--ratio", 0, "--size", 300, "--policy-noise", 0,
                         "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    with torch.no_grad():
        det = torch.tanh(net((torch.from_numpy(a["observations"]) - mean) / std)[:, :3]).numpy()
    np.testing.assert_allclose(a["actions"], det, atol=1e-5)
    assert meta["env_id"] == "Hopper-v5" and meta["sources"][0]["sha256"] == hashlib.sha256(pol.read_bytes()).hexdigest()


def test_policy_noise_and_mix_with_random(tmp_path, outdir, capsys):
    import torch
    pol = tmp_path / "p.pt"
    net, mean, std = mc_policy_file(pol, "Hopper-v5", 11, 3)
    out = outdir / "p.npz"
    rc, _, err = mc_main(capsys, "--expert", f"policy:{pol}", "--non-expert", "random:Hopper-v5", "--ratio", 0.3,
                         "--size", 500, "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 500, "expert": 350, "non_expert": 150}
    assert meta["setting"] == "expert-random-30"
    assert [s["transitions"] for s in meta["sources"]] == [350, 150]
    assert meta["sources"][0]["policy_noise"] == 0.1  # the documented default
    with torch.no_grad():
        det = torch.tanh(net((torch.from_numpy(a["observations"][:350]) - mean) / std)).numpy()
    noise = (a["actions"][:350] - det)[np.abs(a["actions"][:350]) < 0.999]
    assert 0.08 < noise.std() < 0.12 and abs(noise.mean()) < 0.02
    # The same command on the same machine builds the same file (what library_versions' note relies on).
    rc, _, err = mc_main(capsys, "--expert", f"policy:{pol}", "--non-expert", "random:Hopper-v5", "--ratio", 0.3,
                         "--size", 500, "--out", outdir / "p2.npz")
    assert rc == 0, err
    b, meta_b = mc_load(outdir / "p2.npz")
    assert meta_b == meta and all(np.array_equal(a[k], b[k]) for k in a)


def test_paper_local_uses_bundled_policies(tmp_path, outdir, capsys):
    experts = tmp_path / "experts"
    experts.mkdir()
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "ER3", "--local", "--size", 200, "--experts-dir", experts,
                         "--out", outdir / "x.npz")
    mc_assert_error(rc, err, outdir, [], "walker2d_expert.pt", "train_expert.py")
    mc_policy_file(experts / "walker2d_expert.pt", "Walker2d-v5", 17, 6)
    mc_policy_file(experts / "walker2d_medium.pt", "Walker2d-v5", 17, 6, seed=1)
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "ER3", "--local", "--size", 200, "--experts-dir", experts,
                         "--out", outdir / "er3.npz")
    assert rc == 0, err
    a, meta = mc_load(outdir / "er3.npz")
    assert meta["counts"] == {"total": 200, "expert": 140, "non_expert": 60}
    assert [s["spec"] for s in meta["sources"]] == [f"policy:{experts / 'walker2d_expert.pt'}", "random:Walker2d-v5"]
    assert meta["setting"] == "expert-random-30" and meta["env_id"] == "Walker2d-v5"
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "EM", "--local", "--size", 150, "--experts-dir", experts,
                         "--out", outdir / "em.npz")
    assert rc == 0, err
    a, meta = mc_load(outdir / "em.npz")
    assert meta["counts"] == {"total": 300, "expert": 150, "non_expert": 150} and meta["setting"] == "expert-medium"
    assert meta["sources"][1]["spec"].endswith("walker2d_medium.pt")


# ---------------------------------------------------------------------------------------------------
# d4rl-v0: the paper's files by name, downloaded once


@pytest.fixture
def mirror(tmp_path, monkeypatch):
    m = tmp_path / "mirror"
    (m / "gym_mujoco").mkdir(parents=True)
    (m / "hand_dapg").mkdir()
    mc_d4rl_file(m / "gym_mujoco" / "hopper_expert.hdf5", [1000, 1000], timeouts=False)
    mc_d4rl_file(m / "gym_mujoco" / "hopper_random.hdf5", [30] * 40, terminal=range(40), timeouts=False, reward=0.1)
    mc_d4rl_file(m / "hand_dapg" / "door-v0_expert_clipped.hdf5", [200] * 6, task="door", timeouts=False)
    mc_d4rl_file(m / "hand_dapg" / "door-demos-v0-bc-combined.hdf5", [200] * 8, task="door", timeouts=False,
                 float64=True)
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "cache"))
    monkeypatch.delenv("D4RL_MIRROR", raising=False)
    return m


def test_paper_recipe_downloads_v0_files(tmp_path, mirror, outdir, capsys):
    out = outdir / "hopper-ER3.npz"
    rc, _, err = mc_main(capsys, "--paper", "hopper", "ER3", "--d4rl-mirror", mirror.as_uri(), "--out", out)
    assert rc == 0, err
    assert "downloading" in err and "100%" in err  # progress on stderr
    cache = tmp_path / "cache"
    assert sorted(os.listdir(cache)) == ["hopper_expert.hdf5", "hopper_random.hdf5"]
    assert (cache / "hopper_expert.hdf5").read_bytes() == (mirror / "gym_mujoco" / "hopper_expert.hdf5").read_bytes()
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 1998, "expert": 1399, "non_expert": 599}
    assert [s["spec"] for s in meta["sources"]] == ["d4rl-v0:hopper_expert", "d4rl-v0:hopper_random"]
    assert meta["sources"][1]["sha256"] == hashlib.sha256((cache / "hopper_random.hdf5").read_bytes()).hexdigest()
    assert meta["env_id"] == "Hopper-v5" and meta["setting"] == "expert-random-30"
    assert np.all(a["rewards"][1399:] == np.float32(0.1))  # the first 599 random transitions
    assert a["observations"][1399, 0] == 0 and a["observations"][-1, 0] == 598  # rows 0..598: terminals are kept
    # Once cached, no download: works without the mirror.
    rc, _, err = mc_main(capsys, "--paper", "hopper", "ER5", "--out", outdir / "er5.npz")
    assert rc == 0 and "downloading" not in err
    rc, _, err = mc_main(capsys, "--paper", "door", "EC5", "--d4rl-mirror", mirror.as_uri(), "--out", outdir / "d.npz")
    assert rc == 0, err
    a, meta = mc_load(outdir / "d.npz")
    assert meta["counts"] == {"total": 1194, "expert": 597, "non_expert": 597}
    assert meta["env_id"] == "AdroitHandDoor-v1" and meta["setting"] == "expert-cloned-50"
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (-56.512833, 2880.5693087298737)
    assert a["observations"][-1, 0] == 1598  # the cloned file's last transitions


def test_paper_em_uses_the_medium_expert_file(mirror, outdir, capsys):
    """--paper hopper EM: D4RL's hopper_medium_expert v0 file (here: 2 expert episodes, then 300 rows of
    other data, as in the real file's expert + replay layout), split by our documented rule."""
    n = 2300
    obs = np.random.default_rng(1).normal(size=(n, 11)).astype(np.float32)
    obs[:, 0] = np.arange(n)
    term = np.zeros(n, bool)
    term[-1] = True
    with h5py.File(mirror / "gym_mujoco" / "hopper_medium_expert.hdf5", "w") as f:
        f["observations"], f["actions"], f["terminals"] = obs, np.zeros((n, 3), np.float32), term
        f["rewards"] = np.where(np.arange(n) < 2000, 3.0, 1.0).astype(np.float32)
    out = outdir / "em.npz"
    rc, text, err = mc_main(capsys, "--paper", "hopper", "EM", "--d4rl-mirror", mirror.as_uri(),
                            "--medium-expert-split", 2000, "--out", out)
    assert rc == 0, err
    a, meta = mc_load(out)
    assert meta["counts"] == {"total": 1998 + 299, "expert": 1998, "non_expert": 299}
    assert meta["setting"] == "expert-medium" and meta["env_id"] == "Hopper-v5"
    assert [s["spec"] for s in meta["sources"]] == ["d4rl-v0:hopper_medium_expert"]
    assert "is_expert_rule" in meta["sources"][0]
    assert np.all(a["rewards"][a["is_expert"]] == 3.0) and np.all(a["rewards"][~a["is_expert"]] == 1.0)
    assert "Medium transition" in text


def test_failed_download_leaves_no_partial_file(tmp_path, mirror, outdir, capsys, monkeypatch):
    cache = tmp_path / "cache"
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "ER1", "--d4rl-mirror", mirror.as_uri(), "--out", outdir / "w.npz")
    mc_assert_error(rc, err, outdir, [], "walker2d_expert.hdf5", "d4rl:PATH")
    assert os.listdir(cache) == []

    class Broken:  # sends part of the file, then the connection drops
        headers = {"Content-Length": "100000"}

        def __init__(self):
            self.sent = 0

        def read(self, n):
            if self.sent:
                raise ConnectionResetError("connection reset by peer")
            self.sent = 5000
            return b"\x89HDF\r\n\x1a\n" + b"x" * 4992

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

    monkeypatch.setattr(mc.urllib.request, "urlopen", lambda url, timeout=None: Broken())
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "ER1", "--out", outdir / "w.npz")
    assert rc == 2 and err.strip().splitlines()[-1].startswith("error: could not download")
    assert "Traceback" not in err and os.listdir(cache) == [] and os.listdir(outdir) == []
    # An answer that is no HDF5 file (an HTML error page) is not kept either.
    (mirror / "gym_mujoco" / "walker2d_expert.hdf5").write_bytes(b"<html>Not Found</html>")
    monkeypatch.undo()
    monkeypatch.setenv("D4RL_DATASET_DIR", str(cache))
    rc, _, err = mc_main(capsys, "--paper", "walker2d", "ER1", "--d4rl-mirror", mirror.as_uri(), "--out", outdir / "w.npz")
    assert rc == 2 and "not an HDF5 file" in err and os.listdir(cache) == []


# ---------------------------------------------------------------------------------------------------
# Bad input: one line, exit 2, no file


def test_bad_input_cli(tmp_path, outdir):
    good = mc_d4rl_file(tmp_path / "hopper_expert.hdf5", [1000], timeouts=False)
    out = outdir / "x.npz"
    rc, _, err = mc_cli("--expert", f"d4rl:{tmp_path / 'nope.hdf5'}", "--ratio", 0, "--out", out)
    mc_assert_error(rc, err, outdir, [], "no such file")
    rc, _, err = mc_cli("--expert", f"d4rl:{good}", "--non-expert", "random:Hopper-v5", "--ratio", 1.5, "--out", out)
    mc_assert_error(rc, err, outdir, [], "outside [0, 1]")
    rc, _, err = mc_cli("--expert", f"d4rl:{good}", "--setting", "ER4", "--out", out)  # argparse's own error
    assert rc == 2 and "invalid choice" in err and not out.exists()
    rc, _, err = mc_cli("--expert", f"d4rl:{good}", "--ratio", 0, "--out", out)
    assert rc == 0 and out.exists(), err
    before = out.read_bytes()
    rc, _, err = mc_cli("--expert", f"d4rl:{good}", "--ratio", 0, "--out", out)
    mc_assert_error(rc, err, outdir, ["x.npz"], "exists", "--force")
    assert out.read_bytes() == before


def test_npz_source_keeps_the_trajectory_semantics(tmp_path, outdir, capsys):
    """docs/datasets.md's format: a row that ends nothing is followed by its next observation, no row is both
    terminal and cut, and the last row ends a trajectory. A hand-made file that breaks one of them (here two
    trajectories concatenated without a flag between them) is refused in one line, naming the row; with the
    flag set it converts."""
    n, rng = 30, np.random.default_rng(5)
    first, second = rng.normal(size=(16, 17)).astype(np.float32), rng.normal(size=(16, 17)).astype(np.float32)
    obs, nxt = np.concatenate([first[:-1], second[:-1]]), np.concatenate([first[1:], second[1:]])
    meta = np.array(json.dumps({"format": "contaminated-v1", "env_id": "Walker2d-v5"}))

    def write(name, term_rows, tout_rows):
        term, tout = np.zeros(n, bool), np.zeros(n, bool)
        term[term_rows], tout[tout_rows] = True, True
        np.savez_compressed(tmp_path / name, observations=obs, actions=rng.uniform(-1, 1, (n, 6)).astype(np.float32),
                            rewards=np.ones(n, np.float32), next_observations=nxt, terminals=term, timeouts=tout,
                            is_expert=np.ones(n, bool), metadata=meta)
        return f"npz:{tmp_path / name}"

    for src, message in ((write("unflagged.npz", [29], []), "row 14 ends no trajectory"),
                         (write("both.npz", [14, 29], [14]), "row 14 is both terminal and timeout"),
                         (write("open_end.npz", [14], []), "the last row ends no trajectory")):
        rc, _, err = mc_main(capsys, "--expert", src, "--ratio", 0, "--out", outdir / "x.npz")
        assert rc == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (outdir / "x.npz").exists()
    rc, _, err = mc_main(capsys, "--expert", write("good.npz", [29], [14]), "--ratio", 0, "--out", outdir / "x.npz")
    assert rc == 0, err


def test_bad_input_in_process(tmp_path, outdir, capsys):
    hop = mc_d4rl_file(tmp_path / "hopper_expert.hdf5", [1000], timeouts=False)
    walker = mc_d4rl_file(tmp_path / "walker2d_random.hdf5", [1000], task="walker2d")
    wrong_dims = mc_d4rl_file(tmp_path / "hopper_random.hdf5", [1000], dims=(5, 3))
    no_rewards = mc_d4rl_file(tmp_path / "hopper_medium.hdf5", [1000], drop=("rewards",))
    nan = mc_d4rl_file(tmp_path / "hopper_nan.hdf5", [1000], nan=True)
    no_task = mc_d4rl_file(tmp_path / "data.hdf5", [1000], timeouts=False)
    corrupt = tmp_path / "hopper_bad.hdf5"
    corrupt.write_bytes(os.urandom(4096))
    small = mc_d4rl_file(tmp_path / "hopper_small_random.hdf5", [100])
    old_pol = tmp_path / "old.pt"
    mc_policy_file(old_pol, "Hopper-v5", 11, 3, fmt="policy-v0")
    misfit_pol = tmp_path / "misfit.pt"  # names Walker2d-v5 (17/6) but has Hopper's dims
    mc_policy_file(misfit_pol, "Walker2d-v5", 11, 3)
    bad_npz = tmp_path / "bad.npz"
    np.savez(bad_npz, observations=np.zeros((3, 2), np.float32),
             metadata=np.array(json.dumps({"format": "contaminated-v1", "env_id": "Hopper-v5"})))
    out = ["--out", outdir / "x.npz"]
    cases = [
        (["--expert", f"d4rl:{corrupt}", "--ratio", 0], "cannot read"),
        (["--expert", f"d4rl:{no_rewards}", "--ratio", 0], "'rewards'"),
        (["--expert", f"d4rl:{hop}", "--non-expert", f"d4rl:{walker}", "--setting", "ER3"], "different envs"),
        (["--expert", f"d4rl:{hop}", "--non-expert", f"d4rl:{walker}", "--setting", "ER3", "--task", "hopper"],
         "dims"),
        (["--expert", f"d4rl:{hop}", "--non-expert", f"d4rl:{wrong_dims}", "--setting", "ER3"], "dims"),
        (["--expert", f"d4rl:{nan}", "--ratio", 0], "non-finite"),
        (["--expert", f"d4rl:{no_task}", "--ratio", 0], "--task"),
        (["--expert", f"d4rl:{hop}", "--non-expert", f"d4rl:{small}", "--setting", "ER5"], "needed"),
        (["--expert", f"d4rl:{hop}", "--non-expert", "random:NoSuchEnv-v0", "--setting", "ER1"], "unknown env"),
        (["--expert", "random:NoSuchEnv-v0", "--ratio", 0], "unknown env"),
        (["--expert", f"d4rl:{hop}", "--ratio", 0, "--env-id", "Nope-v9"], "unknown env"),
        (["--expert", f"policy:{old_pol}", "--ratio", 0, "--size", 10], "policy-v1"),
        (["--expert", f"policy:{misfit_pol}", "--ratio", 0, "--size", 10], "use the policy of this env"),
        (["--expert", f"npz:{bad_npz}", "--ratio", 0], "docs/datasets.md"),
        (["--expert", f"foo:{hop}", "--ratio", 0], "source"),
        (["--expert", f"d4rl:{hop}", "--setting", "ER3"], "--non-expert"),
        (["--expert", f"d4rl:{hop}", "--setting", "EM"], "EM"),
        (["--expert", f"d4rl:{hop}"], "--setting"),
        (["--paper", "door", "ER3"], "no setting"),
        (["--paper", "door", "EC3", "--local"], "--local"),
        (["--paper", "hopper", "ER3", "--expert", f"d4rl:{hop}"], "--paper"),
        (["--expert", "d4rl-v0:hopper_expertt", "--ratio", 0], "unknown D4RL v0"),
        (["--expert", "random:Hopper-v5", "--ratio", 0, "--size", 0], "--size"),
    ]
    for argv, word in cases:
        rc, _, err = mc_main(capsys, *argv, *out)
        mc_assert_error(rc, err, outdir, [], word)
    rc, _, err = mc_main(capsys, "--expert", f"d4rl:{hop}", "--ratio", 0, "--out", outdir / "x.h5")
    mc_assert_error(rc, err, outdir, [], ".npz")


def test_empty_folder_and_short_sources_end_in_one_line(tmp_path, outdir, capsys):
    """A source with no rows, a folder where a file goes, and an expert file shorter than the N - n rows the
    setting keeps at --size N: each is one line `error: ...` with exit 2, and nothing is written."""
    good = mc_npz_file(tmp_path / "hopper.npz", "Hopper-v5", n=40, dims=(11, 3))
    with np.load(good, allow_pickle=False) as z:
        np.savez_compressed(tmp_path / "empty.npz", **{k: z[k][:0] if z[k].ndim else z[k] for k in z.files})
    empty = tmp_path / "empty.npz"
    folder = tmp_path / "a folder.npz"
    folder.mkdir()
    cases = [
        (["--expert", f"npz:{empty}", "--ratio", 0, "--task", "hopper"], "no transitions"),
        (["--expert", f"npz:{good}", "--non-expert", f"npz:{empty}", "--setting", "ER5"], "no transitions"),
        (["--expert", f"npz:{folder}", "--ratio", 0], "is a folder"),
        (["--expert", f"policy:{tmp_path}", "--ratio", 0], "is a folder"),
        (["--expert", f"d4rl:{tmp_path}", "--ratio", 0], "is a folder"),
        (["--expert", f"npz:{good}", "--non-expert", "random:Hopper-v5", "--setting", "ER5", "--size", 100],
         "50 are needed"),  # ER5 keeps the first 50 of N = 100; the file has 40
        (["--expert", f"npz:{good}", "--ratio", 0, "--size", 41], "41 are needed"),
    ]
    for argv, word in cases:
        rc, _, err = mc_main(capsys, *argv, "--out", outdir / "x.npz")
        mc_assert_error(rc, err, outdir, [], word)
    for path, word in ((folder, "is a folder"), (empty, "no transitions")):
        rc, _, err = mc_main(capsys, "--describe", path)
        mc_assert_error(rc, err, outdir, [], word)
    # --size N of a file expert: its first N rows are the expert data, the last n of them replaced
    rc, _, err = mc_main(capsys, "--expert", f"npz:{good}", "--non-expert", "random:Hopper-v5", "--setting", "ER5",
                         "--size", 40, "--out", outdir / "y.npz")
    assert rc == 0, err
    y, _ = mc_load(outdir / "y.npz")
    assert (len(y["rewards"]), int(y["is_expert"].sum())) == (40, 20)
    with np.load(good, allow_pickle=False) as z:
        np.testing.assert_array_equal(y["observations"][:20], z["observations"][:20])


def test_interrupt_while_writing_leaves_nothing(tmp_path, outdir, capsys, monkeypatch):
    hop = mc_d4rl_file(tmp_path / "hopper_expert.hdf5", [1000], timeouts=False)

    def interrupted(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt

    monkeypatch.setattr(mc.np, "savez_compressed", interrupted)
    rc, _, err = mc_main(capsys, "--expert", f"d4rl:{hop}", "--ratio", 0, "--out", outdir / "x.npz")
    assert rc == 130 and err.strip().startswith("error: interrupted") and len(err.strip().splitlines()) == 1
    assert os.listdir(outdir) == []
    with pytest.raises(KeyboardInterrupt):
        mc.write_dataset(str(outdir / "y.npz"), mc.mix_concat(mc_tiny(3), mc_tiny(2)), {"format": "contaminated-v1"})
    assert os.listdir(outdir) == []


def test_policy_rollout_is_the_same_whatever_kernels_the_cpu_picks(tmp_path):
    """A policy rollout must not depend on which BLAS and SIMD kernels this CPU selects: then the same
    command builds the same file on every x86 machine (a run resumed elsewhere trains on the same data).
    The numpy matmul + np.tanh forward failed this (OPENBLAS_CORETYPE=Sandybridge changed the episodes)."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    found = " ".join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))  # numpy's runtime-picked SIMD
    outs = []
    for extra in ({}, {"OPENBLAS_CORETYPE": "Sandybridge", "NPY_DISABLE_CPU_FEATURES": found}):
        out = tmp_path / f"p{len(outs)}.npz"
        p = subprocess.run([sys.executable, str(ROOT / "make_contaminated.py"), "--expert",
                            f"policy:{ROOT / 'experts' / 'hopper_expert.pt'}", "--ratio", "0", "--size", "3000",
                            "--out", str(out)], cwd=tmp_path, capture_output=True, text=True,
                           env={**os.environ, **extra})
        assert p.returncode == 0, p.stderr
        outs.append(mc_load(out)[0])
    assert all(np.array_equal(outs[0][k], outs[1][k]) for k in outs[0])


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_written_files_take_the_users_umask(tmp_path, umask):
    """A dataset is written through a private temp file, but ends with the mode of any new file of the user
    (0666 less the umask), so a class can read one shared file: not mkstemp's 0600."""
    old = os.umask(umask)
    try:
        with mc.atomic_write(str(tmp_path / "d.npz")) as f:
            f.write(b"x")
    finally:
        os.umask(old)
    assert (tmp_path / "d.npz").stat().st_mode & 0o777 == 0o666 & ~umask
    assert os.listdir(tmp_path) == ["d.npz"]


def test_describe_counts_each_part_and_who_owns_the_episode_starts(tmp_path, capsys):
    """--describe by hand: expert episodes of 12 (cut) and 8 (terminal) steps, then three 3-step terminal
    episodes of the other part; rewards 1 per step, reference scores 0..100, so returns normalise to themselves.
    At episode steps 0-9: 10 + 8 expert rows and 3 * 3 others, so the expert's share is 18 / 27. The value at
    the start is each episode's discounted return (gamma 0.99) from its first row: it would fail if gamma
    were raised to the row's index in the file rather than its step in the episode, or the sum ran across episodes."""
    n_exp, lengths = 20, [12, 8, 3, 3, 3]
    n = sum(lengths)
    term, tout = np.zeros(n, bool), np.zeros(n, bool)
    ends = np.cumsum(lengths) - 1
    term[ends[1:]], tout[ends[0]] = True, True
    act = np.zeros((n, 3), np.float32)
    act[n_exp:] = [[1.0, -1.0, 0.0]]  # the others: ||a||^2 = 2, std 0
    act[:n_exp:2, 0] = 0.5  # the expert: first dim 0.5 / 0 alternately (std 0.25), so mean std 0.25 / 3
    meta = {"format": "contaminated-v1", "env_id": "Hopper-v5", "ref_min_score": 0.0, "ref_max_score": 100.0,
            "setting": "expert-random-29", "task": "hopper"}
    path = tmp_path / "hand.npz"
    np.savez_compressed(path, observations=np.zeros((n, 11), np.float32), actions=act,
                        rewards=np.ones(n, np.float32), next_observations=np.zeros((n, 11), np.float32),
                        terminals=term, timeouts=tout, is_expert=np.arange(n) < n_exp,
                        metadata=np.array(json.dumps(meta)))
    assert mc.main(["--describe", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{path}: hopper (Hopper-v5), expert-random-29, 29 transitions"
    # value at start: sum_{t < L} 0.99^t = (1 - 0.99^L) / 0.01 per episode, averaged over the part's episodes
    v = {L: (1 - 0.99 ** L) / 0.01 for L in (12, 8, 3)}
    assert out[2].split() == ["expert", "20", "2", "10.0", "10.0", f"{0.25 / 3:.3f}", f"{0.125:.3f}",
                              f"{(v[12] + v[8]) / 2:.1f}"]
    assert out[3].split() == ["non-expert", "9", "3", "3.0", "3.0", "0.000", "2.000", f"{v[3]:.1f}"]
    assert out[4] == f"expert share of the transitions at episode steps 0-9: {100 * 18 / 27:.1f} % (of 27)"
    assert mc.main(["--describe", str(path), "--discount", "0.5"]) == 0  # sum_{t < L} 0.5^t = 2 - 0.5^(L - 1)
    out = capsys.readouterr().out.splitlines()
    assert "value at start (gamma 0.5)" in out[1]
    assert out[2].split()[-1] == f"{(2 - 0.5 ** 11 + 2 - 0.5 ** 7) / 2:.1f}" and out[3].split()[-1] == "1.8"
    assert mc.main(["--describe", str(path), "--discount", "1.5"]) == 2
    assert mc.main(["--describe", str(tmp_path / "missing.npz")]) == 2  # one line, no traceback
    assert mc.main(["--paper", "hopper", "ER3", "--local"]) == 2  # a build still needs --out
