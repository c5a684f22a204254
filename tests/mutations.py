"""Mutation check of the math tests: does a one-line wrong-math edit fail at least one test?

    python tests/mutations.py                 # every mutation, against the reference tests
    python tests/mutations.py -k lagrange     # only mutations whose description contains "lagrange"
    python tests/mutations.py --with-existing # also run tests/test_td3bc_pp.py / test_bear_pp.py
    python tests/mutations.py --list

For each mutation (file, exact old string, new string, description[, tests]) the project's scripts,
tests and docs/*.md are copied to a temporary folder, the old string is replaced there (it must
occur exactly once, or the script stops: the list has to follow the code), and `python -m pytest
-q -x` runs, in the copy, the mutation's own tests (a tuple of test files or node ids, the tests
written to catch it) or else the test files of the mutated script (TESTS). A mutation is CAUGHT
when a test fails, and SURVIVED when all pass; the exit code is 1 if any survived. The unmutated
copy must pass the same tests first. This file is not a test module (pytest collects test_*.py
only) and changes nothing in the repo.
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

# Around the update: defaults, data semantics and protocol, run folders; each mutation names the test that catches it.
MC = "make_contaminated.py"
DEFAULTS = ("tests/test_defaults.py",)
PROTOCOL, FOLDERS = "tests/test_data_protocol.py", "tests/test_run_folders.py"
TERMINALS = (PROTOCOL + "::test_terminals_stop_bootstrapping_and_timeouts_do_not",)
D4RL_RULE = (PROTOCOL + "::test_d4rl_rule_keeps_terminal_rows_and_drops_time_limit_rows",)
HELD_OUT = (PROTOCOL + "::test_held_out_transitions_never_train_and_are_the_diagnostics",)
NORM_STATS = (PROTOCOL + "::test_state_normalisation_uses_the_training_transitions_only",)
TOP_PERCENT = (PROTOCOL + "::test_top_percent_trains_on_the_highest_reward_transitions",)
UPDATE_0 = (PROTOCOL + "::test_networks_at_update_0",)
EVAL_SEEDS = (PROTOCOL + "::test_evaluation_episode_i_starts_from_env_seed_seed_plus_100_plus_i",)
EVAL_RNG = (PROTOCOL + "::test_evaluating_leaves_the_training_unchanged",)
EVAL_REPLAY = (PROTOCOL + "::test_td3bc_evaluation_replays_from_policy_file",)
SCORE = (PROTOCOL + "::test_normalised_score_uses_the_datasets_reference_scores",)
REF_SCORES = (PROTOCOL + "::test_d4rl_reference_scores_agree_with_d4rl",)
RESUME_FLAGS = (FOLDERS + "::test_resume_takes_its_flags_from_the_checkpoint_and_writes_config_json_again",)
CHECKPOINT = (FOLDERS + "::test_damaged_checkpoint_is_refused_and_nothing_changes",)
PROGRESS = (FOLDERS + "::test_progress_csv_is_written_again_from_the_checkpoint",)
UNWRITABLE = (FOLDERS + "::test_unwritable_runs_dir_is_one_line",)
QUOTED = (FOLDERS + "::test_printed_commands_survive_a_path_with_a_space_and_a_quote",)
QUOTED_MC = (FOLDERS + "::test_make_contaminated_commands_survive_a_path_with_a_space",)
LIVE = (FOLDERS + "::test_a_folder_a_live_process_writes_is_left_alone",)
ACTIONS = (FOLDERS + "::test_actions_far_outside_the_box_are_refused_like_the_trainers_refuse_them",)
NEWCOMER = ("tests/test_td3bc_pp.py::test_no_dataset_builds_the_labs_dataset_once_and_reuses_it",)
MACHINE = ("tests/test_td3bc_pp.py::test_config_json_records_the_machine",)
MUTATIONS += [
    # ---- defaults (tests/test_defaults.py): a default that drifts from docs/td3bc_pp.md or docs/bear.md
    (TD3, 'g.add_argument("--tau", type=float, default=0.005)', 'g.add_argument("--tau", type=float, default=0.01)',
     "default tau 0.01 instead of TD3+BC's 0.005", DEFAULTS),
    (TD3, 'g.add_argument("--gp-every", type=int, default=5,', 'g.add_argument("--gp-every", type=int, default=4,',
     "default GP period 4 instead of the paper's N = 5", DEFAULTS),
    (TD3, "alpha, gp_lambda = 2.5, 1.0", "alpha, gp_lambda = 2.5, 0.1",
     "unset lambda_GP resolves to relocate's 0.1", DEFAULTS),
    (TD3, "args.total_updates = 1_000_000 if args.total_updates is None", "args.total_updates = 100_000 if "
     "args.total_updates is None", "default length 100k instead of the paper's 1M updates", DEFAULTS),
    (TD3, '"door": (0.5, 1.0)', '"door": (0.2, 1.0)', "--preset paper: door alpha 0.2 (hammer's) instead of 0.5",
     DEFAULTS),
    (TD3, 'g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=True)',
     'g.add_argument("--normalize-states", action=argparse.BooleanOptionalAction, default=False)',
     "state normalisation off by default", DEFAULTS),
    (TD3, 'g.add_argument("--eval-episodes", type=int, default=10)', 'g.add_argument("--eval-episodes", type=int, '
     'default=5)', "5 evaluation episodes instead of the paper's 10", DEFAULTS),
    (BEAR, 'g.add_argument("--lr-actor", type=float, default=1e-4)', 'g.add_argument("--lr-actor", type=float, '
     'default=3e-4)', "BEAR actor learning rate 3e-4 (the critics') instead of rlkit's 1e-4", DEFAULTS),
    (BEAR, 'g.add_argument("--warmup-steps", type=int, default=40_000,', 'g.add_argument("--warmup-steps", type=int, '
     'default=10_000,', "BEAR warm-up 10k instead of rlkit's 40k", DEFAULTS),
    (BEAR, 'g.add_argument("--eval-samples", type=int, default=100,', 'g.add_argument("--eval-samples", type=int, '
     'default=10,', "BEAR evaluation samples 10 (rlkit's class default) instead of the launcher's 100", DEFAULTS),
    (BEAR, 'g.add_argument("--mmd-samples", type=int, default=4,', 'g.add_argument("--mmd-samples", type=int, '
     'default=5,', "BEAR MMD samples 5 (the original BEAR code's) instead of rlkit's 4", DEFAULTS),
    (BEAR, 'kernel, sigma, gp_lambda = "laplacian", 20.0, 1.0', 'kernel, sigma, gp_lambda = "gaussian", 20.0, 1.0',
     "unset kernel resolves to gaussian", DEFAULTS),
    (BEAR, 'g.add_argument("--init", type=str, default="rlkit",', 'g.add_argument("--init", type=str, '
     'default="torch",', "BEAR init PyTorch's instead of rlkit's by default", DEFAULTS),
    (BEAR, '"door": ("gaussian", 50.0, 1.0)', '"door": ("gaussian", 20.0, 1.0)',
     "--preset paper: door sigma 20 instead of the launcher's 50", DEFAULTS),
    # ---- data semantics (tests/test_data_protocol.py): terminals, timeouts and the D4RL rule
    (TD3, 'ND = 1.0 - torch.as_tensor(train["terminals"], device=device)',
     'ND = 1.0 - torch.as_tensor(train["terminals"] | train["timeouts"], device=device)',
     "timeouts stop bootstrapping like terminals", TERMINALS),
    (BEAR, 'ND = 1.0 - torch.as_tensor(train["terminals"], device=device)',
     'ND = 1.0 - torch.as_tensor(train["terminals"] | train["timeouts"], device=device)',
     "timeouts stop bootstrapping like terminals", TERMINALS),
    (TD3, 'S, S2 = norm(train["observations"]), norm(train["next_observations"])',
     'S, S2 = norm(train["observations"]), norm(np.roll(train["observations"], -1, 0))',
     "next state taken from the next row", TERMINALS),
    (BEAR, 'S, S2 = norm(train["observations"]), norm(train["next_observations"])',
     'S, S2 = norm(train["observations"]), norm(np.roll(train["observations"], -1, 0))',
     "next state taken from the next row", TERMINALS),
    (MC, "keep = ~np.asarray(timeouts).reshape(-1).astype(bool)[: n - 1]",
     "keep = ~(np.asarray(timeouts).reshape(-1).astype(bool) | terminals)[: n - 1]",
     "D4RL rule drops terminal rows like time-limit rows", D4RL_RULE),
    (MC, "keep = ~np.asarray(timeouts).reshape(-1).astype(bool)[: n - 1]", "keep = np.ones(n - 1, dtype=bool)",
     "D4RL rule keeps time-limit rows", D4RL_RULE),
    (MC, '"terminals": done, "timeouts": stops & ~done}', '"terminals": done | stops, "timeouts": stops & ~done}',
     "D4RL rule marks a cut terminal", D4RL_RULE),
    # ---- which transitions train (tests/test_data_protocol.py)
    (TD3, "        keep[idx] = False\n", "", "held-out transitions trained on too",
     HELD_OUT),
    (BEAR, "        keep[idx] = False\n", "", "held-out transitions trained on too",
     HELD_OUT),
    (TD3, '("nonexpert", ~data["is_expert"])', '("nonexpert", data["is_expert"])',
     "non-expert diagnostics held out from the expert transitions",
     HELD_OUT),
    (BEAR, "size=min(diag_size, len(idx) // 10)", "size=min(diag_size, len(idx) // 5)",
     "a fifth of each class held out instead of a tenth",
     HELD_OUT),
    (TD3, 'obs = torch.as_tensor(train["observations"], device=device)',
     'obs = torch.as_tensor(run.data["observations"], device=device)',
     "normalisation statistics from the whole file, held-out rows included",
     NORM_STATS),
    (TD3, "train, held = split_data(run.data, args.diag_size, args.top_percent, args.seed)",
     "train, held = split_data(run.data, args.diag_size, None, args.seed)", "--top-percent ignored",
     TOP_PERCENT),
    (TD3, 'n_top = max(1, int(round(len(train["rewards"]) * top_percent / 100)))',
     'n_top = max(1, int(len(train["rewards"]) * top_percent / 100))', "%BC count truncated instead of rounded",
     TOP_PERCENT),
    (TD3, 'top = np.sort(np.argsort(-train["rewards"], kind="stable")[:n_top])',
     'top = np.sort(np.argsort(train["rewards"], kind="stable")[:n_top])', "%BC keeps the lowest rewards",
     TOP_PERCENT),
    # ---- the networks at update 0 (tests/test_data_protocol.py)
    (TD3, "    torch.manual_seed(args.seed)\n", "    torch.manual_seed(0)\n", "networks seeded with 0, not --seed",
     UPDATE_0),
    (BEAR, "    torch.manual_seed(args.seed)\n", "    torch.manual_seed(0)\n", "networks seeded with 0, not --seed",
     UPDATE_0),
    (TD3, "    actor_t.load_state_dict(actor.state_dict())\n", "", "target actor starts at other random weights",
     UPDATE_0),
    (TD3, "    critic_t.load_state_dict(critic.state_dict())\n", "", "target critic starts at other random weights",
     UPDATE_0),
    (BEAR, "    critic_t.load_state_dict(critic.state_dict())\n", "", "target critic starts at other random weights",
     UPDATE_0),
    (TD3, '"critic": torch.optim.Adam(critic.parameters(), lr=args.lr_critic)}',
     '"critic": torch.optim.Adam(critic.parameters(), lr=args.lr_actor)}', "critic Adam takes --lr-actor",
     UPDATE_0),
    (BEAR, '"vae": torch.optim.Adam(nets["vae"].parameters(), lr=args.lr_vae)',
     '"vae": torch.optim.Adam(nets["vae"].parameters(), lr=args.lr_critic)', "VAE Adam takes --lr-critic",
     UPDATE_0),
    (BEAR, "return nets, nn.Parameter(torch.zeros((), device=device))",
     "return nets, nn.Parameter(torch.ones((), device=device))", "log alpha starts at 1 (alpha = e)",
     UPDATE_0),
    # ---- evaluation and the normalised score (tests/test_data_protocol.py)
    (TD3, "returns = evaluate(actor, run.env, args.eval_episodes, args.seed + 100,",
     "returns = evaluate(actor, run.env, args.eval_episodes, args.seed,", "evaluation env seeds without the + 100",
     EVAL_SEEDS),
    (TD3, "obs, _ = env.reset(seed=seed + i)", "obs, _ = env.reset(seed=seed) if i == 0 else env.reset()",
     "only the first evaluation episode seeded",
     EVAL_SEEDS),
    (BEAR, "returns = evaluate(actor, critic, run.env, args.eval_episodes, args.seed + 100,",
     "returns = evaluate(actor, critic, run.env, args.eval_episodes, args.seed + 1000,",
     "evaluation env seeds seed + 1000", EVAL_SEEDS),
    (BEAR, "candidates = actor.sample(s, n_samples, generator)[0]", "candidates = actor.sample(s, n_samples)[0]",
     "evaluation samples drawn from the training's random stream",
     EVAL_RNG),
    (TD3, "s = (torch.as_tensor(obs, dtype=torch.float32, device=device) - obs_mean) / obs_std",
     "s = torch.as_tensor(obs, dtype=torch.float32, device=device)", "evaluation acts on unnormalised states",
     EVAL_REPLAY),
    (TD3, '"eval/return_std": float(np.std(returns))', '"eval/return_std": float(np.std(returns, ddof=1))',
     "eval/return_std with ddof 1", EVAL_REPLAY),
    (TD3, '"eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min)',
     '"eval/normalized_score": (ret - ref_min) / (ref_max - ref_min)', "normalised score a fraction, not x 100",
     SCORE),
    (BEAR, '"eval/normalized_score": 100 * (ret - ref_min) / (ref_max - ref_min)',
     '"eval/normalized_score": 100 * ret / ref_max', "normalised score without the reference minimum",
     SCORE),
    (TD3, 'run.ref = (meta["ref_min_score"], meta["ref_max_score"])', 'run.ref = (-20.272305, 3234.3)',
     "scores with hopper's D4RL reference scores, not the dataset's own", SCORE),
    (BEAR, 'run.ref = (meta["ref_min_score"], meta["ref_max_score"])', 'run.ref = (0.0, meta["ref_max_score"])',
     "normalised score with a reference minimum of 0, not the dataset's", SCORE),
    (MC, '"hopper": Task("Hopper-v5", -20.272305, 3234.3,', '"hopper": Task("Hopper-v5", -20.272305, 3234.0,',
     "hopper's reference maximum rounded", REF_SCORES),
    (MC, '"walker2d": Task("Walker2d-v5", 1.629008, 4592.3,', '"walker2d": Task("Walker2d-v5", 1.629008, 4592.0,',
     "walker2d's reference maximum rounded", REF_SCORES),
    # ---- run folders (tests/test_run_folders.py)
    (TD3, 'args = argparse.Namespace(**{k: run.ckpt["config"][k] for k in vars(given)})',
     'args = json.load(open(os.path.join(run.dir, "config.json"))); args = argparse.Namespace(**{k: args[k] for k in '
     'vars(given)})', "--resume takes its flags from config.json, not from the checkpoint", RESUME_FLAGS),
    (BEAR, '    write_config(run)\n    print(f"resumed', '    print(f"resumed', "config.json not written again on --resume",
     RESUME_FLAGS),
    (TD3, "args.total_updates if given.total_updates is None else given.total_updates",
     "args.total_updates", "--resume ignores a longer --total-updates", RESUME_FLAGS),
    (BEAR, "    except Exception as e:\n            raise UsageError(f\"cannot load '{path}'",
     "    except (RuntimeError, OSError) as e:\n            raise UsageError(f\"cannot load '{path}'",
     "a checkpoint without some key ends in a KeyError traceback", CHECKPOINT),
    (TD3, 'run.ckpt.update(step=int(run.ckpt["step"]),', 'run.ckpt.update(step=run.ckpt["step"],',
     "a checkpoint's step not checked when it loads", CHECKPOINT),
    (TD3, '        if run.ckpt["step"] > args.total_updates:', "        if False:",
     "a checkpoint past --total-updates accepted", CHECKPOINT),
    (TD3, '        atomic_write(os.path.join(run.dir, "progress.csv"), lambda p: write_csv(p, state["rows"]))\n',
     "", "progress.csv left as it is on --resume", PROGRESS),
    (BEAR, '    except OSError as e:\n        raise UsageError(f"cannot write the run folder',
     '    except ValueError as e:\n        raise UsageError(f"cannot write the run folder',
     "an unwritable runs directory or run folder ends in a traceback", UNWRITABLE),
    (TD3, '--resume {shlex.quote(run.dir)}"\n            if os.path.isfile',
     '--resume {run.dir}"\n            if os.path.isfile', "'exists' message's command not shell-quoted", QUOTED),
    (BEAR, 'f"{shlex.quote(run.dir)}", flush=True)', 'f"{run.dir}", flush=True)',
     "Ctrl-C's 'continue with' command not shell-quoted",
     QUOTED),
    (MC, "pick = shlex.join(", 'pick = " ".join(', "make_contaminated.py's advice command not shell-quoted",
     QUOTED_MC),
    (TD3, "            fcntl.flock(run.lock, fcntl.LOCK_EX | fcntl.LOCK_NB)\n", "            pass\n",
     "no lock on the run folder", LIVE),
    (BEAR, "    run.lock.flush()\n", "    run.lock.flush()\n    run.lock.close()\n", "the lock given back at once",
     LIVE),
    (TD3, '        if os.name != "nt":  # no flock', '        if not new and os.name != "nt":  # no flock',
     "a new run (or --overwrite) does not check the folder's lock", LIVE),
    (BEAR, "        claim_run_dir(run, new=False)\n", "", "--resume does not check the folder's lock",
     LIVE),
    (MC, "if beyond.max(initial=0.0) > ACTION_TOLERANCE and not args.clip_actions:", "if False:",
     "actions far outside the box clipped without a word",
     ACTIONS),
    (MC, "ACTION_TOLERANCE = 1e-4", "ACTION_TOLERANCE = 1e-2", "action tolerance 1e-2 instead of the trainers' 1e-4",
     ACTIONS),
    (MC, "clipped = int(np.sum(beyond > 0))", "clipped = int(np.sum(beyond > ACTION_TOLERANCE))",
     "clipped_actions counts only the far entries",
     ACTIONS),
    (MC, "> ACTION_TOLERANCE and not args.clip_actions:", "> ACTION_TOLERANCE:", "--clip-actions ignored",
     ACTIONS),
    (TD3, "    if reach > high[0] + 1e-4:", "    if reach > high[0] + 1e-2:",
     "the trainer accepts actions 1e-2 outside the box", ACTIONS),
    # ---- the newcomer's path and the run's record (tests/test_td3bc_pp.py)
    (TD3, "    built = os.path.isfile(path)\n", "    built = False\n",
     "the default dataset built again on every run", NEWCOMER),
    (TD3, '"--paper", task, setting, "--local"', '"--paper", task, "ER3", "--local"',
     "the default dataset another setting than its name says", NEWCOMER),
    (TD3, 'for k in ("torch", "numpy", "gymnasium", "mujoco")}}', 'for k in ("torch", "numpy", "gymnasium")}}',
     "config.json's machine without the mujoco version", MACHINE),
]

IGNORE = shutil.ignore_patterns(".git", "runs", "data", "docs", "benchmarks", "__pycache__",  # experts/ (1.8 MB):
                                ".pytest_cache", ".benchmarks", "*.pyc")  # the default dataset is built from them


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
        for i, (file, old, new, desc, *_) in enumerate(chosen, 1):
            print(f"{i:3d} {file:12s} {desc}\n      - {old!r}\n      + {new!r}")
        return 0
    tmp = tempfile.mkdtemp(prefix="mutations-")
    work = os.path.join(tmp, "repo")
    shutil.copytree(ROOT, work, ignore=IGNORE)
    for doc in os.listdir(os.path.join(ROOT, "docs")):  # the tables tests/test_defaults.py reads
        if doc.endswith(".md"):
            os.makedirs(os.path.join(work, "docs"), exist_ok=True)
            shutil.copy2(os.path.join(ROOT, "docs", doc), os.path.join(work, "docs", doc))
    for file, old, *_ in chosen:  # every old string must match before anything runs
        read_checked(os.path.join(work, file), old)

    def tests_of(mutation):
        file = mutation[0]
        own = list(mutation[4]) if len(mutation) > 4 else TESTS[file]
        return own + (EXISTING.get(file, []) if args.with_existing else [])
    t_start = time.time()
    try:
        baseline = sorted({t for m in chosen for t in tests_of(m)})  # every test any chosen mutation runs
        rc, info = run_tests(work, baseline, args.timeout * 2)
        if rc != 0:
            print(f"the unmutated scripts fail their tests ({info}); fix that first", file=sys.stderr)
            return 2
        print(f"baseline: the unmutated scripts pass {', '.join(baseline)}\n")
        survived, rows = [], []
        for i, (file, old, new, desc, *_) in enumerate(chosen, 1):
            original = os.path.join(work, file)
            backup = original + ".orig"
            shutil.copy2(original, backup)
            t0 = time.time()
            try:
                apply(original, old, new)
                rc, info = run_tests(work, tests_of(chosen[i - 1]), args.timeout)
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
