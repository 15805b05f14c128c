"""Shared plotting for the benchmark scripts (matplotlib, headless)."""
from __future__ import annotations


def figure_per_set(sets, title):
    """(fig, axes list) with one panel per set, ``title(set)`` as panel titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(sets), figsize=(5.5 * len(sets), 4.2), squeeze=False)
    for ax, s in zip(axes[0], sets):
        ax.set_title(title(s))
        ax.grid(alpha=0.3)
    return fig, list(axes[0])


def plot_vs_rate(rows, methods, path, xlabel, ylabel, extra=None):
    """Median error against rate, one line per method, one panel per set; ``extra(ax, set)`` adds more."""
    sets = list(dict.fromkeys(r["set"] for r in rows))
    fig, axes = figure_per_set(sets, lambda s: f"Surrey-model {s}")
    for ax, s in zip(axes, sets):
        for m in methods:
            sel = [r for r in rows if r["set"] == s and r["method"] == m]
            ax.plot([100 * r["rate"] for r in sel], [r["median_mm"] for r in sel], marker="o", label=m)
        if extra is not None:
            extra(ax, s)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
