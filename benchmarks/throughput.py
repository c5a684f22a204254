"""Updates per second of td3bc_pp.py and bear_pp.py, with FLOPs and the fraction of the matmul peak.

    python benchmarks/throughput.py                       # CPU, 1 thread (and CUDA when present)
    python benchmarks/throughput.py --modes td3bc td3bc_pp --repeats 3 --updates 50

Each mode builds the script's networks and optimisers as its main() does and calls its own
`update` and `accumulate` exactly as its main loop does: a synthetic dataset of walker2d dims
(17 obs, 6 act), 1M transitions by default, lives on the device, indices are drawn there, and the
update needs no host sync. BEAR is timed after its warm-up (the actor loss with the Q term).
Timing is after warm-up updates, the median of several repeats. Output: a table, then one JSON
line per mode. tests/test_throughput.py runs it with a few updates, so it keeps working.

    python benchmarks/throughput.py --modes bear bear_pp_closed --profile --updates 100

--profile instead runs PyTorch's profiler over the updates and splits each mode's operator time into
the parts of the update, told apart by their input shapes (docs/performance.md, "Where a BEAR update
spends its time").
"""
import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import bear_pp  # noqa: E402
import td3bc_pp  # noqa: E402

OBS, ACT, B = 17, 6, 256
# mode -> (script, extra flags)
MODES = {
    "td3bc": (td3bc_pp, ["--gp-lambda", "0", "--no-cr"]),
    "td3bc_pp": (td3bc_pp, ["--no-gp-closed-form"]),
    "td3bc_pp_closed": (td3bc_pp, ["--gp-closed-form"]),
    "bear": (bear_pp, ["--gp-lambda", "0", "--no-cr"]),
    "bear_pp": (bear_pp, ["--no-gp-closed-form"]),
    "bear_pp_closed": (bear_pp, ["--gp-closed-form"]),
}


def macs(sizes):
    """Multiply-accumulates of one forward pass of an MLP with these layer sizes, per sample."""
    return sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))


def flops_per_update(mode, args):
    """FLOPs from the layer sizes (2 per MAC; a backward pass costs 2 forwards). Elementwise work is
    left out, so the achieved GFLOP/s is a lower bound."""
    critic, actor = macs([OBS + ACT, 256, 256, 1]), macs([OBS, 256, 256, ACT])
    if mode.startswith("td3bc"):
        f = B * (actor + 2 * critic)                          # target: pi'(s'), Q1', Q2'
        f += B * 2 * critic * 3                               # critic forward + backward
        f += B * (actor + critic) * 3 / args.policy_freq      # actor loss through Q1
    else:
        vae_enc, vae_dec = macs([OBS + ACT, 750, 750, 2 * 2 * ACT]), macs([OBS + 2 * ACT, 750, 750, ACT])
        gauss = macs([OBS, 256, 256, 2 * ACT])  # one actor pass per state gives all its samples
        f = B * (vae_enc + vae_dec) * 3                       # VAE forward + backward
        f += B * gauss + 10 * B * 2 * critic                  # target: 10 samples at s'
        f += B * 2 * critic * 3                               # critic forward + backward
        f += 4 * B * vae_dec                                  # MMD: 4 behaviour samples per state
        f += B * gauss * 3 + B * 2 * critic * 3               # actor loss: samples, min(Q1, Q2), backward
        if args.cr:
            f += 4 * B * 2 * critic                           # W: both critics at the 4 behaviour samples
    if args.gp_lambda > 0:
        pairs = B * (args.gp_repeats if args.gp_actions == "random" else 1)
        # Double backward: forward, input gradient (one forward's worth) and its backward (two),
        # 4 forwards per critic and pair. The closed form needs 3: the forward for the masks, the
        # mask-times-weights product and one weight-gradient product (see relu_mlp_input_grad).
        f += pairs * 2 * critic * (3 if args.gp_closed_form else 4) / args.gp_every
    return 2 * f


def matmul_peak(device, n=2048, reps=10):
    a, b = torch.randn(n, n, device=device), torch.randn(n, n, device=device)
    best = float("inf")
    for _ in range(reps):
        sync(device)
        t = time.perf_counter()
        a @ b
        sync(device)
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def cpu_name():
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def make_trainer(mode, device, size):
    """(flags, run): the script's networks and optimisers, built as its main() builds them, and
    run(it0, k), which does updates it0 .. it0 + k - 1 on a synthetic dataset of `size` transitions
    and returns the metrics accumulated over them."""
    mod, flags = MODES[mode]
    args = mod.parse_args(["--dataset", "synthetic", *flags])
    mod.resolve_preset(args, "Walker2d-v5")
    g = torch.Generator(device="cpu").manual_seed(0)
    data = (torch.randn(size, OBS, generator=g), torch.rand(size, ACT, generator=g) * 2 - 1,
            torch.randn(size, generator=g), torch.randn(size, OBS, generator=g), torch.ones(size))
    data = tuple(x.to(device) for x in data)
    if mod is td3bc_pp:
        actor, critic = mod.Actor(OBS, ACT, 1.0).to(device), mod.Critic(OBS, ACT).to(device)
        actor_t, critic_t = mod.Actor(OBS, ACT, 1.0).to(device), mod.Critic(OBS, ACT).to(device)
        actor_t.load_state_dict(actor.state_dict())
        critic_t.load_state_dict(critic.state_dict())
        nets = {"actor": actor, "critic": critic, "actor_t": actor_t, "critic_t": critic_t}
        opts = {"actor": torch.optim.Adam(actor.parameters(), lr=args.lr_actor),
                "critic": torch.optim.Adam(critic.parameters(), lr=args.lr_critic)}

        def update(it, batch):
            return mod.update(it, batch, nets, opts, args, 1.0)
    else:
        nets, log_alpha = mod.make_nets(OBS, ACT, 1.0, args.init, device)
        opts = {"actor": torch.optim.Adam(nets["actor"].parameters(), lr=args.lr_actor),
                "critic": torch.optim.Adam(nets["critic"].parameters(), lr=args.lr_critic),
                "vae": torch.optim.Adam(nets["vae"].parameters(), lr=args.lr_vae),
                "alpha": torch.optim.Adam([log_alpha], lr=args.lr_alpha)}

        def update(it, batch):  # numbered after the warm-up, so the actor loss includes the Q term
            return mod.update(it + args.warmup_steps, batch, nets, opts, log_alpha, args, 1.0)

    def run(it0, k):
        stats = {}
        for it in range(it0, it0 + k):
            idx = torch.randint(0, size, (B,), device=device)
            mod.accumulate(stats, update(it, tuple(x[idx] for x in data)))
        return stats
    return args, run


def bench(mode, device, updates, repeats, warmup, size):
    """(updates per second, FLOPs per update, the metric names the timed updates logged)."""
    args, run = make_trainer(mode, device, size)
    run(1, warmup)
    times, it, logged = [], warmup + 1, set()
    for _ in range(repeats):
        sync(device)
        t = time.perf_counter()
        stats = run(it, updates)
        sync(device)
        times.append(time.perf_counter() - t)
        logged |= {k for k in stats if not k.startswith("n/")}
        it += updates
    return updates / statistics.median(times), flops_per_update(mode, args), sorted(logged)


def part_of(shapes, args):
    """The part of the update an operator belongs to, from its input shapes: rows of B x mmd_samples (MMD
    samples), B x target_samples (target), B x gp_repeats (GP pairs); width 750: the VAE."""
    dims = [tuple(s) for s in shapes if isinstance(s, (list, tuple)) and len(s)]
    rows = {d[0] for d in dims if len(d) == 2} | {d[0] * d[1] for d in dims if len(d) == 3}
    vae, mmd = any(750 in d for d in dims), B * getattr(args, "mmd_samples", 0)
    if vae:
        return "VAE samples for the MMD (no gradient)" if mmd in rows else "VAE step on the batch"
    if B * getattr(args, "target_samples", 0) in rows:
        return "target: both target critics at the actor's samples of s'"
    if args.gp_lambda > 0 and B * args.gp_repeats in rows and args.gp_repeats > 1:
        return "GP at the random actions"
    if mmd in rows and any(len(d) > 1 and d[-1] in (256, OBS + ACT) for d in dims):
        return "W: both critics at the behaviour samples"
    return "the rest: critic and actor losses at the batch, elementwise work"


def profile_parts(mode, device, updates, warmup, size):
    """{part: share of the operators' self time} over `updates` updates, and the milliseconds per update
    (under the profiler, so above the untimed rate)."""
    from torch.profiler import profile
    args, run = make_trainer(mode, device, size)
    run(1, warmup)
    with profile(record_shapes=True) as prof:
        run(warmup + 1, updates)
    parts = {}
    for e in prof.key_averages(group_by_input_shape=True):
        if e.key.startswith("Optimizer."):  # the wrappers; their arithmetic is in the parts above
            part = "Adam's step and zero_grad wrappers"
        else:
            part = part_of(e.input_shapes, args)
        parts[part] = parts.get(part, 0.0) + e.self_cpu_time_total
    total = sum(parts.values())
    return {k: v / total for k, v in sorted(parts.items(), key=lambda kv: -kv[1])}, total / 1e3 / updates


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", type=str, default="auto", choices=["auto", "cpu", "cuda"],
                   help="auto: CPU, and CUDA too when present")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    p.add_argument("--updates", type=int, default=100, help="updates per timed repeat")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--dataset-size", type=int, default=1_000_000, help="synthetic transitions on the device")
    p.add_argument("--profile", action="store_true", help="split each mode's CPU time into the update's parts")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.profile:
        out = {}
        for mode in args.modes:
            shares, ms = profile_parts(mode, torch.device("cpu"), args.updates, args.warmup, args.dataset_size)
            print(f"{mode}: {ms:.1f} ms of operator time per update (profiled, {cpu_name()}, "
                  f"{torch.get_num_threads()} thread(s))")
            for part, share in shares.items():
                print(f"  {100 * share:5.1f} %  {part}")
            out[mode] = shares
        return out
    devices = [torch.device("cpu")] if args.device in ("auto", "cpu") else []
    if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()):
        devices.append(torch.device("cuda"))
    results = []
    for device in devices:
        peak = matmul_peak(device)
        hw = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_name()
        for mode in args.modes:
            ups, flops, logged = bench(mode, device, args.updates, args.repeats, args.warmup, args.dataset_size)
            results.append({"mode": mode, "device": device.type, "hardware": hw, "updates_per_s": round(ups, 2),
                            "gflop_per_update": round(flops / 1e9, 3), "gflops": round(ups * flops / 1e9, 2),
                            "peak_gflops": round(peak, 2), "fraction_of_peak": round(ups * flops / 1e9 / peak, 3),
                            "threads": torch.get_num_threads(), "torch": torch.__version__, "logged": logged})
    base = {r["device"]: r["updates_per_s"] for r in results if r["mode"] == "td3bc"}
    print(f"{'mode':<17}{'device':<8}{'upd/s':>9}{'GFLOP/upd':>11}{'GFLOP/s':>9}{'peak':>8}{'of peak':>9}"
          f"{'time vs td3bc':>15}")
    for r in results:
        ratio = base[r["device"]] / r["updates_per_s"] if r["device"] in base else math.nan
        r["time_ratio_vs_td3bc"] = round(ratio, 3)
        print(f"{r['mode']:<17}{r['device']:<8}{r['updates_per_s']:>9.1f}{r['gflop_per_update']:>11.3f}"
              f"{r['gflops']:>9.1f}{r['peak_gflops']:>8.1f}{100 * r['fraction_of_peak']:>8.0f}%{ratio:>15.2f}")
    for r in results:
        print(json.dumps({k: v for k, v in r.items() if k != "logged"}))
    return results


if __name__ == "__main__":
    main()
