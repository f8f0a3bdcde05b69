"""One PNG per claim, laid out as the paper's figure: learning curves (IQM with its 95 % band,
one panel per env or per parameter group), variants (mean and 95 % interval per variant, one
panel per env), and the toy (the paths of mu for KL and W1 from both starts, every seed). Runs of
a million steps or more also get every seed's running mean (`seeds`), where a late decline or a
brief collapse shows that an IQM over a step grid smooths away."""

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from benchmark.claims import TUNED  # noqa: E402
from benchmark.stats import running_means  # noqa: E402


def _grid(n):
    cols = min(n, 4 if n != 3 else 3)
    return math.ceil(n / cols), cols


def _styles(arms):
    """A colour per arm, shared by its `default` and `tuned` variants (beyond ten arms the default cycle
    repeats colours); where both are drawn, the `default` one dashed, to tell them apart (which of the two a
    comparison rests on is its `rests_on`, benchmark/claims.py)."""
    bases = list(dict.fromkeys(a.removesuffix(TUNED) for a in arms))
    return {
        a: dict(
            color=f"C{bases.index(a.removesuffix(TUNED))}",
            linestyle="--" if not a.endswith(TUNED) and a + TUNED in arms else "-",
        )
        for a in arms
    }


def curves(path, title, panels):
    """panels: [(panel title, {arm: (grid, est(3, steps))})]."""
    rows, cols = _grid(len(panels))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax, (ptitle, arms) in zip(axes.flat, panels):
        styles = _styles(arms)
        for arm, (grid, est) in arms.items():
            ax.plot(grid, est[0], label=arm, **styles[arm])
            ax.fill_between(grid, est[1], est[2], color=styles[arm]["color"], alpha=0.2, linewidth=0)
        if not arms:
            ax.text(0.5, 0.5, "no results stored", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(ptitle)
        ax.set_xlabel("time steps")
        ax.set_ylabel("episode return (IQM, 95 % CI)")
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
        if arms:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def seeds(path, title, panels, episodes):
    """panels: [(panel title, {arm: [curve of each seed]})], a curve [(step, return)] per episode: every
    seed's running mean of `episodes` episodes, a colour per arm."""
    rows, cols = _grid(len(panels))
    fig, axes = plt.subplots(rows, cols, figsize=(8 * cols, 4 * rows), squeeze=False)
    for ax, (ptitle, arms) in zip(axes.flat, panels):
        styles = _styles(arms)
        for arm, curves in arms.items():
            for i, curve in enumerate(curves):
                ends, means = running_means(curve, episodes)
                ax.plot(ends, means, linewidth=0.7, label=arm if i == 0 else None, **styles[arm])
        ax.set_title(ptitle)
        ax.set_xlabel("time steps")
        ax.set_ylabel(f"mean return of {episodes} episodes")
        if arms:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def variants(path, title, panels):
    """panels: [(env, variant names, {arm: est(3, variants)})], variant 0 the original."""
    rows, cols = _grid(len(panels))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax, (env, names, arms) in zip(axes.flat, panels):
        x = np.arange(len(names))
        styles = _styles(arms)
        for arm, est in arms.items():
            ax.plot(x, est[0], marker="o", label=arm, **styles[arm])
            ax.fill_between(x, est[1], est[2], color=styles[arm]["color"], alpha=0.2, linewidth=0)
        ax.set_xticks(x)
        ax.set_xticklabels(["orig."] + [str(i) for i in range(1, len(names))] if names else [])
        if not arms:
            ax.text(0.5, 0.5, "no variants' evaluation stored", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(env)
        ax.set_xlabel("variant (0: original)")
        ax.set_ylabel("evaluation return (mean, 95 % CI)")
        if arms:
            ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def toy(path, title, results):
    """results: the stored fig1 results, one per seed, each with its four runs."""
    weights = np.array([0.1, 0.2, 0.7])
    means = np.array([[0.0, 0.0], [20.0, 20.0], [-10.0, 20.0]])
    variances = np.array([[2.0, 2.0], [3.0, 3.0], [1.0, 1.5]])
    xs, ys = np.meshgrid(np.linspace(-20, 30, 200), np.linspace(-10, 30, 200))
    pts = np.stack([xs, ys], -1)[..., None, :]
    dens = (weights * np.exp(-0.5 * ((pts - means) ** 2 / variances).sum(-1)) / (2 * np.pi * np.sqrt(variances.prod(-1)))).sum(
        -1
    )
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, loss in zip(axes, ("kl", "w1")):
        ax.contourf(xs, ys, np.log(dens + 1e-12), levels=20, cmap="Blues", vmin=-20)
        for res in results:
            for run in res["toy"]:
                if run["loss"] != loss:
                    continue
                p = np.array(run["path"])
                color = "tab:red" if run["start_name"] == "a" else "tab:orange"
                ax.plot(p[:, 0], p[:, 1], color=color, linewidth=1)
                ax.plot(*p[0], "ko", markersize=3)
                ax.plot(*p[-1], "x", color=color, markersize=7)
        ax.set_title({"kl": "KL[q||p]", "w1": "W1[q, p]"}[loss] + f": paths of mu ({len(results)} seed(s))")
        ax.set_aspect("equal")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
