"""Figures of a report, drawn from grouped runs (experiments.rundirs): Fig. 5's learning curves."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import stats  # noqa: E402
from experiments.rundirs import Group  # noqa: E402

ALGO_COLOURS = {"globex": "tab:blue", "pearl": "tab:orange"}
VARIANT_STYLES = ("-", "--", ":", "-.")


def curve(group: Group, metric: str = "adapt_return") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, CI low, CI high) over the group's seeds at each epoch that every run evaluated.

    The band is the Student-t 95% interval of each point; with one seed it collapses onto the mean.
    """
    per_run = [{r["epoch"]: r for r in run.rows} for run in group.runs]
    epochs = sorted(set.intersection(*(set(rows) for rows in per_run)))
    x, mean, low, high = [], [], [], []
    for e in epochs:
        iv = stats.mean_ci([rows[e][metric] for rows in per_run])
        x.append(per_run[0][e]["env_steps"])
        mean.append(iv.estimate)
        low.append(iv.estimate if iv.low is None else iv.low)
        high.append(iv.estimate if iv.high is None else iv.high)
    return tuple(np.asarray(v, dtype=float) for v in (x, mean, low, high))


def _colours(groups: list[Group]) -> dict[str, str]:
    others = [a for a in dict.fromkeys(g.algo for g in groups) if a not in ALGO_COLOURS]
    spare = [c for c in plt.rcParams["axes.prop_cycle"].by_key()["color"] if c not in ALGO_COLOURS.values()]
    return dict(ALGO_COLOURS, **{a: spare[i % len(spare)] for i, a in enumerate(others)})


def learning_curves(groups: list[Group], stem: str) -> list[str]:
    """Fig. 5: one panel per env, one colour per algorithm; writes stem.png and stem.pdf and returns their paths.

    An env's ablation variants are left to their own figures where the env has groups that depart from nothing
    (the main comparison); otherwise each variant gets a line style.
    """
    envs = list(dict.fromkeys(g.env for g in groups))
    cols = min(3, len(envs))
    rows = math.ceil(len(envs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 3.6 * rows), squeeze=False)
    colours = _colours(groups)
    for ax, env in zip(axes.flat, envs):
        styles: dict[str, int] = {}
        mine = [g for g in groups if g.env == env]
        for g in [g for g in mine if not g.departs] or mine:
            style = VARIANT_STYLES[styles.setdefault(g.algo, 0) % len(VARIANT_STYLES)]
            styles[g.algo] += 1
            x, mean, low, high = curve(g)
            ax.plot(x, mean, color=colours[g.algo], ls=style, label=f"{g.label} ({len(g.seeds)} seeds)")
            ax.fill_between(x, low, high, color=colours[g.algo], alpha=0.2, lw=0)
        ax.set_title(env)
        ax.set_xlabel("env steps collected for training")
        ax.set_ylabel("adapt_return (test tasks)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(envs):]:
        ax.set_visible(False)
    fig.suptitle(f"adapt_return: mean over seeds, {stats.CONFIDENCE:.0%} CI band")
    fig.tight_layout()
    paths = [f"{stem}.png", f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths
