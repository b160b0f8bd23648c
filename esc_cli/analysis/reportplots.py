"""A report's figures: ``curves.png`` (mean success against steps, bootstrap bands) and
``profiles.png`` (performance profiles of final success over seeds); ``methods`` maps each
label to its :class:`esc_cli.analysis.runcurves.MethodCurves`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from esc_cli.analysis import stats
from esc_cli.analysis.runlabels import CONFIDENCE, METHOD_ORDER, shown
from esc_cli.methods.registry import PAPER_METHOD as METHOD

# after tab10's spare four: colours that no tab10 colour resembles
FAR_FROM_TAB10 = ("#1b9e77", "#7570b3", "#000000", "#66a61e", "#e6ab02", "#a6cee3",
                  "#fb9a99", "#6a3d9a", "#b2df8a")


def colour_of(methods: dict) -> dict[str, tuple]:
    """Each label's line colour: the methods (random included) keep theirs in every plot;
    ablation variants and other labels take the next unused colours in table order
    (distinct for the first twelve of them)."""
    from matplotlib import colormaps
    from matplotlib.colors import to_rgb

    palette = colormaps["tab10"].colors
    extra = palette[len(METHOD_ORDER):] + tuple(map(to_rgb, FAR_FROM_TAB10))  # 12, distinct
    colours, spare = {}, iter(extra * 4)
    for label in methods:
        colours[label] = (palette[METHOD_ORDER.index(label)] if label in METHOD_ORDER
                          else next(spare))
    return colours


def legend_columns(labels: list[str]) -> int:
    """Columns for a legend below the axes that stays inside the figure: three for short
    labels, fewer as the longest label grows (an ablation's label spells out its fields)."""
    longest = max((len(label) for label in labels), default=0)
    return 3 if longest <= 32 else 2 if longest <= 48 else 1


def plot_curves(path: Path, task: str, methods: dict, threshold: float) -> None:
    """curves.png: mean success against steps per method, its bootstrap interval as a band."""
    import matplotlib.pyplot as plt

    fig = curves_figure(task, methods, threshold)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)


def curves_figure(task: str, methods: dict, threshold: float):
    """The figure of :func:`plot_curves`, not yet saved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120, layout="constrained")
    colours = colour_of(methods)
    for method, curves in methods.items():
        colour = colours[method]
        st = curves.stats
        marker = "o" if len(curves.steps) <= 30 else None  # dots only where they can be told apart
        (line,) = ax.plot(curves.steps, st["mean"], marker=marker, markersize=3,
                          linewidth=2.2 if method == METHOD else 1.5, color=colour,
                          label=f"{shown(method)} ({len(curves.seeds)} seeds)")
        ax.fill_between(curves.steps, st["ci_low"], st["ci_high"], color=line.get_color(),
                        alpha=0.2, linewidth=0)
    ax.axhline(threshold, color="grey", linestyle="--", linewidth=1,
               label=f"threshold {threshold:g}")
    seeds = sorted({len(c.seeds) for c in methods.values()})
    seeds_text = (f"{seeds[0]} seeds" if len(seeds) == 1 else
                  f"{seeds[0]}–{seeds[-1]} seeds per method")
    pct = round(100 * CONFIDENCE)
    ax.set_title(f"{task}: success rate, mean over {seeds_text} with {pct}% bootstrap interval")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.xaxis.set_major_formatter(EngFormatter(sep=""))
    ax.grid(alpha=0.3)
    # below the axes, so it never hides a curve
    labels = ax.get_legend_handles_labels()[1]
    fig.legend(loc="outside lower center", ncol=legend_columns(labels), fontsize=9,
               frameon=False)
    return fig


def plot_profiles(path: Path, task: str, methods: dict) -> None:
    """profiles.png: the performance profile of final success, the fraction of seeds whose
    final success is >= tau for tau in [0, 1], one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(0.0, 1.0, 201)
    fig, ax = plt.subplots(figsize=(7, 5), dpi=120, layout="constrained")
    colours = colour_of(methods)
    for method, curves in methods.items():
        colour = colours[method]
        ax.step(taus, stats.performance_profile(curves.success[:, -1], taus), where="post",
                linewidth=2.2 if method == METHOD else 1.5, color=colour,
                label=f"{shown(method)} ({len(curves.seeds)} seeds)")
    ax.set_title(f"{task}: performance profile of final success")
    ax.set_xlabel("final success rate τ")
    ax.set_ylabel("fraction of seeds with final success ≥ τ")
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, frameon=False)
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
