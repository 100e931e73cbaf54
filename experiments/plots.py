"""PNG plots of a run: the learning curve, and point-robot trajectories as in the paper's Fig. 3."""

from __future__ import annotations

import os
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _run_label(row: dict, swept: list[str]) -> str:
    return ", ".join([f"seed {row['seed']}"] + [f"{k}={row[k]:g}" for k in swept])


def learning_curve(rows: list[dict], swept: list[str], path: str, title: str) -> None:
    """adapt_return against env steps, one line per run (seed and swept values); with eval_belief=chain the
    chained protocol's adapt_return dashed beside it in the same colour."""
    runs: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        runs[_run_label(row, swept)].append(row)
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, rs in runs.items():
        rs = sorted(rs, key=lambda r: r["epoch"])
        steps = [r["env_steps"] for r in rs]
        (line,) = ax.plot(steps, [r["adapt_return"] for r in rs], label=label)
        if "adapt_return_chain" in rs[0]:
            ax.plot(steps, [r["adapt_return_chain"] for r in rs], ls="--", color=line.get_color(),
                    label=f"{label} (chain)")
    ax.set_xlabel("env steps collected for training")
    ax.set_ylabel("adapt_return (test tasks)")
    ax.set_title(title)
    if len(runs) <= 10:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def trajectories(results: dict, goals: np.ndarray, path: str, title: str, radius: float | None = None) -> None:
    """Exploration episodes dashed, the adaptation episode solid, one colour per test task."""
    fig, ax = plt.subplots(figsize=(5, 5))
    theta = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(theta), np.sin(theta), color="0.85", lw=1)
    colours = plt.cm.tab10(np.arange(len(goals)) % 10)
    for i, goal in enumerate(goals):
        c = colours[i]
        for e in range(results["explore_position"].shape[1]):
            valid = results["explore_valid"][i, e] > 0
            p = np.concatenate([np.zeros((1, 2)), results["explore_position"][i, e][valid]])
            ax.plot(p[:, 0], p[:, 1], ls="--", color=c, alpha=0.6, lw=1)
        valid = results["adapt_valid"][i] > 0
        p = np.concatenate([np.zeros((1, 2)), results["adapt_position"][i][valid]])
        ax.plot(p[:, 0], p[:, 1], color=c, lw=2)
        ax.scatter([goal[0]], [goal[1]], color=c, marker="*", s=120, edgecolor="k", zorder=3)
        if radius is not None:
            ax.add_patch(plt.Circle(tuple(goal), radius, color=c, alpha=0.15))
    ax.set_aspect("equal")
    lim = max(1.3, float(np.abs(results["adapt_position"]).max()) + 0.1)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_plots(out_dir: str, rows: list[dict], swept: list[str], env_name: str, algo: str,
                traj: tuple | None) -> list[str]:
    paths = []
    if rows:
        p = os.path.join(out_dir, "learning_curve.png")
        learning_curve(rows, swept, p, f"{algo} on {env_name}")
        paths.append(p)
    if traj is not None:
        results, tasks = traj
        p = os.path.join(out_dir, "trajectories.png")
        radius = 0.2 if env_name == "sparse-point-robot" else None
        trajectories(results, np.asarray(tasks.goal), p,
                     f"{algo}: exploration (dashed), adaptation (solid)", radius)
        paths.append(p)
    return paths
