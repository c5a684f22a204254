"""Data semantics and the evaluation protocol, around the update, in both trainers: on a small dataset
built for the purpose by make_contaminated.py from two HDF5 files in D4RL's layout, with episodes that
end in terminals and in time limits, every transition recognisable by its action. Each trainer runs
once with its update(), split_data(), diagnostics() and env watched; the tests read what they saw:
which transitions trained, with which targets, how the networks started, which env seeds the
evaluation used, and what the progress rows say. Wrong edits these tests catch: tests/mutations.py."""
import copy
import csv
import json
import math
import os
import sys

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import bear_pp as B  # noqa: E402
import make_contaminated as MC  # noqa: E402
import td3bc_pp as T  # noqa: E402

TRAINERS = pytest.mark.parametrize("module", [T, B], ids=["td3bc_pp", "bear_pp"])
SEED, REF = 3, (10.0, 1010.0)  # the dataset's own reference scores, unlike any D4RL task's
FLAGS = ["--batch-size", "64", "--total-updates", "8", "--eval-every", "4", "--eval-episodes", "2", "--diag-size",
         "50", "--seed", str(SEED), "--save-every", "8", "--gp-repeats", "2", "--lr-actor", "1e-3",
         "--lr-critic", "2e-3"]
OWN_FLAGS = {T: [], B: ["--eval-samples", "4", "--warmup-steps", "4", "--lr-vae", "5e-4", "--lr-alpha", "4e-3"]}
# D4RL's reference scores (d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE of the tasks' v0 datasets)
D4RL_REFS = {"hopper": (-20.272305, 3234.3), "halfcheetah": (-280.178953, 12135.0), "walker2d": (1.629008, 4592.3),
             "door": (-56.512833, 2880.5693087298737), "hammer": (-274.856578, 12794.134825156867),
             "pen": (96.262799, 3076.8331017826877), "relocate": (-6.425911, 4233.877797728884)}


def d4rl_file(path, episodes, seed):
    """A Hopper HDF5 file in D4RL's v2 layout: episodes (length, 'terminal' | 'timeout'), no
    next_observations; obs[:, 0] is the row number, actions and rewards random and distinct."""
    rng = np.random.default_rng(seed)
    n = sum(length for length, _ in episodes)
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    obs[:, 0] = np.arange(n)
    terminals, timeouts, end = np.zeros(n, bool), np.zeros(n, bool), -1
    for length, kind in episodes:
        end += length
        (terminals if kind == "terminal" else timeouts)[end] = True
    with h5py.File(path, "w") as f:
        f["observations"], f["actions"] = obs, rng.uniform(-0.9, 0.9, (n, 3)).astype(np.float32)
        f["rewards"], f["terminals"], f["timeouts"] = rng.uniform(-1, 2, n).astype(np.float32), terminals, timeouts
    return path


def read_h5(path):
    with h5py.File(path) as f:
        return {k: f[k][()] for k in f}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """make_contaminated.py's expert-random mix of the two files (ratio 0.4), with its metadata's
    reference scores set to REF (a user's dataset may carry its own, as a Minari dataset does)."""
    tmp = tmp_path_factory.mktemp("data")
    expert = d4rl_file(tmp / "hopper_expert.hdf5", [(40, "terminal"), (25, "timeout"), (50, "terminal"),
                                                    (35, "timeout")], seed=1)
    random = d4rl_file(tmp / "hopper_random.hdf5", [(30, "terminal"), (20, "timeout"), (45, "timeout")], seed=2)
    out = str(tmp / "mix.npz")
    assert MC.main(["--expert", f"d4rl:{expert}", "--non-expert", f"d4rl:{random}", "--ratio", "0.4",
                    "--out", out]) == 0
    with np.load(out, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("metadata")))
    meta["ref_min_score"], meta["ref_max_score"] = REF
    np.savez(out, **arrays, metadata=np.array(json.dumps(meta)))
    return {"path": out, "arrays": arrays, "raw": {"expert": read_h5(expert), "random": read_h5(random)},
            "tmp": tmp}


class SeedRecorder(gym.Wrapper):
    def __init__(self, env, seeds):
        super().__init__(env)
        self.seeds = seeds

    def reset(self, *, seed=None, options=None):
        self.seeds.append(seed)
        return self.env.reset(seed=seed, options=options)


def watched_run(module, dataset, name, extra=()):
    """One run of `module` on the dataset, watching update() (every batch, and the networks and
    optimisers before update 1), split_data(), diagnostics() and the evaluation env's resets."""
    seen = {"batches": [], "resets": [], "held_diag": None}
    update, split, diagnostics, make_env = module.update, module.split_data, module.diagnostics, module.make_env

    def watch_update(it, batch, nets, opts, *rest):
        if it == 1:
            seen["nets"] = {k: copy.deepcopy(v.state_dict()) for k, v in nets.items()}
            seen["opts"] = {k: (o.param_groups[0]["lr"], [id(p) for p in o.param_groups[0]["params"]], len(o.state))
                            for k, o in opts.items()}
            seen["param_ids"] = {k: [id(p) for p in v.parameters()] for k, v in nets.items()}
            seen["log_alpha"] = rest[0].detach().clone() if module is B else None
        seen["batches"].append([t.detach().clone() for t in batch])
        return update(it, batch, nets, opts, *rest)

    def watch_split(*args, **kwargs):
        seen["split"] = split(*args, **kwargs)
        return seen["split"]

    def watch_diagnostics(actor, critic, held):
        seen["held_diag"] = seen["held_diag"] or {k: {n: t.clone() for n, t in v.items()} for k, v in held.items()}
        return diagnostics(actor, critic, held)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(module, "update", watch_update)
        mp.setattr(module, "split_data", watch_split)
        mp.setattr(module, "diagnostics", watch_diagnostics)
        mp.setattr(module, "make_env", lambda data, meta: (lambda env, high: (SeedRecorder(env, seen["resets"]), high))(
            *make_env(data, meta)))
        runs = str(dataset["tmp"] / "runs")
        assert module.main(["--dataset", dataset["path"], "--runs-dir", runs, "--run-name", name, *FLAGS,
                            *OWN_FLAGS[module], *extra]) == 0
    seen["dir"] = os.path.join(runs, name)
    with open(os.path.join(seen["dir"], "progress.csv")) as f:
        seen["rows"] = list(csv.DictReader(f))
    seen["policy"] = torch.load(os.path.join(seen["dir"], "policy.pt"), weights_only=True)
    return seen


@pytest.fixture(scope="module")
def runs(dataset):
    return {module: watched_run(module, dataset, f"{module.__name__}-watched") for module in (T, B)}


def row_of(arrays):
    """{action tuple: dataset row}: every action of the dataset is distinct, so it names its row."""
    index = {tuple(a): i for i, a in enumerate(arrays["actions"].tolist())}
    assert len(index) == len(arrays["actions"])
    return index


def rows_in(actions, index):
    return [index[tuple(a)] for a in actions.tolist()]


# ---------------------------------------------------------------- terminals and timeouts
def test_d4rl_rule_keeps_terminal_rows_and_drops_time_limit_rows(dataset):
    """Pins D4RL's rule in make_contaminated.py: terminal rows stay, time-limit rows go (else targets cross episodes).

    make_contaminated.py's D4RL rule (qlearning_dataset): a terminal row stays a transition marked
    terminal (its next state is real); a time-limit row is dropped (its next row is another episode's
    reset) and the row before it is marked a timeout, as is the cut where the two sources meet."""
    a, raw = dataset["arrays"], dataset["raw"]
    n_expert = int(a["is_expert"].sum())
    for part, rows in (("expert", slice(0, n_expert)), ("random", slice(n_expert, None))):
        r = raw[part]
        src = a["observations"][rows, 0].astype(int)  # the file row of each transition
        assert np.array_equal(a["next_observations"][rows], r["observations"][src + 1])
        assert np.array_equal(a["actions"][rows], r["actions"][src])
        assert np.array_equal(a["terminals"][rows], r["terminals"][src])
        assert not r["timeouts"][src].any()  # time-limit rows are no transitions
        timeout_rows = np.flatnonzero(r["timeouts"]) - 1  # the last real step of each timed-out episode
        kept = timeout_rows[timeout_rows <= src[-1]]
        assert set(kept) <= set(src[a["timeouts"][rows]]) and a["timeouts"][rows][-1]  # and the cut at its end
    assert a["terminals"].sum() == 2 and not (a["terminals"] & a["timeouts"]).any()


@TRAINERS
def test_terminals_stop_bootstrapping_and_timeouts_do_not(module, dataset, runs):
    """Pins not_done = 1 - terminal in both trainers: a timeout bootstraps, else a time limit reads as a death.

    Every trained transition reaches the target as (s, a, r, s', 1 - terminal): a terminal has
    not_done 0, a timeout (time limit, or a cut between sources) has not_done 1 and bootstraps from its
    real next state; rewards unscaled, s and s' normalised alike (TD3+BC's not_done = 1 - terminals)."""
    a, seen = dataset["arrays"], runs[module]
    index, mean, std = row_of(a), seen["policy"]["obs_mean"], seen["policy"]["obs_std"]
    kinds = set()
    for s, act, r, s2, not_done in seen["batches"]:
        rows = rows_in(act, index)
        assert torch.equal(not_done, torch.as_tensor(1.0 - a["terminals"][rows].astype(np.float32)))
        assert torch.equal(r, torch.as_tensor(a["rewards"][rows]))
        assert torch.allclose(s, (torch.as_tensor(a["observations"][rows]) - mean) / std, atol=1e-6)
        assert torch.allclose(s2, (torch.as_tensor(a["next_observations"][rows]) - mean) / std, atol=1e-6)
        kinds |= {"terminal" for i in rows if a["terminals"][i]} | {"timeout" for i in rows if a["timeouts"][i]}
    assert kinds == {"terminal", "timeout"}  # both kinds were trained on


# ---------------------------------------------------------------- which transitions train
@TRAINERS
def test_held_out_transitions_never_train_and_are_the_diagnostics(module, dataset, runs):
    """Pins the hold-out: diag/ transitions never train, else the diagnostics measure training data.

    The diag/ metrics use held-out transitions, min(--diag-size, a tenth) of each class, drawn from
    that class; no batch ever holds one; every other transition is in the training set."""
    a, seen = dataset["arrays"], runs[module]
    index = row_of(a)
    train, held = seen["split"]
    train_rows = set(rows_in(train["actions"], index))
    held_rows = {k: rows_in(v["actions"], index) for k, v in held.items()}
    for name, label in (("expert", True), ("nonexpert", False)):
        n_class = int((a["is_expert"] == label).sum())
        assert len(set(held_rows[name])) == min(50, n_class // 10) > 0
        assert all(a["is_expert"][i] == label for i in held_rows[name])
        diag = seen["held_diag"][name]  # what diagnostics() got: the same transitions
        assert rows_in(diag["actions"], index) == held_rows[name]
    all_held = set(held_rows["expert"]) | set(held_rows["nonexpert"])
    assert train_rows.isdisjoint(all_held) and train_rows | all_held == set(range(len(a["rewards"])))
    trained = {i for batch in seen["batches"] for i in rows_in(batch[1], index)}
    assert trained <= train_rows


def test_state_normalisation_uses_the_training_transitions_only(dataset, runs):
    """Pins TD3+BC's state statistics to the training transitions, the ones the networks see.

    TD3+BC's normalisation statistics (mean, population std + 1e-3) come from the training set,
    after the hold-out, not from the whole file."""
    seen = runs[T]
    obs = seen["split"][0]["observations"]
    assert np.allclose(seen["policy"]["obs_mean"].numpy(), obs.mean(0), atol=1e-6)
    assert np.allclose(seen["policy"]["obs_std"].numpy(), obs.std(0) + 1e-3, atol=1e-6)
    assert not np.allclose(obs.mean(0), dataset["arrays"]["observations"].mean(0), atol=1e-6)  # the test can fail


def test_top_percent_trains_on_the_highest_reward_transitions(dataset):
    """Pins %BC's selection (paper Sec. 6.1): the round(X %) highest-reward transitions, no others.

    %BC / %TD3+BC (paper Sec. 6.1): after the hold-out, the round(X %) transitions of highest
    immediate reward, and only those, are trained on."""
    a = dataset["arrays"]
    seen = watched_run(T, dataset, "top", ["--top-percent", "33", "--alpha", "0", "--gp-lambda", "0", "--no-cr"])
    index = row_of(a)
    train, held = seen["split"]
    held_rows = {i for v in held.values() for i in rows_in(v["actions"], index)}
    rest = [i for i in range(len(a["rewards"])) if i not in held_rows]
    n_top = round(len(rest) * 0.33)
    assert n_top != math.floor(len(rest) * 0.33)  # 33 % of this set is not a whole number: rounding matters
    top = sorted(rest, key=lambda i: -a["rewards"][i])[:n_top]
    assert sorted(rows_in(train["actions"], index)) == sorted(top)
    assert {i for batch in seen["batches"] for i in rows_in(batch[1], index)} <= set(top)


# ---------------------------------------------------------------- the networks at update 0
@TRAINERS
def test_networks_at_update_0(module, runs):
    """Pins the networks at update 0 (seeded, targets = online, one Adam each), else a seed names another run.

    Before update 1: the networks are the ones the script builds right after torch.manual_seed(seed)
    (so a seed fixes them), each target network equals its online network, each Adam has its own
    flag's learning rate, its own network's parameters and no state yet; BEAR's log alpha is 0."""
    seen = runs[module]
    torch.manual_seed(SEED)
    if module is T:
        actor, critic = T.Actor(11, 3, 1.0), T.Critic(11, 3)
        expected = {"actor": actor.state_dict(), "critic": critic.state_dict(), "actor_t": actor.state_dict(),
                    "critic_t": critic.state_dict()}
        lrs = {"actor": 1e-3, "critic": 2e-3}
    else:
        nets, _ = B.make_nets(11, 3, 1.0, "rlkit", torch.device("cpu"))  # rlkit's init: test_reference_bear_pp.py
        expected = {k: v.state_dict() for k, v in nets.items()}
        expected["critic_t"] = expected["critic"]
        assert torch.equal(seen["log_alpha"], torch.zeros(()))
        lrs = {"actor": 1e-3, "critic": 2e-3, "vae": 5e-4, "alpha": 4e-3}
    assert set(seen["nets"]) == set(expected)
    for name, state in expected.items():
        for key, value in state.items():
            assert torch.equal(seen["nets"][name][key], value), (name, key)
    for name, (lr, params, n_state) in seen["opts"].items():
        assert lr == lrs[name] and n_state == 0, name
        if name != "alpha":
            assert params == seen["param_ids"][name], name


# ---------------------------------------------------------------- evaluation
@TRAINERS
def test_evaluation_episode_i_starts_from_env_seed_seed_plus_100_plus_i(module, runs):
    """Pins the evaluation's env seeds, seed + 100 + i every time, so evaluations differ only by the policy.

    Every evaluation plays --eval-episodes episodes from env seeds seed + 100 + i (TD3+BC seeds its
    evaluation env with seed + 100), the same at every evaluation; nothing else resets the env."""
    assert runs[module]["resets"] == [SEED + 100, SEED + 101] * 2


@TRAINERS
def test_evaluating_leaves_the_training_unchanged(module, dataset, runs):
    """Pins that evaluating draws nothing from the training's RNG, so --eval-every cannot change a run.

    Evaluation and diagnostics draw no random numbers from the training's stream (BEAR samples its
    evaluation actions from a generator seeded per episode): a run that evaluates half as often ends
    with the same networks."""
    seen = runs[module]
    runs_dir = str(dataset["tmp"] / "runs")
    other = f"{module.__name__}-fewer-evals"
    assert module.main(["--dataset", dataset["path"], "--runs-dir", runs_dir, "--run-name", other, *FLAGS,
                        *OWN_FLAGS[module], "--eval-every", "8"]) == 0
    a = torch.load(os.path.join(seen["dir"], "checkpoint.pt"), weights_only=True)
    b = torch.load(os.path.join(runs_dir, other, "checkpoint.pt"), weights_only=True)
    for name in seen["nets"]:
        for key in a[name]:
            assert torch.equal(a[name][key], b[name][key]), (name, key)


def test_td3bc_evaluation_replays_from_policy_file(runs):
    """Pins the evaluation to policy.pt acting deterministically, so anyone can replay a logged return.

    The last evaluation is the final actor (policy.pt) acting deterministically on normalised
    states in Hopper-v5 from env seeds seed + 100 + i; its returns are the sums of the rewards, their
    mean and population std are eval/return and eval/return_std."""
    seen = runs[T]
    pol, row = seen["policy"], seen["rows"][-1]
    net = T.mlp(pol["obs_dim"], pol["act_dim"])
    net.load_state_dict(pol["actor"])
    env, returns = gym.make("Hopper-v5"), []
    for i in range(2):
        obs, _ = env.reset(seed=SEED + 100 + i)
        done, ret = False, 0.0
        while not done:
            with torch.no_grad():
                s = (torch.as_tensor(obs, dtype=torch.float32) - pol["obs_mean"]) / pol["obs_std"]
                action = (pol["max_action"] * torch.tanh(net(s))).numpy()
            obs, reward, terminated, truncated, _ = env.step(action)
            ret, done = ret + float(reward), terminated or truncated
        returns.append(ret)
    assert row["eval/episode_returns"] == " ".join(f"{r:.1f}" for r in returns)
    assert float(row["eval/return"]) == pytest.approx(np.mean(returns), rel=1e-12)
    assert float(row["eval/return_std"]) == pytest.approx(np.std(returns), rel=1e-9, abs=1e-9)


@TRAINERS
def test_normalised_score_uses_the_datasets_reference_scores(module, runs):
    """Pins the normalised score, 100 (R - min) / (max - min) with the dataset's own reference scores.

    eval/normalized_score = 100 (R - min) / (max - min) of the mean return R, with the reference
    scores the dataset's metadata gives (here 10 and 1010, no D4RL task's); R is the mean of the
    episode returns and eval/return_std their population std."""
    for row in runs[module]["rows"]:
        returns = [float(r) for r in row["eval/episode_returns"].split()]
        ret = float(row["eval/return"])
        assert float(row["eval/normalized_score"]) == pytest.approx(100 * (ret - REF[0]) / (REF[1] - REF[0]), rel=1e-12)
        assert ret == pytest.approx(np.mean(returns), abs=0.05)
        assert float(row["eval/return_std"]) == pytest.approx(np.std(returns), abs=0.05)


def test_d4rl_reference_scores_agree_with_d4rl():
    """Pins D4RL's reference scores, which make_contaminated.py writes into every dataset (the trainers score
    with the dataset's), to D4RL's, so scores compare with the paper's."""
    assert {t: (task.ref_min, task.ref_max) for t, task in MC.TASKS.items()} == D4RL_REFS
