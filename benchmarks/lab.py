"""The lab's figure: two runs on the same contaminated data (TD3+BC and TD3BC++), side by side.

    python benchmarks/lab.py RUN_A RUN_B [--out lab.png] [--gif lab.gif]

RUN_A, RUN_B: run folders of td3bc_pp.py (config.json + progress.csv, docs/formats.md), e.g. TD3+BC
(`--gp-lambda 0 --no-cr`) and TD3BC++ on one dataset. One figure of three panels, in the spirit of the
paper's Figs. 3, 5 and 6:

  score           eval/normalized_score per evaluation
  ||grad_a Q1||   diag/grad_norm_policy_nonexpert: at the policy's actions on held-out non-expert states,
                  log scale; without the gradient penalty it is free to grow
  Q               diag/q_expert_mean (solid) and diag/q_nonexpert_mean (dashed): the critic's mean Q of the
                  held-out expert and non-expert (in ER data: random) dataset actions

and a summary, one line per run: its final score (mean of the last K evaluations, K by report.py's rule),
the largest ||grad_a Q1|| and the final Q gap (expert minus non-expert actions). matplotlib is needed for
the figure only (--no-figure prints the summary alone).

--gif renders one episode of each run's policy.pt side by side into one GIF (pillow, and MuJoCo's
off-screen rendering: MUJOCO_GL=egl by default, or osmesa; see docs/lab.md).
"""
import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import make_contaminated as MC  # noqa: E402  (the policy-v1 reader, for --gif)
import plots as P  # noqa: E402  (report.py's axes: update ticks, log ticks)
import report as RR  # noqa: E402  (progress.csv and config.json readers, the final-K rule)
import reproduce as R  # noqa: E402  (UsageError)

COLORS = ("#d62728", "#1f77b4")  # the first run red, the second blue (report.py: TD3+BC red, TD3BC++ blue)
SCORE, GRAD, Q_EXPERT, Q_NONEXPERT = ("eval/normalized_score", "diag/grad_norm_policy_nonexpert", "diag/q_expert_mean",
                                      "diag/q_nonexpert_mean")


def load(path):
    """(label, config, rows) of a run folder; label: the algorithm and seed from config.json."""
    cfg = RR.read_json(os.path.join(path, "config.json"))
    rows = RR.read_progress(os.path.join(path, "progress.csv"))
    if not isinstance(cfg, dict) or not all(column(rows, key)[0] for key in (SCORE, GRAD, Q_EXPERT, Q_NONEXPERT)):
        raise R.UsageError(f"{path} has no config.json or no evaluation with {SCORE}, {GRAD} and the Q columns in "
                           f"progress.csv; pass a td3bc_pp.py run folder that has evaluated at least once")
    return f"{cfg.get('algo', os.path.basename(path))} s{cfg.get('seed', 0)}", cfg, rows


def column(rows, key):
    """(steps, values) of one progress.csv column, finite values only."""
    pts = [(int(r["step"]), r[key]) for r in rows if math.isfinite(r.get(key, math.nan))]
    return [s for s, _ in pts], [v for _, v in pts]


def summary(label, rows):
    """One line: the final score, the largest ||grad_a Q1|| at pi on non-expert states, the final Q gap."""
    steps, scores = column(rows, SCORE)
    k = RR.final_k(len(scores))
    final = sum(scores[-k:]) / k
    g_steps, grads = column(rows, GRAD)
    top = max(range(len(grads)), key=lambda i: grads[i])
    gap = column(rows, Q_EXPERT)[1][-1] - column(rows, Q_NONEXPERT)[1][-1]
    return (f"{label}: final score {final:.1f} (mean of the last {k} of {len(scores)} evaluations, to update "
            f"{steps[-1]}); max |grad_a Q1(pi)| on non-expert states {grads[top]:.3g} (update {g_steps[top]}); "
            f"final Q gap expert - non-expert actions {gap:.3g}")


def figure(runs, out):
    """runs: [(label, config, rows)]; writes the three-panel PNG `out` (atomically)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    fig, (score, grad, q) = plt.subplots(1, 3, figsize=(15, 4.3))
    for (label, _, rows), color in zip(runs, COLORS):
        score.plot(*column(rows, SCORE), color=color, label=label)
        grad.plot(*column(rows, GRAD), color=color, label=label)
        q.plot(*column(rows, Q_EXPERT), color=color, label=f"{label}: expert actions")
        q.plot(*column(rows, Q_NONEXPERT), color=color, linestyle="--", label=f"{label}: non-expert actions")
    score.set(title="score (Figs. 3, 5)", ylabel="D4RL normalised score")
    grad.set(title="‖∇ₐQ1‖ at π(s), held-out non-expert states (Fig. 3)", ylabel="mean ‖∇ₐQ1(s, π(s))‖")
    P._log_axis(grad, LogLocator, FuncFormatter, NullFormatter)
    q.set(title="Q of held-out dataset actions (Fig. 6)", ylabel="mean Q(s, a)")
    for ax in (score, grad, q):
        P._updates_axis(ax, FuncFormatter)
        ax.legend(fontsize=8)
    meta = runs[0][1].get("dataset_metadata") or {}
    fig.suptitle(f"{meta.get('task', runs[0][1].get('env_id'))} {meta.get('setting', '')}"
                 f" ({(meta.get('counts') or {}).get('total', '?'):,} transitions), one seed per run", fontsize=11)
    fig.tight_layout()
    tmp = f"{out}.{os.getpid()}.tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, out)


def gif(runs, paths, out, frame_every, size):
    """One episode of each run's policy.pt (env seed: the run's seed + 100, its evaluations' first episode),
    rendered side by side; a run whose episode ends first holds its last frame. Returns the GIF's frames."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: off-screen, no display needed
    import gymnasium as gym
    import numpy as np
    try:
        from PIL import Image, ImageDraw
    except ImportError:
        raise R.UsageError("--gif needs pillow: pip install pillow (or leave out --gif)")

    films = []
    for (label, cfg, _), path in zip(runs, paths):
        header, act = MC.load_policy(os.path.join(path, "policy.pt"))
        try:
            # the model's "track" camera follows the body (gymnasium 1.4's default free camera stays put and the
            # walker leaves the picture); a model without one falls back to that free camera
            env = gym.make(header["env_id"], render_mode="rgb_array", width=size[0], height=size[1], camera_name="track")
            obs, _ = env.reset(seed=int(cfg.get("seed", 0)) + 100)
            frames, ret, done, t = [env.render()], 0.0, False, 0
            while not done:
                obs, reward, terminated, truncated, _ = env.step(act(obs))
                ret, t, done = ret + float(reward), t + 1, terminated or truncated
                if t % frame_every == 0 or done:
                    frames.append(env.render())
            dt = env.unwrapped.dt
            env.close()
        except Exception as e:  # no GL backend: mujoco.FatalError, ImportError, AttributeError of the viewer
            raise R.UsageError(f"cannot render {header['env_id']} off-screen ({MC.one_line(e)}); install EGL or OSMesa "
                               f"(apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri, or libosmesa6 and set "
                               f"MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa), or leave out --gif")
        films.append((f"{label}: return {ret:.0f} in {t} steps", frames))
        print(f"rendered {label}: {t} steps, return {ret:.1f}, {len(frames)} frames")
    n = max(len(f) for _, f in films)
    pictures = []
    for i in range(n):
        pic = Image.fromarray(np.concatenate([f[min(i, len(f) - 1)] for _, f in films], axis=1))
        draw = ImageDraw.Draw(pic)
        for j, (text, _) in enumerate(films):
            draw.text((j * size[0] + 6, 6), text, fill=(255, 255, 255))
        pictures.append(pic)
    tmp = f"{out}.{os.getpid()}.tmp.gif"
    pictures[0].save(tmp, save_all=True, append_images=pictures[1:], duration=round(1000 * dt * frame_every), loop=0)
    os.replace(tmp, out)
    return n


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs=2, metavar="RUN", help="two td3bc_pp.py run folders, e.g. TD3+BC and TD3BC++")
    p.add_argument("--out", type=str, default="lab.png", help="the figure (PNG)")
    p.add_argument("--no-figure", action="store_true", help="print the summary only (no matplotlib needed)")
    p.add_argument("--gif", type=str, default=None, metavar="PATH",
                   help="also render one episode of each run's policy.pt side by side into this GIF")
    p.add_argument("--frame-every", type=int, default=4, help="--gif: one frame every N env steps")
    p.add_argument("--frame-size", type=int, nargs=2, default=[320, 240], metavar=("W", "H"),
                   help="--gif: the size of each run's picture")
    args = p.parse_args(argv)
    if args.frame_every < 1 or min(args.frame_size) < 16:
        raise R.UsageError("--frame-every must be >= 1 and --frame-size at least 16 16")
    runs = [load(path) for path in args.runs]
    for path in args.runs if args.gif else []:
        if not os.path.isfile(os.path.join(path, "policy.pt")):
            raise R.UsageError(f"{path} has no policy.pt (a run writes it when it finishes); finish the run or "
                               f"leave out --gif")
    if len({str(cfg.get("dataset")) for _, cfg, _ in runs}) > 1:
        print("note: the two runs trained on different datasets: " + ", ".join(str(c.get("dataset")) for _, c, _ in runs),
              file=sys.stderr)
    for label, _, rows in runs:
        print(summary(label, rows))
    if not args.no_figure:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise R.UsageError("the figure needs matplotlib: pip install matplotlib (or pass --no-figure)")
        figure(runs, args.out)
        print(f"wrote {args.out}")
    if args.gif:
        frames = gif(runs, args.runs, args.gif, args.frame_every, tuple(args.frame_size))
        print(f"wrote {args.gif} ({frames} frames)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except (R.UsageError, MC.UsageError) as e:  # MC: a missing or broken policy.pt
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
