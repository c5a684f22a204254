"""Smoke test of benchmarks/throughput.py (docs/performance.md takes its figures from it): every mode
builds the trainer as its main() does and runs the script's own update(), so a change of the
update() or network signatures fails here instead of in the benchmark. A few updates on a tiny
synthetic dataset; no assertion on time. Run: pytest tests/test_throughput.py"""
import importlib.util
import math
import os

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_benchmark():
    spec = importlib.util.spec_from_file_location("throughput", os.path.join(ROOT, "benchmarks", "throughput.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_throughput_runs_every_mode_through_the_scripts_update():
    """All six modes (TD3+BC, TD3BC++ and BEAR-QL, BEAR++ with double-backward and closed-form GP)
    run 5 updates each, so the GP step (every 5th update) is among them: the GP modes log the
    penalty, the others do not; BEAR modes log the MMD and alpha; the FLOP model counts the GP and
    the closed form's cheaper GP (3 instead of 4 forwards' worth per critic and pair)."""
    throughput, threads = load_benchmark(), torch.get_num_threads()
    try:
        results = throughput.main(["--device", "cpu", "--updates", "5", "--repeats", "1", "--warmup", "0",
                                   "--dataset-size", "512"])
    finally:
        torch.set_num_threads(threads)
    by_mode = {r["mode"]: r for r in results}
    assert sorted(by_mode) == sorted(throughput.MODES)
    for mode, r in by_mode.items():
        assert r["updates_per_s"] > 0 and math.isfinite(r["updates_per_s"]), mode
        gp = mode.endswith(("_pp", "_pp_closed"))
        assert ("losses/gp" in r["logged"]) == gp, (mode, r["logged"])
        assert ("bear/mmd" in r["logged"]) == mode.startswith("bear"), (mode, r["logged"])
        assert "losses/critic" in r["logged"] and "losses/actor" in r["logged"], (mode, r["logged"])
    for family in ("td3bc", "bear"):
        plain, pp, closed = (by_mode[family + suffix]["gflop_per_update"] for suffix in ("", "_pp", "_pp_closed"))
        assert plain < closed < pp, (family, plain, closed, pp)


def test_profile_splits_each_update_into_its_parts():
    """--profile (docs/performance.md, "Where a BEAR update spends its time") assigns every operator to a
    part of the update by its input shapes: the VAE's parts only in BEAR modes, the GP only where
    lambda_GP > 0, W only where CR weighs the MMD at the behaviour samples; the shares sum to 1."""
    throughput, threads = load_benchmark(), torch.get_num_threads()
    try:
        out = throughput.main(["--modes", "td3bc", "td3bc_pp_closed", "bear", "bear_pp_closed", "--profile",
                               "--updates", "5", "--warmup", "0", "--dataset-size", "512"])
    finally:
        torch.set_num_threads(threads)
    vae = {"VAE step on the batch", "VAE samples for the MMD (no gradient)"}
    gp, w = "GP at the random actions", "W: both critics at the behaviour samples"
    target = "target: both target critics at the actor's samples of s'"
    for mode, shares in out.items():
        assert math.isclose(sum(shares.values()), 1.0), mode
        assert all(v >= 0 for v in shares.values()), mode
        parts = {k for k, v in shares.items() if v > 0}
        assert (vae <= parts) == mode.startswith("bear") and (target in parts) == mode.startswith("bear"), (mode, parts)
        assert (gp in parts) == mode.endswith("_pp_closed"), (mode, parts)
        assert (w in parts) == (mode == "bear_pp_closed"), (mode, parts)
