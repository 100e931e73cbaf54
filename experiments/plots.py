"""Plots: a run's learning curve and point-robot trajectories (written by experiments.train), and the paper's
Fig. 3 from two trained runs.

    python -m experiments.plots fig3 RUN_GLOBEX RUN_PEARL [--out FILE] [--tasks N]
        [--member-globex seed=S,FIELD=V] [--member-pearl seed=S,FIELD=V]

fig3 loads each run directory's latest checkpoint (its first run, or the seed and sweep member that
--member-globex / --member-pearl name, e.g. `seed=0,beta_g=4`) and draws, side by
side, GLOBEX and PEARL on the first N (4-6, default 5) test tasks: the two exploration episodes dashed, then
10 adaptation trajectories per task, each with its own z_g sampled from the posterior of that exploration
(the paper's §V-A), under the run's eval_belief. Writes FILE (default fig3.png) and the same figure as PDF
beside it. Keys are fixed, so the figure is reproducible.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _run_label(row: dict, swept: list[str]) -> str:
    return ", ".join([f"seed {row['seed']}"] + [f"{k}={row[k]:g}" for k in swept])


def learning_curve(rows: list[dict], swept: list[str], path: str, title: str) -> None:
    """adapt_return against env steps, one line per run (seed and swept values); with eval_belief=chain the
    chained protocol's adapt_return dashed beside it in the same colour. Where the rows have success_rate (envs
    with a success flag), a second panel shows it the same way."""
    runs: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        runs[_run_label(row, swept)].append(row)
    metrics = ["adapt_return"] + ["success_rate"] * ("success_rate" in rows[0])
    fig, axes = plt.subplots(1, len(metrics), figsize=(6 * len(metrics), 4), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        for label, rs in runs.items():
            rs = sorted(rs, key=lambda r: r["epoch"])
            steps = [r["env_steps"] for r in rs]
            (line,) = ax.plot(steps, [r[metric] for r in rs], label=label)
            if f"{metric}_chain" in rs[0]:
                ax.plot(steps, [r[f"{metric}_chain"] for r in rs], ls="--", color=line.get_color(),
                        label=f"{label} (chain)")
        ax.set_xlabel("env steps collected for training")
        ax.set_ylabel(f"{metric} (test tasks)")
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


# ---------------------------------------------------------------------------
# Fig. 3 (§V-A): exploration and adaptation trajectories of two trained runs
# ---------------------------------------------------------------------------

FIG3_TASKS = (4, 6)
FIG3_ADAPTATIONS = 10  # "display 10 adaptation trajectories per task ... given z sampled from the posterior"


def parse_member(text: str | None) -> dict[str, float] | None:
    """`seed=0,beta_g=4` -> {"seed": 0.0, "beta_g": 4.0}; None stays None (the directory's first run)."""
    from globex_jax.config import ConfigError

    if text is None:
        return None
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise ConfigError(f"member: expected FIELD=VALUE pairs separated by commas (e.g. seed=0,beta_g=4), "
                              f"got {text!r}") from None
    return out


def member_index(specs, member: dict[str, float] | None, run_dir: str) -> int:
    """The index of the run of `specs` whose seed and swept values are `member` (all of them named)."""
    from globex_jax.config import ConfigError

    if member is None:
        return 0
    labels = [s.as_dict() for s in specs]
    keys = set(labels[0])
    if set(member) != keys:
        raise ConfigError(f"member: the runs of {run_dir} are told apart by {', '.join(sorted(keys))}; "
                          f"got {', '.join(sorted(member))}")
    for i, d in enumerate(labels):
        if all(float(d[k]) == v for k, v in member.items()):
            return i
    raise ConfigError(f"member: {run_dir} has no run with " + ", ".join(f"{k}={v:g}" for k, v in member.items())
                      + "; it has " + "; ".join(s.label() for s in specs))


def fig3_data(run_dir: str, n_tasks: int, adaptations: int = FIG3_ADAPTATIONS,
              member: dict[str, float] | None = None) -> dict:
    """The trajectories Fig. 3 draws for one run in `run_dir` (the first, or `member`), on its first n_tasks
    test tasks.

    Runs the run's own evaluation protocol (eval_belief) on all of its test tasks, then for each of the first
    n_tasks `adaptations` adaptation episodes, each with a key of its own, so that each samples its own z_g from
    the task's posterior (and its own z_l). Returns numpy arrays: goals [n, 2], explore_position [n, E, H, 2],
    explore_valid [n, E, H], adapt_position [n, A, H, 2], adapt_valid [n, A, H], adapt_return [n, A], and the
    run's env, algo, eval_belief, epoch and label.
    """
    import jax

    from envs.point_robot import PointRobot, SparsePointRobot
    from experiments.checkpointed import restore_run
    from globex_jax.config import ConfigError
    from globex_jax.rollout import make_episode_fn

    exp, states, meta = restore_run(run_dir)
    cfg, tr = exp.cfg, exp.trainer
    if not isinstance(exp.env, PointRobot):
        raise ConfigError(f"fig3: {run_dir} is a run on {cfg.env}, not a point robot")
    if cfg.algo not in ("globex", "pearl"):  # Fig. 3 is GLOBEX against PEARL, drawn with GLOBEX's agent
        raise ConfigError(f"fig3: {run_dir} is a run of {cfg.algo}; Fig. 3 draws GLOBEX and PEARL runs")
    if n_tasks > cfg.num_test_tasks:
        raise ConfigError(f"tasks: {n_tasks} test tasks asked for, but {run_dir} has {cfg.num_test_tasks}")
    idx = member_index(exp.specs, member, run_dir)
    one = jax.tree.map(lambda x: x[idx], states)
    evaluate = tr.evaluate_chained if cfg.eval_belief == "chain" else tr.evaluate
    episode = make_episode_fn(tr.agent, deterministic=True, auto_reset=False)

    def trajectories(params, tasks, key):
        k_eval, k_adapt = jax.random.split(key)
        ev = jax.tree.map(lambda x: x[:n_tasks], evaluate(params, tasks, k_eval))
        shown = jax.tree.map(lambda x: x[:n_tasks], tasks)

        def per_task(task, keys, mu, var):  # one posterior, `adaptations` episodes: each samples its own z_g
            return jax.vmap(lambda k: episode(params, task, k, mu, var))(keys)

        keys = jax.random.split(k_adapt, (n_tasks, adaptations))
        return ev, jax.vmap(per_task)(shown, keys, ev["adapt_zg_mu"], ev["adapt_zg_var"])

    ev, adapt = jax.device_get(jax.jit(trajectories)(one.params, one.test_tasks, jax.random.PRNGKey(3)))
    return dict(
        env=cfg.env, algo=cfg.algo, eval_belief=cfg.eval_belief, epoch=meta["epoch"], label=exp.specs[idx].label(),
        goals=np.asarray(one.test_tasks.goal[:n_tasks]),
        radius=SparsePointRobot.goal_radius if isinstance(exp.env, SparsePointRobot) else None,
        explore_position=ev["explore_position"], explore_valid=ev["explore_valid"],
        adapt_position=adapt.position, adapt_valid=adapt.valid, adapt_return=adapt.episode_return,
    )


def _path(position, valid):
    """An episode's positions from the origin (the start) through its valid steps."""
    return np.concatenate([np.zeros((1, 2)), position[valid > 0]])


def fig3_panel(ax, data: dict) -> None:
    from matplotlib.lines import Line2D

    theta = np.linspace(0, 2 * np.pi, 200)
    ax.plot(np.cos(theta), np.sin(theta), color="0.85", lw=1)
    colours = plt.cm.tab10(np.arange(len(data["goals"])) % 10)
    for i, (goal, c) in enumerate(zip(data["goals"], colours)):
        for e in range(data["explore_position"].shape[1]):
            p = _path(data["explore_position"][i, e], data["explore_valid"][i, e])
            ax.plot(p[:, 0], p[:, 1], ls="--", color=c, alpha=0.8, lw=1.2)
        for a in range(data["adapt_position"].shape[1]):
            p = _path(data["adapt_position"][i, a], data["adapt_valid"][i, a])
            ax.plot(p[:, 0], p[:, 1], color=c, alpha=0.5, lw=1.2)
        ax.scatter([goal[0]], [goal[1]], color=c, marker="*", s=220, edgecolor="k", zorder=3)
        if data["radius"] is not None:
            ax.add_patch(plt.Circle(tuple(goal), data["radius"], color=c, alpha=0.15))
    ax.scatter([0.0], [0.0], color="k", marker="o", s=20, zorder=3)
    explored = "the prior" if data["eval_belief"] == "reset" else "the previous test task's posterior"
    ax.legend(handles=[
        Line2D([], [], color="0.3", ls="--", label=f"exploration: {data['explore_position'].shape[1]} episodes, "
                                                     f"z_g ~ {explored}"),
        Line2D([], [], color="0.3", label=f"adaptation: {data['adapt_position'].shape[1]} per task, "
                                          "each z_g ~ posterior"),
        Line2D([], [], color="0.3", marker="*", ls="", markersize=12, markeredgecolor="k", label="goal"),
        Line2D([], [], color="k", marker="o", ls="", markersize=4, label="start"),
    ], loc="upper center", bbox_to_anchor=(0.5, -0.11), ncol=2, fontsize=7)  # below: the paths fill the box
    lim = max(1.4, 0.1 + float(max(np.abs(data["adapt_position"]).max(), np.abs(data["explore_position"]).max())))
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"{data['algo'].upper()} on {data['env']} (epoch {data['epoch']}, {data['label']}, "
                 f"eval_belief={data['eval_belief']})\nmean adaptation return {data['adapt_return'].mean():.2f}",
                 fontsize=9)
    ax.grid(alpha=0.2)


def fig3(runs: list[dict], out: str) -> list[str]:
    """Fig. 3 of the runs' fig3_data side by side; writes out's .png and .pdf. Returns the paths."""
    fig, axes = plt.subplots(1, len(runs), figsize=(5.5 * len(runs), 6.4))
    for ax, data in zip(np.atleast_1d(axes), runs):
        fig3_panel(ax, data)
    fig.suptitle(f"2-D navigation ({runs[0]['env']}): exploration dashed, adaptation solid", fontsize=11)
    fig.tight_layout()
    stem = os.path.splitext(out)[0] if out.endswith((".png", ".pdf")) else out
    paths = [stem + ".png", stem + ".pdf"]
    for p in paths:
        fig.savefig(p, dpi=150)
    plt.close(fig)
    return paths


def parse_tasks(text: str) -> int:
    lo, hi = FIG3_TASKS
    try:
        n = int(text)
    except ValueError:
        n = None
    if n is None or not lo <= n <= hi:
        from globex_jax.config import ConfigError

        raise ConfigError(f"tasks: expected a number of test tasks from {lo} to {hi}, got {text!r}")
    return n


def main(argv: list[str] | None = None) -> int:
    from globex_jax.config import ConfigError

    p = argparse.ArgumentParser(prog="python -m experiments.plots", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    f3 = sub.add_parser("fig3", help="GLOBEX and PEARL trajectories side by side, as the paper's Fig. 3")
    f3.add_argument("run_globex", metavar="RUN_GLOBEX")
    f3.add_argument("run_pearl", metavar="RUN_PEARL")
    f3.add_argument("--out", default="fig3.png", help="the PNG to write; the PDF goes beside it (default fig3.png)")
    f3.add_argument("--tasks", default="5", help=f"test tasks to show, {FIG3_TASKS[0]}-{FIG3_TASKS[1]} (default 5)")
    for algo in ("globex", "pearl"):
        f3.add_argument(f"--member-{algo}", dest=f"member_{algo}", default=None, metavar="seed=S,FIELD=V",
                        help=f"the run of RUN_{algo.upper()} to draw, by its seed and swept values (default: "
                             "its first run)")
    args = p.parse_args(argv)
    try:
        n = parse_tasks(args.tasks)
        out_dir = os.path.dirname(os.path.abspath(args.out))
        if not os.path.isdir(out_dir):
            raise ConfigError(f"out: the directory {out_dir} does not exist")
        members = [parse_member(args.member_globex), parse_member(args.member_pearl)]
        runs = [fig3_data(d, n, member=m) for d, m in zip((args.run_globex, args.run_pearl), members)]
        if runs[0]["env"] != runs[1]["env"]:
            raise ConfigError(f"fig3: {args.run_globex} is on {runs[0]['env']} but {args.run_pearl} on "
                              f"{runs[1]['env']}; Fig. 3 compares one environment")
        if not np.array_equal(runs[0]["goals"], runs[1]["goals"]):
            print("note: the two runs' test tasks differ (another seed or task bank): each panel shows its own",
                  file=sys.stderr)
        paths = fig3(runs, args.out)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print("wrote " + ", ".join(paths))
    return 0


if __name__ == "__main__":
    sys.exit(main())
