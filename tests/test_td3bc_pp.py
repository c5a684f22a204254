"""td3bc_pp.py checked against the paper (GP Eq. 10, CR Eq. 12/14) and an independent TD3+BC."""
import copy
import csv
import glob
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(__file__))
import td3bc_pp as T  # noqa: E402
from helpers import write_dataset  # noqa: E402

FAST = ["--batch-size", "64", "--gp-repeats", "4", "--eval-episodes", "1", "--diag-size", "50"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return str(write_dataset(tmp_path_factory.mktemp("data") / "hopper.npz", n=1500))


# ---------------------------------------------------------------- GP (Eq. 10)
class LinearQ(nn.Module):
    """Q(s, a) = c . a + sum(s) on x = [s, a]: grad_a Q = c everywhere, known in closed form."""

    def __init__(self, c):
        super().__init__()
        self.c = nn.Parameter(torch.tensor(c))

    def forward(self, x):
        s, a = x[:, :-len(self.c)], x[:, -len(self.c):]
        return (a @ self.c + s.sum(-1))[:, None]


class LinearCritic(nn.Module):
    def __init__(self, c1, c2):
        super().__init__()
        self.q1, self.q2 = LinearQ(c1), LinearQ(c2)
        self.c1, self.c2 = self.q1.c, self.q2.c


def test_gp_value_matches_closed_form():
    critic = LinearCritic([3.0, 4.0], [0.6, 0.8])  # norms 5 and 1
    s, a = torch.randn(32, 3), torch.rand(32, 2)
    gp, norms = T.gradient_penalty(critic, s, a, k=1.0)
    assert torch.allclose(norms[0], torch.full((32,), 5.0)) and torch.allclose(norms[1], torch.ones(32))
    assert gp.item() == pytest.approx((5 - 1) ** 2 + 0.0)
    gp_k2, _ = T.gradient_penalty(critic, s, a, k=2.0)
    assert gp_k2.item() == pytest.approx((5 - 2) ** 2)


def test_gp_is_zero_below_k():
    critic = LinearCritic([0.3, 0.4], [0.1, -0.2])
    gp, _ = T.gradient_penalty(critic, torch.randn(8, 3), torch.rand(8, 2), k=1.0)
    assert gp.item() == 0.0


def test_gp_gradient_reaches_critic_parameters():
    critic = LinearCritic([3.0, 4.0], [0.6, 0.8])
    gp, _ = T.gradient_penalty(critic, torch.randn(16, 3), torch.rand(16, 2), k=1.0)
    gp.backward()
    # d/dc relu(|c| - k)^2 = 2 (|c| - k) c / |c|
    assert torch.allclose(critic.c1.grad, 2 * (5 - 1) * torch.tensor([3.0, 4.0]) / 5)
    assert torch.allclose(critic.c2.grad, torch.zeros(2))  # |c2| = k: no penalty, no gradient


def test_gp_on_mlp_critic_matches_separate_gradients():
    torch.manual_seed(0)
    critic = T.Critic(5, 3)
    s, a = torch.randn(64, 5), torch.rand(64, 3) * 2 - 1
    gp, norms = T.gradient_penalty(critic, s, a, k=0.01)
    # independent: each critic's gradient on its own
    ar = a.clone().requires_grad_(True)
    g1 = torch.autograd.grad(critic.q1(torch.cat([s, ar], -1)).sum(), ar)[0].norm(dim=-1)
    g2 = torch.autograd.grad(critic.q2(torch.cat([s, ar], -1)).sum(), ar)[0].norm(dim=-1)
    assert torch.allclose(norms, torch.stack([g1, g2]), atol=1e-6)
    assert gp.item() == pytest.approx((F.relu(g1 - 0.01) ** 2 + F.relu(g2 - 0.01) ** 2).mean().item(), rel=1e-5)
    gp.backward()
    for q in (critic.q1, critic.q2):
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in (q[2].weight, q[4].weight))


def test_gp_random_actions_fill_the_box_with_repeated_states():
    s, a = torch.randn(10, 4), torch.zeros(10, 2)
    s_rep, a_rep = T.gp_pairs("random", s, a, None, repeats=16, max_action=2.0)
    assert s_rep.shape == (160, 4) and a_rep.shape == (160, 2)
    assert torch.equal(s_rep[:10], s) and torch.equal(s_rep[150:], s)
    assert a_rep.min() >= -2.0 and a_rep.max() <= 2.0 and a_rep.min() < -1.0 and a_rep.max() > 1.0


# ---------------------------------------------------------------- CR (Eq. 12)
def test_cr_weights_min_max():
    q = torch.tensor([1.0, 2.0, 3.0, 5.0], requires_grad=True)
    w = T.cr_weights(q)
    assert torch.allclose(w, torch.tensor([0.0, 0.25, 0.5, 1.0]))
    assert not w.requires_grad


def test_cr_weights_range_and_extremes():
    q = torch.randn(256) * 50 + 7
    w = T.cr_weights(q)
    assert w.min() >= 0 and w.max() <= 1
    assert w[q.argmin()] == 0 and w[q.argmax()] == 1


def test_cr_weights_constant_batch_is_one():
    w = T.cr_weights(torch.full((8,), 3.0))
    assert torch.equal(w, torch.ones(8))


def test_cr_weight_multiplies_per_sample_bc_term():
    torch.manual_seed(0)
    actor, critic = T.Actor(3, 2, 1.0), T.Critic(3, 2)
    s, a = torch.randn(4, 3), torch.rand(4, 2) * 2 - 1
    w = torch.tensor([0.0, 1.0, 0.0, 0.0])
    loss, _ = T.actor_loss_fn(actor, critic, s, a, alpha=0.0, w=w)  # alpha 0: BC term only
    assert loss.item() == pytest.approx(((actor(s)[1] - a[1]) ** 2).mean().item() / 4, rel=1e-6)


# ---------------------------------------------------------------- TD3+BC equivalence
def reference_td3bc_step(it, batch, nets, opts, alpha=2.5, discount=0.99, tau=0.005):
    """TD3+BC's train() as in Fujimoto & Gu (2021), written independently of td3bc_pp."""
    actor, critic, actor_t, critic_t = nets
    s, a, r, s2, nd = batch
    with torch.no_grad():
        noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
        a2 = (actor_t(s2) + noise).clamp(-1, 1)
        t1 = critic_t.q1(torch.cat([s2, a2], 1))
        t2 = critic_t.q2(torch.cat([s2, a2], 1))
        y = r[:, None] + nd[:, None] * discount * torch.min(t1, t2)
    c1, c2 = critic.q1(torch.cat([s, a], 1)), critic.q2(torch.cat([s, a], 1))
    critic_loss = F.mse_loss(c1, y) + F.mse_loss(c2, y)
    opts[1].zero_grad()
    critic_loss.backward()
    opts[1].step()
    actor_loss = None
    if it % 2 == 0:
        pi = actor(s)
        q = critic.q1(torch.cat([s, pi], 1))
        lmbda = alpha / q.abs().mean().detach()
        actor_loss = -lmbda * q.mean() + F.mse_loss(pi, a)
        opts[0].zero_grad()
        actor_loss.backward()
        opts[0].step()
        for net, tgt in ((actor, actor_t), (critic, critic_t)):
            for p, tp in zip(net.parameters(), tgt.parameters()):
                tp.data.copy_(tau * p.data + (1 - tau) * tp.data)
    return critic_loss.item(), None if actor_loss is None else actor_loss.item()


def make_nets(seed=0, obs_dim=5, act_dim=3):
    torch.manual_seed(seed)
    actor, critic = T.Actor(obs_dim, act_dim, 1.0), T.Critic(obs_dim, act_dim)
    nets = {"actor": actor, "critic": critic, "actor_t": copy.deepcopy(actor), "critic_t": copy.deepcopy(critic)}
    opts = {"actor": torch.optim.Adam(actor.parameters(), lr=3e-4),
            "critic": torch.optim.Adam(critic.parameters(), lr=3e-4)}
    return nets, opts


def test_gp0_nocr_equals_independent_td3bc():
    args = T.parse_args(["--dataset", "x", "--gp-lambda", "0", "--no-cr"])
    T.resolve_preset(args, "Hopper-v5")
    ours, ours_opt = make_nets()
    ref = copy.deepcopy([ours[k] for k in ("actor", "critic", "actor_t", "critic_t")])
    ref_opt = (torch.optim.Adam(ref[0].parameters(), lr=3e-4), torch.optim.Adam(ref[1].parameters(), lr=3e-4))
    g = torch.Generator().manual_seed(1)
    for it in range(1, 7):
        batch = (torch.randn(32, 5, generator=g), torch.rand(32, 3, generator=g) * 2 - 1,
                 torch.randn(32, generator=g), torch.randn(32, 5, generator=g),
                 (torch.rand(32, generator=g) > 0.1).float())
        torch.manual_seed(100 + it)
        stats = T.update(it, batch, ours, ours_opt, args, 1.0)
        torch.manual_seed(100 + it)
        c_ref, a_ref = reference_td3bc_step(it, batch, ref, ref_opt)
        assert stats["losses/critic"].item() == pytest.approx(c_ref, rel=1e-5)
        if a_ref is not None:
            assert stats["losses/actor"].item() == pytest.approx(a_ref, rel=1e-5)
    for net_a, net_b in zip(ours.values(), ref):
        for p, q in zip(net_a.parameters(), net_b.parameters()):
            assert torch.allclose(p, q, atol=1e-6)


def test_gp_adds_lambda_times_penalty_to_critic_step():
    """With GP on, the critic's gradient is that of MSE + lambda_GP * Eq. 10 on the GP pairs."""
    args = T.parse_args(["--dataset", "x", "--gp-lambda", "3", "--gp-k", "0", "--gp-actions", "dataset",
                         "--gp-every", "1", "--no-cr"])
    T.resolve_preset(args, "Hopper-v5")
    nets, _ = make_nets()
    critic0 = copy.deepcopy(nets["critic"])
    sgd = {"actor": torch.optim.SGD(nets["actor"].parameters(), lr=0.0),
           "critic": torch.optim.SGD(nets["critic"].parameters(), lr=1.0)}
    batch = (torch.randn(16, 5), torch.rand(16, 3) * 2 - 1, torch.randn(16), torch.randn(16, 5), torch.ones(16))
    torch.manual_seed(7)
    T.update(1, batch, nets, sgd, args, 1.0)
    torch.manual_seed(7)
    y = T.td3_target(nets["critic_t"], nets["actor_t"], batch[2], batch[3], batch[4], 0.99, 0.2, 0.5, 1.0)
    q1, q2 = critic0(batch[0], batch[1])
    gp, _ = T.gradient_penalty(critic0, batch[0], batch[1], 0.0)
    (F.mse_loss(q1, y) + F.mse_loss(q2, y) + 3 * gp).backward()
    for p_new, p_old in zip(nets["critic"].parameters(), critic0.parameters()):
        assert torch.allclose(p_new, p_old.detach() - p_old.grad, atol=1e-5)


# ---------------------------------------------------------------- flags and data
def test_paper_preset_and_explicit_override():
    args = T.parse_args(["--dataset", "x", "--preset", "paper"])
    T.resolve_preset(args, "AdroitHandRelocate-v1")
    assert (args.alpha, args.gp_lambda) == (0.02, 0.1)
    args = T.parse_args(["--dataset", "x", "--preset", "paper", "--alpha", "1.0"])
    T.resolve_preset(args, "AdroitHandHammer-v1")
    assert (args.alpha, args.gp_lambda) == (1.0, 1.0)
    args = T.parse_args(["--dataset", "x"])
    T.resolve_preset(args, "Walker2d-v5")
    assert (args.alpha, args.gp_lambda, args.cr) == (2.5, 1.0, True)


def test_split_holds_out_and_top_percent_keeps_highest_rewards():
    n = 1000
    data = {"observations": np.arange(n, dtype=np.float32)[:, None], "actions": np.zeros((n, 1), np.float32),
            "rewards": np.arange(n, dtype=np.float32), "next_observations": np.zeros((n, 1), np.float32),
            "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool), "is_expert": np.arange(n) < 600}
    train, held = T.split_data(data, diag_size=20, top_percent=None, seed=0)
    assert len(held["expert"]["observations"]) == 20 and len(held["nonexpert"]["observations"]) == 20
    held_obs = set(np.concatenate([held[k]["observations"][:, 0] for k in held]).tolist())
    assert held_obs.isdisjoint(train["observations"][:, 0].tolist()) and len(train["rewards"]) == 960
    assert all(o < 600 for o in held["expert"]["observations"][:, 0])
    train, _ = T.split_data(data, diag_size=0, top_percent=30, seed=0)
    assert sorted(train["rewards"].tolist()) == list(range(700, 1000))
    # X = 100 keeps every transition in its order, so %BC on an Expert dataset is BC (the grid runs it once)
    rng = np.random.default_rng(1)
    data["rewards"] = rng.permutation(n).astype(np.float32)
    a, _ = T.split_data(data, diag_size=20, top_percent=100, seed=0)
    b, _ = T.split_data(data, diag_size=20, top_percent=None, seed=0)
    assert all(np.array_equal(a[k], b[k]) for k in b)


def test_algo_names_of_baselines():
    def name(*flags):
        args = T.parse_args(["--dataset", "x", *flags])
        T.resolve_preset(args, "Hopper-v5")
        return T.algo_name(args)
    assert name() == "TD3BC++" and name("--gp-lambda", "0", "--no-cr") == "TD3+BC"
    assert name("--no-cr") == "TD3+BC+GP" and name("--gp-lambda", "0") == "TD3+BC+CR"
    assert name("--alpha", "0", "--gp-lambda", "0", "--no-cr") == "BC"
    assert name("--alpha", "0", "--top-percent", "50") == "%BC"


# ---------------------------------------------------------------- real runs
def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run(dataset, tmp, name, *extra):
    assert T.main(["--dataset", dataset, "--runs-dir", str(tmp), "--run-name", name, *FAST, *extra]) == 0
    return os.path.join(str(tmp), name)


def test_short_real_run_writes_outputs_and_is_reproducible(dataset, tmp_path):
    flags = ["--total-updates", "200", "--eval-every", "100", "--save-every", "100", "--seed", "3"]
    a = run(dataset, tmp_path, "a", *flags)
    rows = read_csv(os.path.join(a, "progress.csv"))
    assert [r["step"] for r in rows] == ["100", "200"]
    for key in T.CSV_FIELDS:
        assert rows[-1][key] != "", key
    assert np.isfinite(float(rows[-1]["eval/normalized_score"]))
    assert float(rows[-1]["losses/gp"]) >= 0 and 0 <= float(rows[-1]["cr/weight_mean"]) <= 1
    config = json.load(open(os.path.join(a, "config.json")))
    assert config["algo"] == "TD3BC++" and config["gp_lambda"] == 1.0 and config["env_id"] == "Hopper-v5"
    # policy.pt: documented format, loads with weights_only=True and acts like the trained actor
    pol = torch.load(os.path.join(a, "policy.pt"), weights_only=True)
    assert pol["format"] == "policy-v1" and pol["output"] == "tanh" and pol["env_id"] == "Hopper-v5"
    net = T.mlp(pol["obs_dim"], pol["act_dim"])
    net.load_state_dict(pol["actor"])
    obs = torch.randn(4, pol["obs_dim"])
    act = pol["max_action"] * torch.tanh(net((obs - pol["obs_mean"]) / pol["obs_std"]))
    assert act.shape == (4, 3) and act.abs().max() <= 1
    q = np.load(os.path.join(a, "q_values.npz"), allow_pickle=False)
    assert q["q_expert"].shape[0] == 2 and q["q_nonexpert"].shape[0] == 2
    # same seed twice: identical CSV
    b = run(dataset, tmp_path, "b", *flags)
    assert open(os.path.join(a, "progress.csv")).read() == open(os.path.join(b, "progress.csv")).read()


def test_interrupted_run_resumes_to_the_same_rows(dataset, tmp_path, monkeypatch):
    flags = ["--total-updates", "200", "--eval-every", "100", "--save-every", "100", "--seed", "3"]
    a = run(dataset, tmp_path, "a", *flags)
    evaluate, calls = T.evaluate, []

    def interrupted(*args, **kwargs):  # Ctrl-C during the second evaluation, after the checkpoint at 100
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return evaluate(*args, **kwargs)
    monkeypatch.setattr(T, "evaluate", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(dataset, tmp_path, "b", *flags)
    monkeypatch.setattr(T, "evaluate", evaluate)
    b = os.path.join(str(tmp_path), "b")
    assert [r["step"] for r in read_csv(os.path.join(b, "progress.csv"))] == ["100"]
    assert not os.path.exists(os.path.join(b, "policy.pt"))
    with open(os.path.join(b, "progress.csv"), "w") as f:
        f.write("damaged")  # --resume writes progress.csv again from the checkpoint's rows
    assert T.main(["--resume", b]) == 0
    assert open(os.path.join(a, "progress.csv")).read() == open(os.path.join(b, "progress.csv")).read()


def test_baseline_runs_bc_and_top_percent(dataset, tmp_path):
    d = run(dataset, tmp_path, "bc", "--total-updates", "20", "--eval-every", "20", "--alpha", "0",
            "--gp-lambda", "0", "--no-cr", "--top-percent", "50")
    rows = read_csv(os.path.join(d, "progress.csv"))
    assert rows[0]["losses/gp"] == "" and float(rows[0]["cr/weight_mean"]) == 1.0
    assert json.load(open(os.path.join(d, "config.json")))["algo"] == "%BC"


# ---------------------------------------------------------------- bad input
def bad(tmp_path, dataset, *flags, match):
    runs = tmp_path / "runs"
    with pytest.raises(T.UsageError, match=match):
        T.main(["--dataset", dataset, "--runs-dir", str(runs), "--run-name", "x", *flags])
    assert not (runs / "x").exists()


@pytest.mark.parametrize("flags,match", [
    (["--batch-size", "0"], "batch-size"), (["--tau", "2"], "tau"), (["--gp-lambda", "-1"], "gp-lambda"),
    (["--discount", "1"], "discount"), (["--top-percent", "0"], "top-percent"), (["--gp-every", "0"], "gp-every"),
    (["--alpha", "nan"], "alpha"), (["--eval-episodes", "0"], "eval-episodes"), (["--total-updates", "0"], "total-updates"),
])
def test_bad_flags(tmp_path, dataset, flags, match):
    bad(tmp_path, dataset, *flags, match=match)


def test_bad_files(tmp_path, dataset):
    bad(tmp_path, str(tmp_path / "missing.npz"), match="No such file")
    (tmp_path / "garbage.npz").write_bytes(b"not a zip file")
    bad(tmp_path, str(tmp_path / "garbage.npz"), match="cannot read")
    good = dict(np.load(dataset, allow_pickle=False))
    cases = {
        "missing key": ({k: v for k, v in good.items() if k != "is_expert"}, "KeyError: 'is_expert'"),
        "dtype": (dict(good, observations=good["observations"].astype(np.float64)), "is float64"),
        "shape": (dict(good, rewards=good["rewards"][:, None]), "shape"),
        "length": (dict(good, terminals=good["terminals"][:-1]), "shape"),
        "nan": (dict(good, rewards=np.where(np.arange(len(good["rewards"])) == 5, np.nan,
                                            good["rewards"]).astype(np.float32)), "NaN"),
        "inf": (dict(good, next_observations=good["next_observations"] * np.float32(np.inf)), "NaN or inf"),
        "action bound": (dict(good, actions=good["actions"] * np.float32(3)), "outside the action"),
        "metadata": (dict(good, metadata=np.array(json.dumps({"format": "other"}))), "format"),
        "metadata json": (dict(good, metadata=np.array("{not json")), "JSON"),
        # JSON that is no object (this once gave td3bc_pp.py a traceback while bear_pp.py said why)
        "metadata list": (dict(good, metadata=np.array(json.dumps([1, 2]))), "metadata '\\[1, 2\\]'"),
        "metadata env": (dict(good, metadata=np.array(json.dumps({**json.loads(str(good["metadata"])),
                                                                 "env_id": "NoSuchEnv-v9"}))), "dataset's env"),
        "metadata dims": (dict(good, metadata=np.array(json.dumps({**json.loads(str(good["metadata"])),
                                                                  "env_id": "Walker2d-v5"}))), "dims"),
    }
    for name, (arrays, match) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.npz"
        np.savez(path, **arrays)
        bad(tmp_path, str(path), match=match)


def test_existing_run_dir_and_missing_resume(tmp_path, dataset):
    (tmp_path / "runs" / "x").mkdir(parents=True)
    with pytest.raises(T.UsageError, match="exists"):
        T.main(["--dataset", dataset, "--runs-dir", str(tmp_path / "runs"), "--run-name", "x"])
    with pytest.raises(T.UsageError, match="not a run folder"):
        T.main(["--resume", str(tmp_path / "nothing")])
    with pytest.raises(T.UsageError, match="Is a directory"):
        T.main(["--dataset", str(tmp_path / "runs"), "--runs-dir", str(tmp_path / "runs")])


@pytest.mark.parametrize("flags", [["--dataset", "no.npz"], ["--batch-size", "abc"], ["--gp-actions", "other"]])
def test_cli_error_is_one_line_exit_2(tmp_path, flags):
    p = subprocess.run([sys.executable, os.path.join(ROOT, "td3bc_pp.py"), *flags],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and p.stderr.startswith("error: ") and "Traceback" not in p.stderr
    assert not (tmp_path / "runs").exists()


def test_damaged_checkpoint_is_a_usage_error(dataset, tmp_path):
    d = run(dataset, tmp_path, "c", "--total-updates", "20", "--eval-every", "20", "--save-every", "10")
    with open(os.path.join(d, "checkpoint.pt"), "wb") as f:
        f.write(b"garbage")
    with pytest.raises(T.UsageError, match="cannot load"):
        T.main(["--resume", d])


# ---------------------------------------------------------------- fast path (--gp-closed-form)
def test_closed_form_action_gradient_equals_autograd():
    torch.manual_seed(0)
    critic = T.Critic(7, 3)
    s, a = torch.randn(128, 7), torch.rand(128, 3) * 2 - 1
    for g_auto, g_closed in zip(T.action_gradients(critic, s, a), T.action_gradients(critic, s, a, True)):
        assert torch.allclose(g_auto, g_closed, atol=1e-6)


def test_closed_form_gp_gives_same_losses_over_100_updates():
    args = T.parse_args(["--dataset", "x", "--gp-every", "2", "--gp-repeats", "4", "--gp-k", "0.05"])
    T.resolve_preset(args, "Hopper-v5")
    losses = []
    for closed in (False, True):
        args.gp_closed_form = closed
        nets, opts = make_nets(obs_dim=11, act_dim=3)
        g = torch.Generator().manual_seed(5)
        torch.manual_seed(5)
        out = []
        for it in range(1, 101):
            batch = (torch.randn(64, 11, generator=g), torch.rand(64, 3, generator=g) * 2 - 1,
                     torch.randn(64, generator=g), torch.randn(64, 11, generator=g), torch.ones(64))
            stats = T.update(it, batch, nets, opts, args, 1.0)
            out.append([stats[k].item() for k in ("losses/critic", "losses/gp", "losses/actor") if k in stats])
        losses.append(out)
    assert any(len(row) == 3 for row in losses[0]) and losses[0][-1][0] > 0
    for row_a, row_b in zip(*losses):
        assert np.allclose(row_a, row_b, rtol=1e-5, atol=1e-5)


def test_gp_closed_form_is_the_default_and_resume_takes_the_checkpoints_flags(dataset, tmp_path, monkeypatch):
    """update() takes the closed form in a new run (--gp-closed-form, still accepted) and double backward with
    --no-gp-closed-form; --resume takes the flags the checkpoint holds (config.json is a record), and a
    checkpoint that lacks one is refused."""
    assert T.parse_args(["--gp-closed-form"]).gp_closed_form and not T.parse_args(["--no-gp-closed-form"]).gp_closed_form
    used, real = [], T.gradient_penalty
    monkeypatch.setattr(T, "gradient_penalty", lambda *a: used.append(a[4]) or real(*a))
    flags = ["--eval-every", "10", "--save-every", "10", "--gp-every", "5"]
    new = run(dataset, tmp_path, "new", "--total-updates", "10", *flags)
    assert used == [True, True] and json.load(open(os.path.join(new, "config.json")))["gp_closed_form"] is True
    used.clear()
    run(dataset, tmp_path, "double", "--total-updates", "5", "--no-gp-closed-form", *flags)
    assert used == [False]
    path, ckpt_path = os.path.join(new, "config.json"), os.path.join(new, "checkpoint.pt")
    recorded = json.load(open(path))
    with open(path, "w") as f:
        json.dump(dict(recorded, gp_closed_form=False), f)  # an edited record changes nothing
    for saved in (False, True):
        ckpt = torch.load(ckpt_path, weights_only=True)
        ckpt["config"] = dict(ckpt["config"], gp_closed_form=saved)
        torch.save(ckpt, ckpt_path)
        used.clear()
        assert T.main(["--resume", new, "--total-updates", str(ckpt["config"]["total_updates"] + 5)]) == 0
        assert used == [saved is True], saved
    ckpt = torch.load(ckpt_path, weights_only=True)
    ckpt["config"].pop("gp_closed_form")
    torch.save(ckpt, ckpt_path)
    with pytest.raises(T.UsageError, match=r"KeyError: 'gp_closed_form'\); it is damaged or from another version"):
        T.main(["--resume", new, "--total-updates", "100"])


def test_state_normalisation_is_td3bc_s(dataset, tmp_path):
    d = run(dataset, tmp_path, "norm", "--total-updates", "10", "--eval-every", "10", "--diag-size", "0")
    pol = torch.load(os.path.join(d, "policy.pt"), weights_only=True)
    obs = np.load(dataset, allow_pickle=False)["observations"]
    assert np.allclose(pol["obs_mean"].numpy(), obs.mean(0), atol=1e-5)
    assert np.allclose(pol["obs_std"].numpy(), obs.std(0) + 1e-3, atol=1e-5)  # numpy: population std


def test_resume_with_more_updates_extends_a_finished_run(dataset, tmp_path):
    flags = ["--eval-every", "50", "--save-every", "50", "--seed", "4"]
    full = run(dataset, tmp_path, "full", "--total-updates", "100", *flags)
    short = run(dataset, tmp_path, "short", "--total-updates", "50", *flags)
    assert T.main(["--resume", short, "--total-updates", "100"]) == 0
    assert open(os.path.join(full, "progress.csv")).read() == open(os.path.join(short, "progress.csv")).read()
    assert json.load(open(os.path.join(short, "config.json")))["total_updates"] == 100



def test_resume_refuses_another_dataset_at_the_same_path(dataset, tmp_path):
    """A rebuild on another CPU can give other arrays at the same path (investigations/long/README.md): --resume
    compares the dataset's metadata (counts, average reward) with the run's and refuses a different one."""
    def write(path, z, meta):  # the two fields make_contaminated.py records
        meta = dict(meta, counts={"total": len(z["rewards"])}, average_reward=float(np.mean(z["rewards"], dtype=np.float64)))
        np.savez(path, **dict(z, metadata=np.array(json.dumps(meta))))

    data, z = str(tmp_path / "data.npz"), dict(np.load(dataset, allow_pickle=False))
    meta = json.loads(str(z.pop("metadata")[()]))
    write(data, z, meta)
    d = run(data, tmp_path, "r", "--total-updates", "20", "--eval-every", "10", "--save-every", "10")
    assert T.main(["--resume", d, "--total-updates", "30"]) == 0  # the same file: continues
    write(data, dict(z, rewards=z["rewards"] + np.float32(0.5)), meta)  # same shape and keys, other rewards
    with pytest.raises(T.UsageError, match="not the dataset this run started with"):
        T.main(["--resume", d, "--total-updates", "40"])

# ---------------------------------------------------------------- the newcomer's path
def test_no_dataset_builds_the_labs_dataset_once_and_reuses_it(tmp_path, monkeypatch, capsys):
    """With no --dataset, the run trains on docs/lab.md Part 1's dataset (hopper ER5), built under data/ by
    make_contaminated.py from the bundled experts the first time, saying so in one line, and reused after
    that (here at 2,000 transitions instead of 50,000, to be quick)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(T, "DEFAULT_DATASET", ("hopper", "ER5", 2000))
    short = [*FAST, "--total-updates", "2", "--eval-every", "2"]
    assert T.main(["--run-name", "first", *short]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == ("no --dataset: building data/hopper-ER5-2k.npz (hopper ER5, 2000 transitions from the bundled "
                      "experts) once; later runs reuse it")
    path = tmp_path / "data" / "hopper-ER5-2k.npz"
    config = json.load(open(tmp_path / "runs" / "first" / "config.json"))
    assert config["dataset"] == "data/hopper-ER5-2k.npz" and config["dataset_metadata"]["setting"] == "expert-random-50"
    assert config["dataset_metadata"]["counts"]["total"] == 2000
    built = path.stat().st_mtime_ns
    assert T.main(["--run-name", "second", *short]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "no --dataset: using data/hopper-ER5-2k.npz, built before"
    assert path.stat().st_mtime_ns == built
    assert T.main(["--resume", "runs/second", "--total-updates", "4"]) == 0  # the recorded path: no new build


def test_a_trainer_copied_alone_says_what_to_pass(tmp_path):
    """Copied without make_contaminated.py beside it, the trainer with no --dataset says in one line to pass one."""
    shutil.copyfile(os.path.join(ROOT, "td3bc_pp.py"), tmp_path / "td3bc_pp.py")
    p = subprocess.run([sys.executable, "td3bc_pp.py"], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and p.stdout == "" and p.stderr.count("\n") == 1, p.stderr
    assert p.stderr.startswith("error: pass --dataset PATH") and "make_contaminated.py" in p.stderr
    assert sorted(os.listdir(tmp_path)) == ["td3bc_pp.py"]


def test_config_json_records_the_machine(dataset, tmp_path):
    """A run repeats exactly only on one machine with one set of versions: config.json says which."""
    import platform
    import gymnasium
    import mujoco
    d = run(dataset, tmp_path, "m", "--total-updates", "2", "--eval-every", "2")
    m = json.load(open(os.path.join(d, "config.json")))["machine"]
    assert m["torch"] == torch.__version__ and m["numpy"] == np.__version__ and m["python"] == platform.python_version()
    assert m["gymnasium"] == gymnasium.__version__ and m["mujoco"] == mujoco.__version__
    assert isinstance(m["cpu"], str) and m["cpu"] and m["gpu"] is None
    if os.path.isfile("/proc/cpuinfo"):
        info = open("/proc/cpuinfo").read()
        assert f"model name\t: {m['cpu']}" in info and m["cpu_avx512"] == (" avx512f" in info)


def test_ctrl_c_saves_a_checkpoint_and_the_resumed_run_equals_an_uninterrupted_one(dataset, tmp_path, monkeypatch):
    """SIGINT during update 30 (no --save-every checkpoint yet): the update finishes, checkpoint.pt
    is written, main() returns 130; --resume then gives the uninterrupted run's progress.csv."""
    import signal
    flags = ["--total-updates", "60", "--eval-every", "20", "--save-every", "0", "--seed", "5"]
    full = run(dataset, tmp_path, "full", *flags)
    update, calls, before = T.update, [], signal.getsignal(signal.SIGINT)

    def interrupted(it, *args, **kwargs):
        calls.append(it)
        if it == 30:
            signal.raise_signal(signal.SIGINT)  # what Ctrl-C sends; the handler only sets a flag
        return update(it, *args, **kwargs)
    monkeypatch.setattr(T, "update", interrupted)
    cut = str(tmp_path / "cut")
    assert T.main(["--dataset", dataset, "--runs-dir", str(tmp_path), "--run-name", "cut", *FAST, *flags]) == 130
    assert calls[-1] == 30 and torch.load(os.path.join(cut, "checkpoint.pt"), weights_only=True)["step"] == 30
    assert signal.getsignal(signal.SIGINT) is before  # handlers restored
    monkeypatch.setattr(T, "update", update)
    assert T.main(["--resume", cut]) == 0
    assert open(os.path.join(full, "progress.csv")).read() == open(os.path.join(cut, "progress.csv")).read()


def test_cli_ctrl_c_prints_one_line_and_exits_130(dataset, tmp_path):
    """The script as a user runs it: SIGINT once its first evaluation line is out (a condition, not a
    time), then one line naming the resume command, exit code 130, no traceback."""
    import signal
    cmd = [sys.executable, os.path.join(ROOT, "td3bc_pp.py"), "--dataset", dataset, "--runs-dir", str(tmp_path),
           "--run-name", "r", *FAST, "--total-updates", "1000000", "--eval-every", "10"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stdout:  # blocks until the run prints; no clock involved
        if line.startswith("update"):
            break
    p.send_signal(signal.SIGINT)
    out, err = p.communicate()
    assert p.returncode == 130, err
    assert "Traceback" not in err and "Traceback" not in out
    assert f"checkpoint saved; continue with: python td3bc_pp.py --resume {tmp_path / 'r'}" in out
    assert os.path.isfile(tmp_path / "r" / "checkpoint.pt")


def test_run_folder_without_checkpoint_restarts_in_place_with_overwrite(dataset, tmp_path):
    base = ["--dataset", dataset, "--runs-dir", str(tmp_path), "--run-name", "x", *FAST, "--total-updates", "10",
            "--eval-every", "10"]
    assert T.main(base + ["--save-every", "0"]) == 0  # a run folder with config.json but no checkpoint.pt
    with pytest.raises(T.UsageError, match="no checkpoint to resume: start it again in place with --overwrite"):
        T.main(base)
    with pytest.raises(T.UsageError, match="has no checkpoint.pt .* --overwrite"):
        T.main(["--resume", str(tmp_path / "x")])
    assert T.main(base + ["--overwrite"]) == 0
    assert read_csv(str(tmp_path / "x" / "progress.csv"))[0]["step"] == "10"
    with pytest.raises(T.UsageError, match="continue it with: python td3bc_pp.py --resume"):
        T.main(base)
    (tmp_path / "plain").mkdir()  # not a run folder: --overwrite must not delete it
    with pytest.raises(T.UsageError, match="not a run folder"):
        T.main(base[:4] + ["--run-name", "plain", "--overwrite"])
    assert (tmp_path / "plain").is_dir()


def test_the_dataset_names_the_env_and_the_reference_scores(tmp_path):
    """The evaluation env and the normalised score's reference scores are the dataset's metadata's: Walker2d
    data with made-up references (0, 1000) scores 100 R / 1000 in Walker2d-v5."""
    data = str(write_dataset(tmp_path / "w.npz", env_id="Walker2d-v5", n=400, ref=(0.0, 1000.0)))
    assert T.main(["--dataset", data, "--runs-dir", str(tmp_path), "--run-name", "w", *FAST, "--total-updates", "4",
                   "--eval-every", "4"]) == 0
    row = read_csv(str(tmp_path / "w" / "progress.csv"))[0]
    assert float(row["eval/normalized_score"]) == pytest.approx(100 * float(row["eval/return"]) / 1000.0)
    assert json.load(open(tmp_path / "w" / "config.json"))["env_id"] == "Walker2d-v5"


# ---------------------------------------------------------------- investigations/: fork.py and episodes.py
def test_fork_py_a_fork_that_changes_nothing_repeats_the_run_and_one_flag_changes_it(dataset, tmp_path):
    """investigations/fork.py (investigations/interventions): a fork continues from the run's own checkpoint (weights,
    optimiser state, RNG), so with no flag changed it repeats the run's progress.csv exactly, and the flag it
    changes is the only difference; a fork that cannot be honest (seed, unknown flag) is refused, nothing written."""
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import fork as FK
    d = run(dataset, tmp_path, "r", "--total-updates", "20", "--eval-every", "10", "--save-every", "20", "--seed", "6")
    at20 = str(tmp_path / "at20.pt")
    shutil.copyfile(os.path.join(d, "checkpoint.pt"), at20)
    assert T.main(["--resume", d, "--total-updates", "40"]) == 0  # the run itself, 20 -> 40
    same = str(tmp_path / "same")
    info = FK.new_fork(d, at20, ["gp_k=1.0"], same, total_updates=40)
    assert info["update"] == 20 and info["changed"] == {"gp_k": [1.0, 1.0]}
    alpha = str(tmp_path / "alpha")
    FK.new_fork(d, at20, ["alpha=0.5"], alpha, total_updates=40)
    cfg = json.load(open(os.path.join(alpha, "config.json")))
    assert cfg["alpha"] == 0.5 and cfg["run_name"] == "alpha" and cfg["total_updates"] == 40 and cfg["seed"] == 6
    for f in (same, alpha):
        assert T.main(["--resume", f]) == 0
    progress = {f: read_csv(os.path.join(f, "progress.csv")) for f in (d, same, alpha)}
    assert progress[same] == progress[d] and [r["step"] for r in progress[d]] == ["10", "20", "30", "40"]
    assert progress[alpha][:2] == progress[d][:2]  # the run's own evaluations up to the fork
    assert progress[alpha][3]["losses/actor"] != progress[d][3]["losses/actor"]  # alpha weighs the actor's Q term
    for bad, match in ((["seed=1"], "cannot change seed"), (["gp_kk=2"], "has no flag gp_kk"),
                       (["gp_k=-1"], "finite number >= 0"), (["cr=yes"], "not a bool")):
        with pytest.raises(T.UsageError, match=match):
            FK.new_fork(d, at20, bad, str(tmp_path / "bad"), total_updates=40)
        assert not os.path.exists(tmp_path / "bad") and not glob.glob(str(tmp_path / "bad.*"))
    with pytest.raises(T.UsageError, match="not past the checkpoint's update 20"):
        FK.new_fork(d, at20, [], str(tmp_path / "bad"), total_updates=20)


def test_top_percent_py_counts_the_rows_the_trainer_keeps():
    """investigations/top_percent.py describes what %BC's cut keeps; its rows must be split_data's (ties in
    file order), and its episode steps must restart after every terminal or timeout."""
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import top_percent as TP
    n, rng = 400, np.random.default_rng(3)
    data = {"observations": np.arange(n, dtype=np.float32)[:, None], "actions": np.zeros((n, 1), np.float32),
            "rewards": rng.integers(0, 5, n).astype(np.float32), "next_observations": np.zeros((n, 1), np.float32),
            "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool), "is_expert": np.arange(n) < 100}
    for x in (10, 37.5, 90):
        train, _ = T.split_data(data, diag_size=0, top_percent=x, seed=0)
        assert np.array_equal(np.flatnonzero(TP.top_rows(data["rewards"], x)), train["observations"][:, 0])
    ends = np.zeros(8, bool)
    ends[2], ends[5] = True, True
    assert TP.episode_steps(ends, np.zeros(8, bool)).tolist() == [0, 1, 2, 0, 1, 2, 0, 1]
    assert TP.episode_steps(np.zeros(8, bool), ends).tolist() == [0, 1, 2, 0, 1, 2, 0, 1]


def test_episodes_py_replays_the_runs_own_evaluation(dataset, tmp_path):
    """investigations/episodes.py looks at where a run's episodes go; it must play the very episodes the run's
    evaluation played (the same actor, state normalisation and env seeds), so its returns are progress.csv's."""
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import episodes as E
    d = run(dataset, tmp_path, "r", "--total-updates", "20", "--eval-every", "20", "--save-every", "20",
            "--eval-episodes", "3")
    with open(os.path.join(d, "progress.csv")) as f:
        logged = list(csv.DictReader(f))[-1]["eval/episode_returns"].split()
    res = E.episodes(d, n=3, at=(0, 2), k=5)
    assert res["update"] == 20 and [f"{e['return']:.1f}" for e in res["episodes"]] == logged
    assert all(0 <= e["expert_share_near"]["0"] <= 1 for e in res["episodes"])
    with pytest.raises(T.UsageError, match="not a td3bc_pp.py run"):
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "config.json").write_text(json.dumps({"algo": "BEAR++"}))
        E.episodes(str(tmp_path / "other"))


def test_episodes_py_expert_steps_hand_over_after_n_steps(dataset, tmp_path):
    """--expert-steps N: the expert acts for each episode's first N steps, the run's actor after them (a
    hand-written loop of the same episodes); N = 0 is the run's own evaluation, N past the end the expert's."""
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import episodes as E
    d = run(dataset, tmp_path, "r", "--total-updates", "20", "--eval-every", "20", "--save-every", "20",
            "--eval-episodes", "2")
    x = run(dataset, tmp_path, "x", "--total-updates", "20", "--eval-every", "20", "--seed", "7")
    expert = os.path.join(x, "policy.pt")  # another policy-v1 file of the same env stands in for the expert
    act_x = E.M.load_policy(expert)[1]  # make_contaminated.load_policy, as episodes.py reads it
    r = E.load_run(d, None)
    for n_expert in (0, 3, 10**6):
        got = E.episodes(d, n=2, at=(), k=1, expert=expert, expert_steps=n_expert)
        assert got["expert_steps"] == n_expert
        for i, e in enumerate(got["episodes"]):
            o, _ = r.env.reset(seed=r.cfg["seed"] + 100 + i)
            ret, ret_policy, t, done = 0.0, 0.0, 0, False
            while not done:
                if t < n_expert:
                    a = act_x(o)
                else:
                    with torch.no_grad():
                        a = r.actor((torch.as_tensor(o, dtype=torch.float32) - r.mean) / r.std).numpy()
                o, rew, term, trunc, _ = r.env.step(a)
                ret, ret_policy, t, done = ret + rew, ret_policy + (rew if t >= n_expert else 0.0), t + 1, term or trunc
            assert (e["return"], e["return_policy_steps"], e["length"]) == (ret, ret_policy, t)
            o, _ = r.env.reset(seed=r.cfg["seed"] + 100 + i)  # the critic's Q1 of both first actions
            z = (torch.as_tensor(o, dtype=torch.float32) - r.mean) / r.std
            with torch.no_grad():
                q1 = [float(r.critic.q1(torch.cat([z, b])).squeeze()) for b in
                      (r.actor(z), torch.as_tensor(act_x(o), dtype=torch.float32))]
            assert e["q1_first_action"] == pytest.approx(dict(policy=q1[0], expert=q1[1]), rel=1e-6)
            if n_expert >= t:
                assert e["gap_to_expert"] is None  # no step of the run's own policy to compare
    with pytest.raises(T.UsageError, match="--expert-steps needs --expert"):
        E.episodes(d, n=1, expert_steps=5)


def test_episodes_py_nearest_data_and_early_share_by_hand():
    sys.path.insert(0, os.path.join(ROOT, "investigations"))
    import episodes as E
    X = np.array([[0, 0], [1, 0], [0, 2], [5, 5]], np.float32)
    share, dist = E.nearest_share(X, np.array([True, False, False, True]), np.array([0.1, 0.0], np.float32), 2)
    assert share == 0.5 and dist == pytest.approx(0.9)  # rows 0 and 1 are nearest; the 2nd lies 0.9 away
    # two episodes, [0, 1, 2] and [10, 11]: episode steps 0, 1, 2, 0, 1; the first two transitions are expert
    data = {"observations": np.array([[0], [1], [2], [10], [11]], np.float32),
            "next_observations": np.array([[1], [2], [3], [11], [12]], np.float32),
            "is_expert": np.array([True, True, False, False, False])}
    assert E.early_expert_share(data, (1, 2, 3)) == ({1: 0.5, 2: 0.5, 3: 0.4},
                                                     {"expert_episodes": 1, "other_episodes": 1, "other_mean_length": 2.0})
    # start_actions: step 0 is row 0 (expert) and row 3 (other); Q1 of a stand-in critic, Q1 = s + 10 a
    # in normalised units (mean 1, std 2), so row 0 gives (0 - 1) / 2 + 10 * 0.5 and row 3 (10 - 1) / 2 - 10
    data["actions"] = np.array([[0.5, 0.0], [9, 9], [9, 9], [-1.0, 0.5], [9, 9]], np.float32)
    critic = lambda s, a: (s[:, 0] + 10 * a[:, 0], None)  # noqa: E731
    got = E.start_actions(data, critic, torch.tensor([1.0]), torch.tensor([2.0]))
    assert got == {"expert": {"transitions": 1, "action_sq": 0.25, "q1": 4.5},
                   "other": {"transitions": 1, "action_sq": 1.25, "q1": -5.5},
                   "mean_action_sq": pytest.approx(0.0625 + 0.0625)}  # mean action (-0.25, 0.25)
