"""The lab: the commands of docs/lab.md's Part 1 block, run at a tiny size (so the page's
commands cannot rot), and benchmarks/lab.py's summary, figure and GIF checked against the runs' own files."""
import json
import math
import os
import re
import shlex
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import lab  # noqa: E402
import report as RR  # noqa: E402

PAGE = os.path.join(ROOT, "docs", "lab.md")
# Appended to the page's commands (argparse: the last value of a flag wins): a 2,000-transition dataset and
# 200 updates with two evaluations of one episode, small batches and held-out sets.
TINY = {"make_contaminated.py": ["--size", "2000"],
        "td3bc_pp.py": ["--total-updates", "200", "--eval-every", "100", "--eval-episodes", "1", "--batch-size", "64",
                        "--diag-size", "200", "--gp-repeats", "4"]}
SUMMARY = re.compile(r"^(?P<label>.+): final score (?P<score>-?\d+\.\d) \(mean of the last (?P<k>\d+) of (?P<n>\d+) "
                     r"evaluations, to update (?P<step>\d+)\); max \|grad_a Q1\(pi\)\| on non-expert states "
                     r"(?P<grad>\S+) \(update (?P<grad_step>\d+)\); final Q gap expert - non-expert actions (?P<gap>\S+)$")


def page_commands():
    """The lines of the first bash block under "## Part 1", as argv lists (a trailing & dropped, `wait` left out)."""
    text = open(PAGE).read().split("## Part 1", 1)[1]
    block = text.split("```bash\n", 1)[1].split("```", 1)[0]
    return [shlex.split(line.rstrip(" &")) for line in block.splitlines() if line.strip() and line.strip() != "wait"]


def run(argv, cwd):
    script = os.path.basename(argv[1])
    path = os.path.join(ROOT, argv[1])
    res = subprocess.run([sys.executable, path, *argv[2:], *TINY.get(script, [])], cwd=cwd, capture_output=True,
                         text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, f"{shlex.join(argv)}:\n{res.stdout}\n{res.stderr}"
    return res


@pytest.fixture(scope="module")
def lab_runs(tmp_path_factory):
    """The page's dataset and two training commands at the tiny size; (folder, the lab.py argv)."""
    pytest.importorskip("matplotlib")
    cwd = tmp_path_factory.mktemp("lab")
    *train, report = page_commands()
    assert [a[1] for a in train] == ["make_contaminated.py", "td3bc_pp.py", "td3bc_pp.py"] and report[1] == "benchmarks/lab.py"
    for argv in train:
        run(argv, cwd)
    return cwd, report


def column(run_dir, key):
    return [r[key] for r in RR.read_progress(os.path.join(run_dir, "progress.csv")) if math.isfinite(r.get(key, math.nan))]


def test_the_pages_lab_commands_run_and_the_summary_is_the_runs_numbers(lab_runs):
    cwd, argv = lab_runs
    res = run(argv, cwd)
    out = cwd / argv[argv.index("--out") + 1]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = res.stdout.splitlines()
    assert lines[-1] == f"wrote {argv[argv.index('--out') + 1]}"
    got = [SUMMARY.match(ln) for ln in lines[:2]]
    assert all(got), lines
    assert [m["label"] for m in got] == ["TD3+BC s0", "TD3BC++ s0"]  # the first run: --gp-lambda 0 --no-cr
    for m, run_dir in zip(got, argv[2:4]):
        path = cwd / run_dir
        scores, grads = column(path, "eval/normalized_score"), column(path, "diag/grad_norm_policy_nonexpert")
        # two evaluations: K = 1 (a fifth, at least 1), so the final score is the last evaluation's
        assert (int(m["n"]), int(m["k"]), int(m["step"])) == (2, 1, 200)
        assert m["score"] == f"{scores[-1]:.1f}"
        assert m["grad"] == f"{max(grads):.3g}" and int(m["grad_step"]) == 100 * (grads.index(max(grads)) + 1)
        gap = column(path, "diag/q_expert_mean")[-1] - column(path, "diag/q_nonexpert_mean")[-1]
        assert m["gap"] == f"{gap:.3g}"


def test_the_lab_figure_draws_the_runs_columns(lab_runs, tmp_path, monkeypatch):
    """Panels: the score, ||grad_a Q1|| at pi on non-expert states (log scale), and Q of expert (solid) vs
    non-expert (dashed) actions, one colour per run; each line's data read back from the figure."""
    import matplotlib.figure
    drawn, save = [], matplotlib.figure.Figure.savefig
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda fig, *a, **k: (drawn.append(fig), save(fig, *a, **k)))
    cwd, argv = lab_runs
    runs = [lab.load(str(cwd / d)) for d in argv[2:4]]
    lab.figure(runs, str(tmp_path / "lab.png"))
    assert os.listdir(tmp_path) == ["lab.png"]  # written under a temporary name, then renamed
    (fig,) = drawn
    score, grad, q = fig.axes
    assert grad.get_yscale() == "log" and "non-expert" in grad.get_title()
    for ax, keys in ((score, ["eval/normalized_score"]), (grad, ["diag/grad_norm_policy_nonexpert"]),
                     (q, ["diag/q_expert_mean", "diag/q_nonexpert_mean"])):
        want = [(d, key) for d in argv[2:4] for key in keys]
        assert len(ax.get_lines()) == len(want)
        for line, (d, key) in zip(ax.get_lines(), want):
            assert list(line.get_ydata()) == column(cwd / d, key)
            assert line.get_linestyle() == ("--" if key == "diag/q_nonexpert_mean" else "-")
        colors = [line.get_color() for line in ax.get_lines()]
        assert colors[0] != colors[-1]  # the two runs apart


def test_lab_errors_are_one_line(tmp_path, lab_runs, monkeypatch, capsys):
    cwd, argv = lab_runs
    (tmp_path / "empty").mkdir()
    res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "lab.py"), str(tmp_path / "empty"),
                          str(cwd / argv[3])], capture_output=True, text=True)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and len(res.stderr.splitlines()) == 1
    # --gif: a run without policy.pt, and a GL backend MuJoCo does not know, each one line and no GIF
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    for name in ("config.json", "progress.csv"):
        (unfinished / name).write_bytes((cwd / argv[2] / name).read_bytes())
    for runs, env, says in (([unfinished, cwd / argv[3]], {}, "has no policy.pt"),
                            ([cwd / d for d in argv[2:4]], {"MUJOCO_GL": "no-such-backend"}, "cannot render")):
        res = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "lab.py"), *map(str, runs), "--no-figure",
                              "--gif", str(tmp_path / "x.gif")], capture_output=True, text=True, env={**os.environ, **env})
        assert res.returncode == 2 and says in res.stderr and len(res.stderr.splitlines()) == 1, res.stderr
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    with pytest.raises(lab.R.UsageError, match="pip install matplotlib"):
        lab.main([str(cwd / d) for d in argv[2:4]] + ["--out", str(tmp_path / "x.png")])
    assert lab.main([str(cwd / d) for d in argv[2:4]] + ["--no-figure"]) == 0  # the summary needs no matplotlib
    assert len([ln for ln in capsys.readouterr().out.splitlines() if SUMMARY.match(ln)]) == 4
    assert not (tmp_path / "x.png").exists() and not list(tmp_path.glob("x.gif*"))


def gl_backend():
    """Why off-screen MuJoCo rendering does not work here (in a child process: a failed GL start may abort it),
    or None when it does."""
    probe = ("import os; os.environ.setdefault('MUJOCO_GL', 'egl'); import gymnasium as gym; "
             "e = gym.make('Walker2d-v5', render_mode='rgb_array', width=16, height=16); e.reset(seed=0); "
             "assert e.render().shape == (16, 16, 3); e.close()")
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    return None if res.returncode == 0 else (res.stderr.strip().splitlines() or ["no output"])[-1]


def test_gif_of_both_policies_side_by_side(lab_runs, tmp_path):
    pytest.importorskip("PIL")
    why = gl_backend()
    if why:
        pytest.skip(f"no off-screen GL for MuJoCo (MUJOCO_GL={os.environ.get('MUJOCO_GL', 'egl')}): {why}")
    from PIL import Image
    cwd, argv = lab_runs
    gif = tmp_path / "lab.gif"
    res = run([argv[0], argv[1], *argv[2:4], "--no-figure", "--gif", str(gif), "--frame-size", "48", "32",
               "--frame-every", "2"], cwd)
    frames = int(re.search(r"wrote .+ \((\d+) frames\)", res.stdout).group(1))
    films = re.findall(r"rendered .+: (\d+) steps, return (\S+), (\d+) frames", res.stdout)
    assert len(films) == 2
    for (steps, ret, n), d in zip(films, argv[2:4]):
        assert int(n) == 1 + int(steps) // 2 + int(steps) % 2  # the reset frame, every 2nd step, and the last step
        # the same episode as the final evaluation's first (env seed: the run's seed + 100, deterministic policy)
        first = RR.read_progress(os.path.join(cwd, d, "progress.csv"))[-1][RR.EPISODES][0]
        assert abs(float(ret) - first) <= 0.5, (ret, first)
    assert frames == max(int(n) for _, _, n in films)
    with Image.open(gif) as im:
        assert im.size == (2 * 48, 32)
        assert 2 <= im.n_frames <= frames  # pillow merges identical consecutive frames
    assert sorted(os.listdir(tmp_path)) == ["lab.gif"]


def part1_table():
    """{seed: row cells} of docs/lab.md's "Measured here" table."""
    text = open(PAGE).read().split("### Measured here", 1)[1].split("\n\n| seed", 1)[1].split("\n\n", 1)[0]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in ("| seed" + text).splitlines()[2:]]
    return {int(r[0]): r[1:] for r in rows}


def test_the_pages_part1_numbers_are_the_committed_runs():
    """Every number in the lab's 5-seed table is recomputed from docs/results/lab-search/*/progress.csv:
    final = mean of the last K = 8 of 40 evaluations (lab.py's and report.py's rule), the mean and the count
    below 10 over the evaluations at 31k-40k, the largest ||grad_a Q1(pi)|| on non-expert states, and the Q
    of the held-out non-expert actions at the last evaluation. Each run's config.json is Part 1's line."""
    table = part1_table()
    assert sorted(table) == [0, 1, 2, 3, 4]
    for seed, cells in table.items():
        runs = [os.path.join(ROOT, "docs", "results", "lab-search", f"{v}__40k__s{seed}") for v in ("td3bc", "td3bc_pp")]
        for r, (gp, cr) in zip(runs, ((0.0, False), (1.0, True))):  # TD3+BC, then TD3BC++, as Part 1's lines
            with open(os.path.join(r, "config.json")) as f:
                config = json.load(f)
            assert ({k: config[k] for k in ("dataset", "seed", "total_updates", "eval_every", "eval_episodes",
                                            "gp_lambda", "cr")}
                    == {"dataset": "data/hopper-ER5-50k.npz", "seed": seed, "total_updates": 40000, "eval_every": 1000,
                        "eval_episodes": 10, "gp_lambda": gp, "cr": cr}), r
        scores = [column(r, "eval/normalized_score") for r in runs]
        assert [len(s) for s in scores] == [40, 40]
        assert RR.final_k(40) == 8  # the "final" column: lab.py's K for 40 evaluations
        got = [f"{sum(s[-8:]) / 8:.1f}" for s in scores]
        got += [f"{sum(s[30:40]) / 10:.1f}" for s in scores]
        got += [f"{sum(x < 10 for x in s[30:40])} of 10" for s in scores]
        got += [f"{max(column(r, 'diag/grad_norm_policy_nonexpert')):.2f}" for r in runs]
        got += [f"{column(r, 'diag/q_nonexpert_mean')[-1]:.1f}" for r in runs]
        assert cells == got, seed


# The exercise table's rows: name -> (folder under docs/results/lab, the config it must have been run with)
EXERCISES = {"GP off: CR alone": ("ex_gp_off", {"gp_lambda": 0.0, "cr": True, "gp_actions": "random"}),
             "CR off: GP alone": ("ex_cr_off", {"gp_lambda": 1.0, "cr": False, "gp_actions": "random"}),
             "GP at the policy's actions": ("ex_gp_policy", {"gp_lambda": 1.0, "cr": True, "gp_actions": "policy"}),
             "less random data: TD3+BC on ER3": ("ex_td3bc_er3", {"gp_lambda": 0.0, "cr": False,
                                                                 "dataset": "data/hopper-ER3-50k.npz"})}


def test_the_pages_exercise_numbers_are_the_committed_runs():
    """Each exercise row is recomputed from its committed progress.csv by Part 1's rules (final = the last 8
    of 40 evaluations; mean and falls over 31k-40k), and its run's config.json has the one change the row
    names, at Part 1's 40,000 updates and dataset otherwise."""
    text = open(PAGE).read().split("<!-- exercise table -->", 1)[1].split("\n\n", 1)[0]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in text.strip().splitlines()[2:]]
    assert sorted({r[0] for r in rows}) == sorted(EXERCISES) and len(rows) == 2 * len(EXERCISES)
    for name, _change, seed, *cells in rows:
        folder, want = EXERCISES[name]
        run = os.path.join(ROOT, "docs", "results", "lab", f"{folder}__40k__s{seed}")
        with open(os.path.join(run, "config.json")) as f:
            config = json.load(f)
        expected = {"dataset": "data/hopper-ER5-50k.npz", "total_updates": 40000, "eval_every": 1000,
                    "eval_episodes": 10, "seed": int(seed), **want}
        assert {k: config[k] for k in expected} == expected, name
        s = column(run, "eval/normalized_score")
        assert len(s) == 40
        assert cells == [f"{sum(s[-8:]) / 8:.1f}", f"{sum(s[30:40]) / 10:.1f}", f"{sum(x < 10 for x in s[30:40])} of 10",
                         f"{max(column(run, 'diag/grad_norm_policy_nonexpert')):.2f}"], (name, seed)


# The controlled comparison of docs/results/table1/README.md: the lab's Part 1 at the same scale, with the
# random half replaced by the bundled medium policy's rollouts, and the same expert rows with a fifth as much
# medium data (which difference of the data makes TD3+BC fail where the paper's holds), and the medium file
# with only gamma changed (the test of the value-at-start reading).
CONTROLLED = os.path.join(ROOT, "docs", "results", "table1", "README.md")
NON_EXPERT_PARTS = {
    "uniform random (the lab's Part 1)": ("lab", "td3bc", "data/hopper-ER5-50k.npz"),
    "the medium policy's rollouts": (os.path.join("table1", "controlled"), "medium50__td3bc",
                                     "data/hopper-medium50-50k.npz"),
    "a fifth as much medium data (20 %)": (os.path.join("table1", "controlled"), "medium20__td3bc",
                                           "data/hopper-medium20-31k.npz"),
    "the medium policy's rollouts, γ = 0.998": (os.path.join("table1", "controlled"), "medium50_g998__td3bc",
                                                "data/hopper-medium50-50k.npz")}


def test_the_controlled_comparison_is_the_committed_runs():
    """Each row recomputed from its committed progress.csv; each run's config.json is Part 1's but for the
    dataset (and the variant's two flags, and the discount of the gamma test's rows)."""
    text = open(CONTROLLED).read().split("<!-- controlled table -->", 1)[1].split("\n\n", 1)[0]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in text.strip().splitlines()[2:]]
    assert {r[0] for r in rows} == set(NON_EXPERT_PARTS) and {r[1] for r in rows} == {"TD3+BC", "TD3BC++"}
    for part, variant, seed, *cells in rows:
        folder, prefix, dataset = NON_EXPERT_PARTS[part]
        name = f"{prefix}{'_pp' if variant == 'TD3BC++' else ''}__s{seed}"
        run = os.path.join(ROOT, "docs", "results", folder, name)
        with open(os.path.join(run, "config.json")) as f:
            config = json.load(f)
        expected = {"dataset": dataset, "total_updates": 20000, "eval_every": 1000, "eval_episodes": 10,
                    "seed": int(seed), "gp_lambda": 1.0 if variant == "TD3BC++" else 0.0, "cr": variant == "TD3BC++",
                    "gp_actions": "random", "alpha": 2.5, "batch_size": 256,
                    "discount": 0.998 if "γ = 0.998" in part else 0.99}
        assert {k: config[k] for k in expected} == expected, (part, variant, seed)
        s = column(run, "eval/normalized_score")
        assert len(s) == 20
        assert cells == [f"{sum(s[-4:]) / 4:.1f}", f"{sum(s[10:20]) / 10:.1f}", f"{sum(x < 10 for x in s[10:20])} of 10",
                         f"{sum(20 <= x < 50 for x in s[10:20])} of 10",
                         f"{max(column(run, 'diag/grad_norm_policy_nonexpert')):.2f}"], (part, variant, seed)


LAB_SEARCH = os.path.join(ROOT, "docs", "results", "lab-search")


def test_the_40k_search_table_is_the_committed_runs():
    """Each row of docs/results/lab-search/README.md's results table is recomputed from its run's
    progress.csv: per window of 10 evaluations (11k-20k, 21k-30k, 31k-40k) the mean, the evaluations
    below 10 and the mean of the last 4, then ||grad_a Q1(pi)|| on non-expert states at 20k, 30k, 40k.
    Every finished run of the study has its row, and each config.json is Part 1's line at 40,000 updates."""
    text = open(os.path.join(LAB_SEARCH, "README.md")).read().split("<!-- search table -->", 1)[1]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in text.strip().split("\n\n", 1)[0].splitlines()[2:]]
    finished = sorted(d for d in os.listdir(LAB_SEARCH) if os.path.isfile(os.path.join(LAB_SEARCH, d, "progress.csv"))
                      and len(column(os.path.join(LAB_SEARCH, d), "eval/normalized_score")) == 40)
    names = []
    for label, *cells in rows:
        variant, seed = label.rsplit(" s", 1)
        name = f"{'td3bc_pp' if variant == 'TD3BC++' else 'td3bc'}__40k__s{seed}"
        names.append(name)
        run = os.path.join(LAB_SEARCH, name)
        with open(os.path.join(run, "config.json")) as f:
            config = json.load(f)
        pp = variant == "TD3BC++"
        expected = {"dataset": "data/hopper-ER5-50k.npz", "total_updates": 40000, "eval_every": 1000,
                    "eval_episodes": 10, "seed": int(seed), "gp_lambda": 1.0 if pp else 0.0, "cr": pp}
        assert {k: config[k] for k in expected} == expected, label
        rows_ = RR.read_progress(os.path.join(run, "progress.csv"))
        score = {int(r["step"]): r["eval/normalized_score"] for r in rows_}
        grad = {int(r["step"]): r["diag/grad_norm_policy_nonexpert"] for r in rows_}
        want = []
        for start in (11, 21, 31):
            w = [score[k * 1000] for k in range(start, start + 10)]
            want.append(f"{sum(w) / 10:.1f} / {sum(x < 10 for x in w)} / {sum(w[-4:]) / 4:.1f}")
        want.append(" / ".join(f"{grad[k]:.2f}" for k in (20000, 30000, 40000)))
        assert cells == want, label
    assert sorted(names) == finished


LAB_BEAR = os.path.join(ROOT, "docs", "results", "lab-bear")


def test_the_lab_sized_bear_table_is_the_committed_runs():
    """Each row of docs/results/lab-bear/README.md's table is recomputed from its run's progress.csv: over
    the 10 evaluations of 11k-20k the mean, the count below 10 and the mean of the last 4; the best of the 20
    evaluations and where it came; the mean Q of the held-out expert and non-expert actions, and
    ||grad_a Q1(pi)|| on non-expert states, at 5k, 10k, 15k and 20k. Each config.json is the README's line:
    --preset paper, a 5,000-update warm-up, 20,000 updates, and BEAR-QL = BEAR++ without GP (Eq. 10) and CR."""
    text = open(os.path.join(LAB_BEAR, "README.md")).read().split("<!-- bear table -->", 1)[1]
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in text.strip().split("\n\n", 1)[0].splitlines()[2:]]
    assert rows
    for label, *cells in rows:
        variant, seed = label.rsplit(" s", 1)
        run = os.path.join(LAB_BEAR, f"{'bear_pp' if variant == 'BEAR++' else 'bear_ql'}__s{seed}")
        with open(os.path.join(run, "config.json")) as f:
            config = json.load(f)
        pp = variant == "BEAR++"
        expected = {"dataset": "data/hopper-ER5-50k.npz", "preset": "paper", "warmup_steps": 5000,
                    "total_updates": 20000, "eval_every": 1000, "eval_episodes": 10, "seed": int(seed),
                    "gp_lambda": 1.0 if pp else 0.0, "cr": pp}
        assert {k: config[k] for k in expected} == expected, label
        by_step = {int(r["step"]): r for r in RR.read_progress(os.path.join(run, "progress.csv"))}
        s = [by_step[k * 1000]["eval/normalized_score"] for k in range(1, 21)]
        w, best = s[10:20], max(range(20), key=lambda i: s[i])

        at = [" / ".join(format(by_step[k][key], fmt) for k in (5000, 10000, 15000, 20000))
              for key, fmt in (("diag/q_expert_mean", ".0f"), ("diag/q_nonexpert_mean", ".0f"),
                               ("diag/grad_norm_policy_nonexpert", ".1f"))]
        assert cells == [f"{sum(w) / 10:.1f} / {sum(x < 10 for x in w)} / {sum(w[-4:]) / 4:.1f}",
                         f"{s[best]:.1f} ({best + 1}k)", *at], label
