"""The figures of benchmarks/report.py (matplotlib, optional): learning curves, ||grad_a Q|| (Fig. 3),
divergence on expert vs non-expert states (Fig. 4), Q values of expert vs non-expert actions (Fig. 6)."""
import os

import reproduce as R

COLORS = {"bc": "#7f7f7f", "td3bc": "#d62728", "td3bc_gp": "#ff7f0e", "td3bc_cr": "#9467bd",
          "td3bc_pp": "#1f77b4", "bear_ql": "#8c564b", "bear_pp": "#2ca02c"}
SCORE = "eval/normalized_score"


def qhist_name(row):
    return f"qhist_{row[0]}-{row[1]}.png"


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


def plot_all(rows, cells_by_row, experts, plot_dir, curve, fmt_steps, setting_key, hist_rows=None):
    """Write the PNGs; returns [(title, path, caption)]. experts[row]: a score for the dotted line or None."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    os.makedirs(plot_dir, exist_ok=True)
    made = []

    def save(fig, name, title, caption, rect=None):
        path = os.path.join(plot_dir, name)
        fig.tight_layout(rect=rect)
        fig.savefig(path, dpi=110)
        plt.close(fig)
        made.append((title, path, caption))

    def present(cells, slugs):
        return [s for s in slugs if s in cells and any(r.rows for r in cells[s].runs)]

    def metrics_figure(families, cells, metrics, name, ylabel, title, caption, note=None):
        """note: a line printed under the panels (and appended to the caption)."""
        if not families:
            return
        if not any(len(cells[s].seeds) > 1 for fam in families for s in fam):
            caption = caption.replace("mean over seeds", "one seed each")
        fig, axes = plt.subplots(1, len(families), figsize=(6.5 * len(families), 4.2), squeeze=False)
        drawn = False
        for ax, fam in zip(axes[0], families):
            for s in fam:
                for key, style, label in metrics:
                    steps, mean, _, _ = curve(cells[s].runs, key)
                    pts = [(x, y) for x, y in zip(steps, mean) if y > 0]
                    if pts:
                        ax.plot(*zip(*pts), linestyle=style, color=COLORS[s], label=f"{R.VARIANTS[s].name}: {label}")
                        drawn = True
            ax.set_ylabel(ylabel)
            _updates_axis(ax, FuncFormatter)
            _log_axis(ax, LogLocator, FuncFormatter, NullFormatter)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        if drawn:
            fig.suptitle(title, fontsize=10)
            if note:
                fig.text(0.5, 0.01, note, ha="center", va="bottom", fontsize=8, wrap=True)
            save(fig, name, title, caption + (f"; {note}" if note else ""), (0, 0.1, 1, 1) if note else None)
        else:
            plt.close(fig)

    for row in rows:
        key, cells = f"{row[0]}-{row[1]}", cells_by_row[row]
        slugs = present(cells, list(R.VARIANTS))
        if slugs:
            # One panel per family (the TD3 variants with BC; BEAR-QL and BEAR++) where a row has both.
            bear = [s for s in slugs if s.startswith("bear")]
            panels = [f for f in ([s for s in slugs if s not in bear], bear) if f]
            fig, axes = plt.subplots(1, len(panels), figsize=(7 * len(panels), 4.2), squeeze=False, sharey=True)
            several = [len(cells[s].seeds) > 1 for s in slugs]
            title, caption = (("one seed each", "normalised score per evaluation; one seed each") if not any(several) else
                              ("mean over seeds, min–max shaded", "normalised score per evaluation; line: mean over "
                               "seeds, band: min–max over seeds" + ("" if all(several) else " (none for one seed)")))
            for ax, panel in zip(axes[0], panels):
                for s in panel:
                    steps, mean, lo, hi = curve(cells[s].runs, SCORE)
                    if steps:
                        ax.plot(steps, mean, color=COLORS[s],
                                label=f"{R.VARIANTS[s].name} ({seeds_label(len(cells[s].seeds))})")
                        if len(cells[s].seeds) > 1:
                            ax.fill_between(steps, lo, hi, color=COLORS[s], alpha=0.15, linewidth=0)
                if experts.get(row) is not None:
                    ax.axhline(experts[row], color="k", linestyle=":", linewidth=1, label="expert score")
                which = ("" if len(panels) == 1 else ", BEAR-QL and BEAR++" if panel is bear else ", the TD3 variants")
                ax.set(ylabel="normalised score", title=f"{row[0]} {row[1]}{which}: {title}")
                _updates_axis(ax, FuncFormatter)
                ax.legend(fontsize=8)
            save(fig, f"curves_{key}.png", f"Learning curves, {row[0]} {row[1]}", caption)
        metrics_figure([f for f in (present(cells, ["td3bc", "td3bc_gp", "td3bc_cr", "td3bc_pp"]),
                                    present(cells, ["bear_ql", "bear_pp"])) if f], cells,
                       [("diag/grad_norm_policy_nonexpert", "-", "non-expert states, at π(s)"),
                        ("diag/grad_norm_policy_expert", "--", "expert states, at π(s)"),
                        ("gp/grad_norm_mean", ":", "GP pairs (random a)")],
                       f"gradnorm_{key}.png", "‖∇ₐQ‖", f"‖∇ₐQ‖ with and without GP (Fig. 3), {row[0]} {row[1]}",
                       "mean over seeds; log scale; gp/grad_norm_mean only where GP is on")
        metrics_figure([f for f in (present(cells, ["td3bc", "td3bc_pp"]), present(cells, ["bear_ql", "bear_pp"])) if f],
                       cells, [("diag/divergence_p75_nonexpert", "-", "non-expert states"),
                               ("diag/divergence_p75_expert", "--", "expert states")],
                       f"divergence_{key}.png", "divergence p75 of ‖π(s) − a‖²",
                       f"Divergence on expert vs non-expert states (Fig. 4), {row[0]} {row[1]}",
                       "75th percentile of ‖π(s) − a‖² on held-out transitions; mean over seeds; log scale",
                       cr_note([s for s in ("td3bc_pp", "bear_pp") if s in cells]))

    for pick in [hist_choice(rows, cells_by_row, r, setting_key) for r in (hist_rows or [None])]:
        if not pick:
            continue
        row, pair = pick
        fig, axes = plt.subplots(2, 2, figsize=(10, 6.5))
        for col, slug in enumerate(pair):
            run = min((r for r in cells_by_row[row][slug].runs if q_file(r)), key=lambda r: r.seed)
            with np.load(q_file(run), allow_pickle=False) as z:
                qe, qn, steps = z["q_expert"], z["q_nonexpert"], z["step"]
            ax = axes[0, col]
            both = np.concatenate([qe[-1], qn[-1]])
            bins = np.linspace(both.min(), both.max(), 41) if both.max() > both.min() else 40
            ax.hist(qn[-1], bins=bins, color="#d62728", alpha=0.45, label=f"non-expert actions ({qn.shape[1]})")
            ax.hist(qe[-1], bins=bins, color="#1f77b4", alpha=0.8, histtype="step", linewidth=1.8,
                    label=f"expert actions ({qe.shape[1]})")
            ax.set(title=f"{R.VARIANTS[slug].name}, seed {run.seed}, update {fmt_steps(int(steps[-1]))}",
                   xlabel="Q(s, a) of held-out dataset actions", ylabel="count")
            ax.legend(fontsize=8)
            ax = axes[1, col]
            n = len(cells_by_row[row][slug].seeds)
            several = n > 1
            for k, color, label in (("diag/q_expert_mean", "#1f77b4", "expert"),
                                    ("diag/q_nonexpert_mean", "#d62728", "non-expert")):
                st, mean, lo, hi = curve(cells_by_row[row][slug].runs, k)
                if st:
                    ax.plot(st, mean, color=color, label=f"mean Q, {label} actions")
                    if several:
                        ax.fill_between(st, lo, hi, color=color, alpha=0.15, linewidth=0)
            ax.set_ylabel(f"mean Q ({seeds_label(n)}" + (", min–max shaded)" if several else ")"))
            _updates_axis(ax, FuncFormatter)
            ax.legend(fontsize=8)
        save(fig, qhist_name(row), f"Q values of expert vs non-expert actions (Fig. 6), {row[0]} {row[1]}",
             f"top: histograms at the final evaluation ({R.VARIANTS[pair[0]].name} without GP, "
             f"{R.VARIANTS[pair[1]].name} with GP); bottom: mean Q over training")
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
