"""The figures of benchmarks/report.py (matplotlib, optional): learning curves, ||grad_a Q|| (Fig. 3),
divergence on expert vs non-expert states (Fig. 4), Q values of expert vs non-expert actions (Fig. 6)."""
import os

import reproduce as R

COLORS = {"bc": "#7f7f7f", "td3bc": "#d62728", "td3bc_gp": "#ff7f0e", "td3bc_cr": "#9467bd",
          "td3bc_pp": "#1f77b4", "bear_ql": "#8c564b", "bear_pp": "#2ca02c", "pct_bc": "#bcbd22", "pct_td3bc": "#e377c2"}
SCORE = "eval/normalized_score"


def seeds_label(n):
    return f"{n} seed" if n == 1 else f"{n} seeds"


def cr_note(slugs):
    """What the divergence figure shows for the CR variants among slugs (the paper's Sec. 5), or None."""
    base = {"td3bc_pp": "td3bc", "bear_pp": "bear_ql"}
    names, bases = (" and ".join(R.VARIANTS[x].name for x in xs) for xs in (slugs, [base[s] for s in slugs]))
    return (f"{names} diverging more on non-expert states than {bases} is CR's intended effect: its weight W "
            f"relaxes the constraint towards low-Q (non-expert) dataset actions") if slugs else None


def _updates_axis(ax, FuncFormatter):
    # One form for every tick: 0, 0.5k, 1k, 1.5k ... 150k (never "1k, 1200, 2k").
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: "0" if x == 0 else f"{x / 1000:g}k"))
    ax.set_xlabel("update")


def _log_axis(ax, LogLocator, FuncFormatter, NullFormatter):
    # Labelled ticks at 1-2-3-5 (within ~1.5 decades), 1-2-5 (to 3 decades), else 1 per decade, so
    # that even a curve inside one decade shows several labelled values.
    import math
    ax.set_yscale("log")
    lo, hi = ax.get_ylim()
    span = math.log10(hi / lo) if lo > 0 and hi > lo else 1.0
    subs = (1.0, 2.0, 3.0, 5.0) if span < 1.5 else (1.0, 2.0, 5.0) if span < 3 else (1.0,)
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=subs, numticks=40))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def q_file(run):
    """The run's q_values.npz when it holds at least one evaluation of both kinds, else None."""
    path = os.path.join(run.path, "q_values.npz")
    if not os.path.isfile(path):
        return None
    try:
        import numpy as np
        with np.load(path, allow_pickle=False) as z:
            ok = {"step", "q_expert", "q_nonexpert"} <= set(z.files) and len(z["step"]) > 0 \
                and z["q_expert"].ndim == 2 and z["q_expert"].shape[1] > 0 and z["q_nonexpert"].shape[1] > 0
    except Exception:
        return None
    return path if ok else None


def hist_choice(rows, cells_by_row, wanted=None, setting_key=None):
    """(row, (without-GP variant, with-GP variant)): the requested row, else the one with the largest
    non-expert share that has both. Pairs: TD3+BC vs TD3+BC+GP (else TD3BC++), BEAR-QL vs BEAR++."""
    def pair(cells):
        def has(s):
            return s in cells and any(q_file(r) for r in cells[s].runs)
        for base, gps in (("td3bc", ("td3bc_gp", "td3bc_pp")), ("bear_ql", ("bear_pp",))):
            for g in gps:
                if has(base) and has(g):
                    return base, g
        return None

    found = [r for r in rows if (wanted is None or r == wanted) and pair(cells_by_row[r])]
    if not found:
        return None
    row = found[0] if wanted else max(found, key=lambda r: (setting_key(r[1]), -rows.index(r)))
    return row, pair(cells_by_row[row])


def _grid(keys, plt, width=5.0, height=3.4):
    """A figure with one panel per key, the keys given as rows of a grid; the unused panels hidden.
    Returns (fig, {key: ax})."""
    ncols = max(len(row) for row in keys)
    fig, axes = plt.subplots(len(keys), ncols, figsize=(width * ncols, height * len(keys)), squeeze=False)
    out = {}
    for i, row in enumerate(keys):
        for j in range(ncols):
            if j < len(row):
                out[row[j]] = axes[i, j]
            else:
                axes[i, j].set_visible(False)
    return fig, out


def plot_all(rows, cells_by_row, levels, plot_dir, curve, fmt_steps, setting_key, hist_rows=None):
    """Write the PNGs: the learning curves of each task in one grid, Figs. 3 and 4 over every cell with their
    diagnostics, Fig. 6 for the chosen settings; returns [(title, path, caption)]. levels[task]: the expert
    level (the dotted line) or None."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    os.makedirs(plot_dir, exist_ok=True)
    made = []

    def save(fig, name, title, caption, legend=False):
        path = os.path.join(plot_dir, name)
        if legend:  # one legend for every panel, under them
            got = {}
            for ax in fig.axes:
                for h, lab in zip(*ax.get_legend_handles_labels()):
                    got.setdefault(lab, h)  # the first: a solid line
            fig.legend(list(got.values()), list(got), loc="lower center", ncol=len(got), fontsize=8)
        fig.tight_layout(rect=(0, 0.06 if legend else 0, 1, 1))
        fig.savefig(path, dpi=90)
        plt.close(fig)
        made.append((title, path, caption))

    def present(row, slugs, key=SCORE):
        cells = cells_by_row[row]
        return [s for s in slugs if s in cells and any(r.series(key)[0] for r in cells[s].runs)]

    def several(pairs):
        return any(len(cells_by_row[row][s].seeds) > 1 for row, slugs in pairs for s in slugs)

    def by_task(rows_):
        return [[r for r in rows_ if r[0] == t] for t in dict.fromkeys(t for t, _ in rows_)]

    for task_rows in by_task([r for r in rows if present(r, list(R.VARIANTS))]):
        task, drawn = task_rows[0][0], [(row, present(row, list(R.VARIANTS))) for row in task_rows]
        fig, axes = _grid([task_rows[i:i + 3] for i in range(0, len(task_rows), 3)], plt)
        for row, slugs in drawn:
            ax = axes[row]
            for s in slugs:
                cell = cells_by_row[row][s]
                steps, mean, lo, hi = curve(cell.runs, SCORE)
                ax.plot(steps, mean, color=COLORS[s], label=f"{R.VARIANTS[s].name} ({seeds_label(len(cell.seeds))})")
                if len(cell.seeds) > 1:
                    ax.fill_between(steps, lo, hi, color=COLORS[s], alpha=0.15, linewidth=0)
            if levels.get(task) is not None:
                ax.axhline(levels[task], color="k", linestyle=":", linewidth=1, label="expert level")
            values = [v for s in slugs for r in cells_by_row[row][s].runs for v in r.series(SCORE)[1]]
            ax.set_ylim(min(0.0, min(values)) - 3, max(100.0, max(values)) + 3)
            ax.set(ylabel="normalised score", title=f"{task} {'Expert' if row[1] == 'ER0' else row[1]}"
                   + (": mean over seeds, min–max shaded" if several([(row, slugs)]) else ": one seed each"))
            _updates_axis(ax, FuncFormatter)
            ax.legend(fontsize=7)
        save(fig, f"curves_{task}.png", f"Learning curves, {task}",
             "normalised score per evaluation; " + ("line: mean over seeds, band: min–max over seeds (none for one "
                                                    "seed)" if several(drawn) else "one seed each") + "; dotted: the expert level")

    figs = [("gradnorm.png", "‖∇ₐQ‖ with and without GP (Fig. 3)", "td3bc td3bc_gp td3bc_cr td3bc_pp bear_ql bear_pp",
             "diag/grad_norm_policy", "‖∇ₐQ‖ at π(s)", "‖∇ₐQ₁‖ at the policy's actions on held-out states"),
            ("divergence.png", "Divergence on expert vs non-expert states (Fig. 4)", "td3bc td3bc_pp bear_ql bear_pp",
             "diag/divergence_p75", "divergence p75 of ‖π(s) − a‖²", "75th percentile of ‖π(s) − a‖² on held-out transitions")]
    for name, title, slugs, key, ylabel, what in figs:
        drawn = [(row, present(row, slugs.split(), f"{key}_nonexpert")) for row in rows]
        drawn = [(row, s) for row, s in drawn if s]
        if not drawn:
            continue
        fig, axes = _grid(by_task([row for row, _ in drawn]), plt, 4.2, 3.0)
        for row, got in drawn:
            ax = axes[row]
            for s in got:
                for where, style in (("nonexpert", "-"), ("expert", "--")):
                    steps, mean, _, _ = curve(cells_by_row[row][s].runs, f"{key}_{where}")
                    pts = [(x, y) for x, y in zip(steps, mean) if y > 0]
                    if pts:
                        ax.plot(*zip(*pts), linestyle=style, color=COLORS[s], label=R.VARIANTS[s].name)
            ax.set(ylabel=ylabel, title=f"{row[0]} {row[1]}")
            _updates_axis(ax, FuncFormatter)
            _log_axis(ax, LogLocator, FuncFormatter, NullFormatter)
        note = cr_note([s for s in ("td3bc_pp", "bear_pp") if any(s in got for _, got in drawn)]) if "Fig. 4" in title else None
        fig.suptitle(f"{title}" + (f"\n{note}" if note else ""), fontsize=9)
        save(fig, name, title, f"{what}; " + ("mean over seeds" if several(drawn) else "one seed each")
             + "; solid: non-expert states, dashed: expert states; log scale" + (f"; {note}" if note else ""), True)

    picks = [p for p in (hist_choice(rows, cells_by_row, r, setting_key) for r in (hist_rows or [None])) if p]
    picks = list({p[0]: p for p in picks}.values())
    if picks:
        fig, axes = _grid([[(row, 0), (row, 1), (row, 2)] for row, _ in picks], plt, 4.6, 3.3)
        for row, pair in picks:
            for col, slug in enumerate(pair):
                run = min((r for r in cells_by_row[row][slug].runs if q_file(r)), key=lambda r: r.seed)
                with np.load(q_file(run), allow_pickle=False) as z:
                    qe, qn, steps = z["q_expert"], z["q_nonexpert"], z["step"]
                ax = axes[(row, col)]
                both = np.concatenate([qe[-1], qn[-1]])
                bins = np.linspace(both.min(), both.max(), 41) if both.max() > both.min() else 40
                ax.hist(qn[-1], bins=bins, color="#d62728", alpha=0.45, label=f"non-expert actions ({qn.shape[1]})")
                ax.hist(qe[-1], bins=bins, color="#1f77b4", alpha=0.8, histtype="step", linewidth=1.8,
                        label=f"expert actions ({qe.shape[1]})")
                ax.set(title=f"{row[0]} {row[1]}: {R.VARIANTS[slug].name}, seed {run.seed}, update "
                             f"{fmt_steps(int(steps[-1]))}", xlabel="Q(s, a) of held-out dataset actions", ylabel="count")
                ax.legend(fontsize=7)
            ax = axes[(row, 2)]
            for slug in pair:
                cell = cells_by_row[row][slug]
                for k, style, what in (("diag/q_expert_mean", "-", "expert"), ("diag/q_nonexpert_mean", "--", "non-expert")):
                    st, mean, lo, hi = curve(cell.runs, k)
                    if st:
                        ax.plot(st, mean, color=COLORS[slug], linestyle=style,
                                label=f"{R.VARIANTS[slug].name}, {what} a ({seeds_label(len(cell.seeds))})")
                        if len(cell.seeds) > 1:
                            ax.fill_between(st, lo, hi, color=COLORS[slug], alpha=0.15, linewidth=0)
            ax.set(title=f"{row[0]} {row[1]}: mean Q over training", ylabel="mean Q of held-out actions")
            _updates_axis(ax, FuncFormatter)
            ax.legend(fontsize=7)
        where = " and ".join(f"{row[0]} {row[1]}" for row, _ in picks)
        save(fig, "qhist.png", f"Q values of expert vs non-expert actions (Fig. 6), {where}",
             "left: histograms at the final evaluation, without GP and with GP; right: mean Q over training"
             + (" (band: min–max over seeds)" if any(len(cells_by_row[row][s].seeds) > 1 for row, p in picks for s in p)
                else ""))
    return made


def plot_long(groups, experts, plot_dir, long_after, until, curve):
    """One figure for the runs past the study's length: a panel per (task, setting) with each variant's seed mean
    (line), min–max band and seeds (thin, labelled at their last evaluation), up to `until` updates.
    groups[(task, setting)]: runs; experts[(task, setting)]: a score for the dotted line or None.
    Returns (title, path, caption)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    rows = list(groups)
    fig, axes = plt.subplots(1, len(rows), figsize=(7.5 * len(rows), 4.4), squeeze=False)
    for ax, row in zip(axes[0], rows):
        for s in [s for s in R.VARIANTS if any(r.variant == s for r in groups[row])]:
            runs = sorted((r for r in groups[row] if r.variant == s), key=lambda r: r.seed)
            steps, mean, lo, hi = curve(runs, SCORE)
            ax.plot(steps, mean, color=COLORS[s], linewidth=2, label=f"{R.VARIANTS[s].name} ({seeds_label(len(runs))})"
                    + (": mean" if len(runs) > 1 else ""))
            if len(runs) > 1:
                ax.fill_between(steps, lo, hi, color=COLORS[s], alpha=0.15, linewidth=0, label="min–max over seeds")
            for r in runs:
                x, y = r.series(SCORE)
                ax.plot(x, y, color=COLORS[s], linewidth=0.7, alpha=0.6)
                ax.annotate(f"s{r.seed}", (x[-1], y[-1]), xytext=(3, 0), textcoords="offset points", fontsize=7,
                            color=COLORS[s], va="center")
        ax.axvline(long_after, color="#555555", linestyle="--", linewidth=0.8, label=f"{long_after // 1000}k (the study)")
        if experts.get(row) is not None:
            ax.axhline(experts[row], color="k", linestyle=":", linewidth=1, label="expert score")
        last = max(r.series(SCORE)[0][-1] for r in groups[row])
        ax.set_xlim(0, max(until, last) * 1.03)
        values = [v for r in groups[row] for v in r.series(SCORE)[1]]
        ax.set_ylim(min(0.0, min(values)) - 3, max(100.0, max(values)) + 3)  # every panel from 0 (random) to 100 (expert)
        ax.set(ylabel="normalised score", title=f"{row[0]} {row[1]}: past {long_after // 1000}k updates")
        _updates_axis(ax, FuncFormatter)
        ax.legend(fontsize=7, loc="lower left")
    os.makedirs(plot_dir, exist_ok=True)
    path = os.path.join(plot_dir, f"curves_past_{long_after // 1000}k.png")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return ("Learning curves past the study's length", path,
            f"normalised score per evaluation to {until // 1000}k updates; thick line: mean over the seeds evaluated "
            f"there, band: min–max (where two or more seeds), thin lines: each seed")
