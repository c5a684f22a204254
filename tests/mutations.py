"""Mutation check of the math tests: does a one-line wrong-math edit fail at least one test?

    python tests/mutations.py                 # every mutation, against the reference tests
    python tests/mutations.py -k lagrange     # only mutations whose description contains "lagrange"
    python tests/mutations.py --with-existing # also run tests/test_td3bc_pp.py / test_bear_pp.py
    python tests/mutations.py --list

For each mutation (file, exact old string, new string, description) the project's scripts and
tests are copied to a temporary folder, the old string is replaced there (it must occur exactly
once, or the script stops: the list has to follow the code), and `python -m pytest -q -x` runs
the test files of the mutated script in the copy. A mutation is CAUGHT when a test fails, and
SURVIVED when all pass; the exit code is 1 if any survived. The unmutated copy must pass first.
This file is not a test module (pytest collects test_*.py only) and changes nothing in the repo.
"""
import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TESTS = {"td3bc_pp.py": ["tests/test_reference_td3bc_pp.py"], "bear_pp.py": ["tests/test_reference_bear_pp.py"]}
EXISTING = {"td3bc_pp.py": ["tests/test_td3bc_pp.py"], "bear_pp.py": ["tests/test_bear_pp.py"]}

TD3, BEAR = "td3bc_pp.py", "bear_pp.py"
MUTATIONS = [
    # ---- td3bc_pp.py: TD3 target
    (TD3, "* policy_noise * max_action).clamp(", "* policy_noise).clamp(",
     "target smoothing noise not scaled by max_action"),
    (TD3, ".clamp(-noise_clip * max_action, noise_clip * max_action)", ".clamp(-noise_clip, noise_clip)",
     "target noise clip not scaled by max_action"),
    (TD3, "next_action = (actor_t(s2) + noise).clamp(-max_action, max_action)", "next_action = actor_t(s2) + noise",
     "target action not clipped to the action box"),
    (TD3, "return r + not_done * discount * torch.min(*critic_t(s2, next_action))",
     "return r + discount * torch.min(*critic_t(s2, next_action))",
     "not_done dropped from the target"),
    (TD3, "return r + not_done * discount * torch.min(*critic_t(s2, next_action))",
     "return r + not_done * torch.min(*critic_t(s2, next_action))",
     "discount dropped from the target"),
    (TD3, "return r + not_done * discount * torch.min(*critic_t(s2, next_action))",
     "return r + not_done * discount * torch.max(*critic_t(s2, next_action))",
     "max instead of min of the target critics"),
    (TD3, "return r + not_done * discount * torch.min(*critic_t(s2, next_action))",
     "return r + not_done * discount * critic_t(s2, next_action)[0]",
     "target from Q1' alone"),
    (TD3, "y = td3_target(critic_t, actor_t,", "y = td3_target(critic, actor_t,",
     "TD target from the online critic"),
    (TD3, "y = td3_target(critic_t, actor_t,", "y = td3_target(critic_t, actor,",
     "TD target action from the online actor"),
    (TD3, "td_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)", "td_loss = 2 * F.mse_loss(q1, y)",
     "critic loss trains Q1 only"),
    # ---- td3bc_pp.py: gradient penalty (Eq. 10)
    (TD3, "if args.gp_lambda > 0 and it % args.gp_every == 0:", "if args.gp_lambda > 0:",
     "GP applied every update instead of every N"),
    (TD3, "if args.gp_lambda > 0 and it % args.gp_every == 0:", "if args.gp_lambda > 0 and it % 5 == 0:",
     "GP schedule hard-coded to 5"),
    (TD3, "s = s.repeat(repeats, 1)", "s = s", "GP states not repeated 16x"),
    (TD3, "gradient_penalty(critic, s_gp, a_gp, args.gp_k, args.gp_closed_form)",
     "gradient_penalty(critic, s_gp, a_gp, 0.0, args.gp_closed_form)", "k dropped from update() (k = 0)"),
    (TD3, "gradient_penalty(critic, s_gp, a_gp, args.gp_k, args.gp_closed_form)",
     "gradient_penalty(critic, s_gp, a_gp, 1.0, args.gp_closed_form)", "k hard-coded to its default 1"),
    (TD3, "critic_loss = td_loss + args.gp_lambda * gp", "critic_loss = td_loss + gp",
     "lambda_GP ignored"),
    (TD3, "critic_loss = td_loss + args.gp_lambda * gp", "critic_loss = td_loss",
     "GP computed but never added to the critic loss"),
    (TD3, "return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action",
     "return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1)",
     "GP actions in [-1, 1] instead of the action box"),
    (TD3, "return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action",
     "return s, torch.rand(s.shape[0], a.shape[1], device=s.device) * max_action",
     "GP actions in [0, m] instead of [-m, m]"),
    (TD3, "return F.relu(norms - k).pow(2).sum(0).mean()", "return F.relu(norms - k).pow(2)[0].mean()",
     "GP on Q1 only"),
    (TD3, "return F.relu(norms - k).pow(2).sum(0).mean()", "return F.relu(norms - k).sum(0).mean()",
     "GP hinge not squared"),
    (TD3, "norms = torch.stack([g.norm(dim=-1) for g in", "norms = torch.stack([g.pow(2).sum(-1) for g in",
     "GP on the squared gradient norm"),
    (TD3, "return torch.autograd.grad(q_sum, (a1, a2), create_graph=True)",
     "return torch.autograd.grad(q_sum, (a1, a2), create_graph=False)",
     "GP gradient without create_graph (the penalty trains nothing)"),
    (TD3, "v = (v * mask) @ layer.weight", "v = v @ layer.weight", "closed-form GP: hidden ReLU mask dropped"),
    (TD3, "v = masks[-1].to(x.dtype) @ (", "v = torch.ones_like(masks[-1], dtype=x.dtype) @ (",
     "closed-form GP: last ReLU mask dropped"),
    # ---- td3bc_pp.py: actor with CR (Eq. 12, 14) and targets
    (TD3, "w = cr_weights((q1 + q2) / 2) if args.cr", "w = cr_weights(sum(critic(s, a)) / 2) if args.cr",
     "W computed from the critic after its step"),
    (TD3, "w = cr_weights((q1 + q2) / 2) if args.cr", "w = cr_weights(q1) if args.cr", "W from Q1 alone"),
    (TD3, "w = cr_weights((q1 + q2) / 2) if args.cr", "w = cr_weights(torch.min(q1, q2)) if args.cr",
     "W from min instead of mean of the critics"),
    (TD3, "w = cr_weights((q1 + q2) / 2) if args.cr", "w = cr_weights(sum(critic_t(s, a)) / 2) if args.cr",
     "W from the target critics"),
    (TD3, "(q - q_min) / span.clamp_min(", "(q_max - q) / span.clamp_min(", "W inverted (max - Q)"),
    (TD3, "    q = q.detach()\n    q_min, q_max", "    q_min, q_max", "W not detached"),
    (TD3, "lmbda = alpha / q.abs().mean().detach().clamp_min(1e-8)", "lmbda = alpha / q.abs().mean().clamp_min(1e-8)",
     "lambda not detached"),
    (TD3, "lmbda = alpha / q.abs().mean().detach().clamp_min(1e-8)",
     "lmbda = alpha / q.mean().detach().abs().clamp_min(1e-8)", "lambda from |mean Q| instead of mean |Q|"),
    (TD3, "q = critic.q1(torch.cat([s, pi], -1)).squeeze(-1)", "q = critic.q2(torch.cat([s, pi], -1)).squeeze(-1)",
     "actor maximises Q2 instead of Q1"),
    (TD3, "bc = (pi - a).pow(2).mean(-1)", "bc = (pi - a).pow(2).sum(-1)", "BC term summed over action dims"),
    (TD3, "return -lmbda * q.mean() + (w * bc).mean(), bc.mean()", "return -lmbda * q.mean() + bc.mean(), bc.mean()",
     "W not applied to the BC term"),
    (TD3, "if it % args.policy_freq == 0:", "if True:", "policy_freq ignored"),
    (TD3, "p_t.lerp_(p, tau)", "p_t.lerp_(p, 1 - tau)", "tau applied inversely"),
    (TD3, "soft_update(actor_t, actor, args.tau)", "pass  # target actor never updated",
     "target actor never updated"),
    # ---- bear_pp.py: behaviour VAE
    (BEAR, "return F.mse_loss(recon, a) + 0.5 * kl", "return F.mse_loss(recon, a) + kl",
     "VAE KL weight 1 instead of 0.5"),
    (BEAR, "kl = -0.5 * (1 + std.pow(2).log() - mean.pow(2) - std.pow(2)).mean()",
     "kl = -0.5 * (1 + std.log() - mean.pow(2) - std.pow(2)).mean()", "VAE KL with log sd instead of log var"),
    (BEAR, "std = log_std.clamp(-4, 15).exp()", "std = log_std.exp()", "VAE encoder log-std not clipped"),
    (BEAR, "device=s.device).clamp(-0.5, 0.5))", "device=s.device))", "VAE sampling z not clipped to +-0.5"),
    # ---- bear_pp.py: target and critic loss
    (BEAR, "y = bear_target(critic_t, actor,", "y = bear_target(critic, actor,", "TD target from the online critic"),
    (BEAR, "(mix * torch.min(q1, q2) + (1 - mix) * torch.max(q1, q2))",
     "((1 - mix) * torch.min(q1, q2) + mix * torch.max(q1, q2))", "target mix 0.75 <-> 0.25 swapped"),
    (BEAR, "(mix * torch.min(q1, q2) + (1 - mix) * torch.max(q1, q2)).max(1).values",
     "(mix * torch.min(q1, q2) + (1 - mix) * torch.max(q1, q2)).mean(1)", "mean instead of max over target samples"),
    (BEAR, "return r + not_done * discount * (mix", "return r + discount * (mix", "not_done dropped from the target"),
    (BEAR, "return r + not_done * discount * (mix", "return r + not_done * (mix", "discount dropped from the target"),
    (BEAR, "u = mean.unsqueeze(-2) + log_std.clamp(-5, 2).exp().unsqueeze(-2) * eps",
     "u = mean.unsqueeze(-2) + log_std.exp().unsqueeze(-2) * eps", "actor log-std not clipped to [-5, 2]"),
    (BEAR, "td_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)", "td_loss = 2 * F.mse_loss(q1, y)",
     "critic loss trains Q1 only"),
    # ---- bear_pp.py: gradient penalty (Eq. 10)
    (BEAR, "critic_loss = td_loss + args.gp_lambda * gp", "critic_loss = td_loss",
     "GP computed but never added to the critic loss"),
    (BEAR, "critic_loss = td_loss + args.gp_lambda * gp", "critic_loss = td_loss + gp", "lambda_GP ignored"),
    (BEAR, "if args.gp_lambda > 0 and it % args.gp_every == 0:", "if args.gp_lambda > 0:",
     "GP applied every update instead of every N"),
    (BEAR, "s = s.repeat(repeats, 1)", "s = s", "GP states not repeated 16x"),
    (BEAR, "gradient_penalty(critic, s_gp, a_gp, args.gp_k, args.gp_closed_form)",
     "gradient_penalty(critic, s_gp, a_gp, 0.0, args.gp_closed_form)", "k dropped from update() (k = 0)"),
    (BEAR, "return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1) * max_action",
     "return s, (torch.rand(s.shape[0], a.shape[1], device=s.device) * 2 - 1)",
     "GP actions in [-1, 1] instead of the action box"),
    (BEAR, "v = (v * mask) @ layer.weight", "v = v @ layer.weight", "closed-form GP: hidden ReLU mask dropped"),
    # ---- bear_pp.py: MMD (Eq. 5) and CR (Eq. 12, 13)
    (BEAR, "divergence = mmd(pi_u, beta_u, args.kernel, args.mmd_sigma)",
     "divergence = mmd(pi_actions, beta_actions, args.kernel, args.mmd_sigma)", "MMD on post-tanh samples"),
    (BEAR, "return torch.exp(-dist / (2 * sigma)).mean((1, 2))", "return torch.exp(-dist / 2).mean((1, 2))",
     "MMD kernel sigma ignored"),
    (BEAR, "return torch.exp(-dist / (2 * sigma)).mean((1, 2))",
     "return torch.exp(-dist / (2 * sigma ** 2)).mean((1, 2))",
     "MMD kernel with sigma squared"),
    (BEAR, 'dist = diff.abs().sum(-1) if kernel == "laplacian" else diff.pow(2).sum(-1)', "dist = diff.pow(2).sum(-1)",
     "laplacian kernel uses the squared distance"),
    (BEAR, 'dist = diff.abs().sum(-1) if kernel == "laplacian" else diff.pow(2).sum(-1)', "dist = diff.abs().sum(-1)",
     "gaussian kernel uses the L1 distance"),
    (BEAR, "- 2 * mean_kernel(x, y) + 1e-6).sqrt()", "- mean_kernel(x, y) + 1e-6).sqrt()",
     "MMD cross term without the factor 2"),
    (BEAR, "- 2 * mean_kernel(x, y) + 1e-6).sqrt()", "- 2 * mean_kernel(x, y) + 1e-6)", "MMD squared (no sqrt)"),
    (BEAR, "w = cr_weights(behaviour_q(critic, s, beta_actions))",
     "w = cr_weights(behaviour_q(critic_t, s, beta_actions))",
     "W from the target critics"),
    (BEAR, "w = cr_weights(behaviour_q(critic, s, beta_actions))",
     "w = cr_weights(behaviour_q(critic, s, a.unsqueeze(1)))",
     "W at the dataset action instead of beta(s)"),
    (BEAR, "return (q1 + q2).mean(-1) / 2", "return q1.mean(-1)", "W from Q1 alone"),
    (BEAR, "(q - q_min) / span.clamp_min(", "(q_max - q) / span.clamp_min(", "W inverted (max - Q)"),
    (BEAR, "weighted = w * divergence", "weighted = divergence", "W not applied to the MMD"),
    # ---- bear_pp.py: actor loss and warm-up
    (BEAR, "warmup = it <= args.warmup_steps", "warmup = it < args.warmup_steps", "warm-up condition off by one"),
    (BEAR, "warmup = it <= args.warmup_steps", "warmup = False", "warm-up ignored"),
    (BEAR, "actor_loss = actor_loss - torch.min(*critic(s, pi_actions[:, 0])).mean()",
     "actor_loss = actor_loss - critic(s, pi_actions[:, 0])[0].mean()", "actor maximises Q1 instead of min(Q1, Q2)"),
    (BEAR, "actor_loss = actor_loss - torch.min(*critic(s, pi_actions[:, 0])).mean()",
     "actor_loss = actor_loss - torch.min(*critic_t(s, pi_actions[:, 0])).mean()",
     "actor Q term from the target critics"),
    (BEAR, "actor_loss = (alpha * (weighted - args.epsilon)).mean()",
     "actor_loss = (alpha * weighted).mean() - args.epsilon",
     "epsilon outside the alpha factor (loss value)"),
    (BEAR, "actor_loss.backward(inputs=list(actor.parameters()))", "actor_loss.backward()",
     "the actor's Q term also trains the critic"),
    # ---- bear_pp.py: Lagrange multiplier and targets
    (BEAR, "lagrange_step(log_alpha, opts[\"alpha\"], constraint, args.epsilon)",
     "lagrange_step(log_alpha, opts[\"alpha\"], divergence.mean(), args.epsilon)",
     "Lagrange step fed the unweighted MMD instead of E[W MMD]"),
    (BEAR, "(-(log_alpha.exp() * (constraint.detach() - epsilon))).backward()",
     "(-(log_alpha.exp() * constraint.detach())).backward()", "Lagrange step without epsilon"),
    (BEAR, "(-(log_alpha.exp() * (constraint.detach() - epsilon))).backward()",
     "(log_alpha.exp() * (constraint.detach() - epsilon)).backward()", "Lagrange step sign flipped"),
    (BEAR, "(-(log_alpha.exp() * (constraint.detach() - epsilon))).backward()",
     "(-(log_alpha * (constraint.detach() - epsilon))).backward()", "Lagrange term on log alpha instead of alpha"),
    (BEAR, "log_alpha.clamp_(-5.0, 10.0)", "log_alpha.clamp_(-5.0, 11.0)", "log alpha upper clip moved"),
    (BEAR, "log_alpha.clamp_(-5.0, 10.0)", "log_alpha.clamp_(-6.0, 10.0)", "log alpha lower clip moved"),
    (BEAR, "soft_update(critic_t, critic, args.tau)", "soft_update(critic_t, critic, 1 - args.tau)",
     "tau applied inversely"),
    # ---- bear_pp.py: the CR options and rlkit's initialisation (docs/bear.md)
    (BEAR, "if not args.cr or (warmup and args.cr_warmup == \"off\"):", "if not args.cr:",
     "--cr-warmup off ignored (W applied during the warm-up)"),
    (BEAR, "w = cr_weights((q1 + q2) / 2)", "w = cr_weights(q1)", "--cr-action dataset: W from Q1 alone"),
    (BEAR, "elif args.cr_action == \"behaviour\":", "elif True:", "--cr-action dataset ignored"),
    (BEAR, "layer.bias.fill_(0.1)", "layer.bias.fill_(0.0)", "rlkit init: hidden biases 0 instead of 0.1"),
    (BEAR, "bound = 1.0 / math.sqrt(layer.weight.shape[0])", "bound = 1.0 / math.sqrt(layer.weight.shape[1])",
     "rlkit init: fan from the input width instead of rlkit's size(0)"),
    (BEAR, "for net, bound in ((actor.net, 1e-3),", "for net, bound in ((actor.net, 3e-3),",
     "rlkit init: actor's last layer +-3e-3 instead of 1e-3"),
    # ---- bear_pp.py: the VAE keeps PyTorch's default init under --init rlkit, as rlkit's VAEPolicy
    (BEAR, "for net, bound in ((actor.net, 1e-3), (critic.q1, 3e-3), (critic.q2, 3e-3)):",
     "for net, bound in ((actor.net, 1e-3), (critic.q1, 3e-3), (critic.q2, 3e-3), (vae.encoder, 3e-3),\n"
     "                           (vae.decoder, 3e-3)):",
     "rlkit init: the VAE given rlkit's Mlp init (fanin_init, biases 0.1, +-3e-3) instead of PyTorch's default"),
    (BEAR, "for net, bound in ((actor.net, 1e-3), (critic.q1, 3e-3), (critic.q2, 3e-3)):",
     "for net, bound in ((actor.net, 1e-3),):", "rlkit init: the critics left at PyTorch's default init"),
]

IGNORE = shutil.ignore_patterns(".git", "runs", "data", "docs", "experts", "benchmarks", "__pycache__",
                                ".pytest_cache", ".benchmarks", "*.pyc")


def read_checked(path, old):
    """The file's text; stops the script unless `old` occurs in it exactly once."""
    with open(path) as f:
        text = f.read()
    count = text.count(old)
    if count != 1:
        raise SystemExit(f"mutations.py: the old string occurs {count} times in {os.path.basename(path)} "
                         f"(must be exactly once); update the mutation list to the code:\n    {old!r}")
    return text


def apply(path, old, new):
    text = read_checked(path, old)
    with open(path, "w") as f:
        f.write(text.replace(old, new))


def run_tests(workdir, files, timeout):
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-rfE", "--tb=line", *files]
    try:
        proc = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, "timeout"
    out = proc.stdout + proc.stderr
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", out, re.M)
    if failed:
        why = re.search(r"^E\s+(.+)$", out, re.M)  # the first line of the first failure's message
        return proc.returncode, f"{failed[0].split('/')[-1]}: {why.group(1).strip()[:150] if why else ''}"
    return proc.returncode, out.strip().splitlines()[-1] if out.strip() else ""


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-k", default=None, help="only mutations whose description or file contains this (case-insensitive; "
                                            "several alternatives separated by |)")
    p.add_argument("--with-existing", action="store_true", help="also run tests/test_td3bc_pp.py or test_bear_pp.py")
    p.add_argument("--list", action="store_true", help="list the mutations and exit")
    p.add_argument("--timeout", type=int, default=900, help="seconds per pytest run")
    args = p.parse_args()
    keys = None if args.k is None else args.k.lower().split("|")
    chosen = [m for m in MUTATIONS if keys is None or any(k in (m[0] + " " + m[3]).lower() for k in keys)]
    if args.list:
        for i, (file, old, new, desc) in enumerate(chosen, 1):
            print(f"{i:3d} {file:12s} {desc}\n      - {old!r}\n      + {new!r}")
        return 0
    tmp = tempfile.mkdtemp(prefix="mutations-")
    work = os.path.join(tmp, "repo")
    shutil.copytree(ROOT, work, ignore=IGNORE)
    for file, old, _, _ in chosen:  # every old string must match before anything runs
        read_checked(os.path.join(work, file), old)
    files_of = {f: TESTS[f] + (EXISTING[f] if args.with_existing else []) for f in TESTS}
    t_start = time.time()
    try:
        for file in sorted({m[0] for m in chosen}):
            rc, info = run_tests(work, files_of[file], args.timeout)
            if rc != 0:
                print(f"the unmutated {file} fails its tests ({info}); fix that first", file=sys.stderr)
                return 2
        print(f"baseline: the unmutated scripts pass "
              f"{', '.join(sum((files_of[f] for f in sorted({m[0] for m in chosen})), []))}\n")
        survived, rows = [], []
        for i, (file, old, new, desc) in enumerate(chosen, 1):
            original = os.path.join(work, file)
            backup = original + ".orig"
            shutil.copy2(original, backup)
            t0 = time.time()
            try:
                apply(original, old, new)
                rc, info = run_tests(work, files_of[file], args.timeout)
            finally:
                shutil.move(backup, original)
            caught = rc != 0
            status = "CAUGHT" if caught else "SURVIVED"
            if rc not in (0, 1):
                status += f" (pytest rc {rc})"
            rows.append((file, desc, status, info))
            if not caught:
                survived.append(desc)
            print(f"{i:3d} {status:8s} {file:12s} {desc}\n        by {info}  ({time.time() - t0:.0f} s)", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\n{len(rows) - len(survived)}/{len(rows)} mutations caught in {time.time() - t_start:.0f} s")
    if survived:
        print("SURVIVED (strengthen the tests):\n  " + "\n  ".join(survived))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
