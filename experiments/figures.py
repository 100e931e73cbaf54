"""Figures of a report, drawn from grouped runs (experiments.rundirs): Fig. 5's learning curves, Fig. 4's
embeddings (from each run directory's embeddings.npz) and the ablations of Figs. 7-10."""

from __future__ import annotations

import dataclasses
import json
import math
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from experiments import stats  # noqa: E402
from experiments.rundirs import Group, ReportError, _show  # noqa: E402

ALGO_COLOURS = {"globex": "tab:blue", "pearl": "tab:orange"}
VARIANT_STYLES = ("-", "--", ":", "-.")
# Metrics with a range: their CI bands are clipped to it (a Student-t band over 3 seeds of a rate near 0 reaches
# below 0).
METRIC_RANGES = {"success_rate": (0.0, 1.0)}


def curve(group: Group, metric: str = "adapt_return") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(env steps, mean, CI low, CI high) over the group's seeds at each epoch that every run evaluated.

    The band is the Student-t 95% interval of each point; with one seed it collapses onto the mean. A metric of
    METRIC_RANGES (success_rate) has its band clipped to its range.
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
    x, mean, low, high = (np.asarray(v, dtype=float) for v in (x, mean, low, high))
    if metric in METRIC_RANGES:
        low, high = (np.clip(v, *METRIC_RANGES[metric]) for v in (low, high))
    return x, mean, low, high


def _colours(groups: list[Group]) -> dict[str, str]:
    others = [a for a in dict.fromkeys(g.algo for g in groups) if a not in ALGO_COLOURS]
    # The cycle's colours are hex strings and ALGO_COLOURS' are names: compare them as hex.
    taken = {matplotlib.colors.to_hex(c) for c in ALGO_COLOURS.values()}
    spare = [c for c in plt.rcParams["axes.prop_cycle"].by_key()["color"] if matplotlib.colors.to_hex(c) not in taken]
    return dict(ALGO_COLOURS, **{a: spare[i % len(spare)] for i, a in enumerate(others)})


def learning_curves(groups: list[Group], stem: str, metric: str = "adapt_return") -> list[str]:
    """Fig. 5: one panel per env, one colour per algorithm; writes stem.png and stem.pdf and returns their paths.

    An env's ablation variants are left to their own figures where the env has groups that depart from nothing
    (the main comparison); otherwise each variant gets a line style. With metric success_rate (`success_curves`)
    the curves are that metric's.
    """
    envs = list(dict.fromkeys(g.env for g in groups))
    ylabel = "adapt_return (test tasks)" if metric == "adapt_return" else f"{metric} (test tasks)"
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
            x, mean, low, high = curve(g, metric)
            ax.plot(x, mean, color=colours[g.algo], ls=style, label=f"{g.label} ({len(g.seeds)} seeds)")
            ax.fill_between(x, low, high, color=colours[g.algo], alpha=0.2, lw=0)
        ax.set_title(env)
        ax.xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())
        ax.set_xlabel("env steps collected for training")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(envs):]:
        ax.set_visible(False)
    fig.suptitle(f"{metric}: mean over seeds, {stats.CONFIDENCE:.0%} CI band")
    fig.tight_layout()
    return _save(fig, stem)


def success_curves(groups: list[Group], stem: str) -> list[str]:
    """Fig. 5's companion for envs with a success flag (MetaWorld): success_rate against env steps, for the
    groups every row of whose runs has it; nothing (no file) where no group has it."""
    mine = [g for g in groups if all("success_rate" in row for run in g.runs for row in run.rows)]
    return learning_curves(mine, stem, "success_rate") if mine else []


def _save(fig, stem: str) -> list[str]:
    paths = [f"{stem}.png", f"{stem}.pdf"]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


def slug(text: str) -> str:
    """A file-name part from a label: "globex, c_mi=0.05" -> "globex_c_mi-0.05"."""
    text = text.replace(", ", "_").replace("=", "-").replace(" ", "-")
    return "".join(c if c.isalnum() or c in "._-" else "-" for c in text)


# ---- Fig. 4: the global and local embeddings ---------------------------------------------------------------

EMBEDDINGS_FILE = "embeddings.npz"
TSNE_SEED = 0
LOCAL_TASKS = 3  # tasks of each run drawn along the adaptation episode


def tsne_perplexity(n: int) -> float:
    """t-SNE's perplexity for n points: scikit-learn's default of 30 from n = 91 on, else (n - 1) / 3, so that a
    point's effective neighbourhood is about a third of the other points (scikit-learn requires perplexity < n;
    a test set has 2 to 30 tasks)."""
    return min(30.0, (n - 1) / 3)


def tsne(points: np.ndarray) -> np.ndarray:
    """2-D t-SNE of points [n, L]: scikit-learn's exact method (a test set's few tasks need no Barnes-Hut
    approximation, whose threads took 12 s for 8 points on the shared 2-core CPU), random_state TSNE_SEED, PCA
    initialisation where there are two directions to take."""
    from sklearn.manifold import TSNE  # seconds to import: only when a Fig. 4 is drawn

    points = np.asarray(points, dtype=np.float64)
    n, dim = points.shape
    init = "pca" if min(n, dim) >= 2 and np.ptp(points, axis=0).max() > 0 else "random"
    return TSNE(n_components=2, perplexity=tsne_perplexity(n), method="exact", init=init,
                random_state=TSNE_SEED).fit_transform(points)


@dataclasses.dataclass
class Embeddings:
    """One run directory's embeddings.npz (experiments.evaluate --embeddings), by run."""

    path: str
    zg_mu: np.ndarray  # [R, T, L]
    zl_mu: np.ndarray | None  # [R, T, H, L]; None for PEARL
    param: np.ndarray | None  # [R, T]
    param_name: str | None
    signal: np.ndarray | None  # [R, T, H]
    signal_name: str | None
    index: dict[tuple, int]  # run key (seed, ((swept field, value), ...)) -> r


def run_key(seed: int, swept: dict) -> tuple:
    return int(seed), tuple(sorted((k, float(v)) for k, v in swept.items()))


def load_embeddings(path: str) -> Embeddings:
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        runs = [json.loads(str(s)) for s in data["runs"]]
        index = {run_key(r.pop("seed"), r): i for i, r in enumerate(runs)}
        zg = np.asarray(data["zg_mu"], dtype=float)
        arrays = {k: np.asarray(data[k], dtype=float) if k in data else None for k in ("zl_mu", "param", "signal")}
        shapes = {"zg_mu": (len(runs), None, None), "zl_mu": (len(runs), zg.shape[1], None, zg.shape[2]),
                  "param": (len(runs), zg.shape[1]), "signal": (len(runs), zg.shape[1], None)}
        for k, want in shapes.items():
            have = zg if k == "zg_mu" else arrays[k]
            if have is not None and (have.ndim != len(want) or any(w not in (None, h) for w, h in zip(want,
                                                                                                     have.shape))):
                raise ValueError(f"{k} has shape {have.shape}, not {want} (None: any) for {len(runs)} runs")
        if arrays["zl_mu"] is not None and arrays["signal"] is not None and (
                arrays["zl_mu"].shape[2] != arrays["signal"].shape[2]):
            raise ValueError(f"zl_mu has {arrays['zl_mu'].shape[2]} steps and signal {arrays['signal'].shape[2]}")
    except (OSError, KeyError, ValueError, TypeError, json.JSONDecodeError) as e:
        raise ReportError(f"embeddings: {path} is damaged ({type(e).__name__}: {e})") from None
    name = {k: str(data[f"{k}_name"]) if f"{k}_name" in data else None for k in ("param", "signal")}
    return Embeddings(path, zg, arrays["zl_mu"], arrays["param"], name["param"] if arrays["param"] is not None
                      else None, arrays["signal"], name["signal"] if arrays["signal"] is not None else None, index)


def _run_title(run) -> str:
    return f"seed {run.seed}" + "".join(f", {k}={v:g}" for k, v in sorted(run.swept.items()))


def _spread_tasks(param: np.ndarray | None, n_tasks: int, k: int) -> list[int]:
    """k tasks spread over the task parameter's range (the lowest, the highest and between), else the first k."""
    if param is None:
        return list(range(min(k, n_tasks)))
    order = np.argsort(param, kind="stable")
    picks = np.round(np.linspace(0, n_tasks - 1, min(k, n_tasks))).astype(int)
    return [int(order[i]) for i in dict.fromkeys(picks)]


@dataclasses.dataclass
class Fig4:
    """What one group's Fig. 4 drew: its runs, each run's t-SNE coordinates [T, 2] and the tasks of panel (b)."""

    group: Group
    runs: list  # the group's runs that have embeddings, by seed
    coords: list[np.ndarray | None]
    colour_by: str  # the colour bar's name: the task parameter's (param_name), else "test task index"
    local_tasks: list[list[int]]
    paths: list[str]


def draw_tsne(group: Group, entries: list, stem: str) -> tuple[list[np.ndarray | None], str, list[str]]:
    """Fig. 4 (a): per run, the t-SNE of the adapted global posterior means of its test tasks, coloured by the
    task parameter (one colour scale over the group's runs)."""
    cols = min(3, len(entries))
    rows = math.ceil(len(entries) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols + 0.8, 3.8 * rows), squeeze=False)
    named = all(e.param is not None for _, e, _ in entries)
    name = entries[0][1].param_name if named else "test task index"
    values = [e.param[r] if named else np.arange(e.zg_mu.shape[1], dtype=float) for _, e, r in entries]
    lo, hi = min(v.min() for v in values), max(v.max() for v in values)
    if name == "goal angle":  # evaluate's angles lie in [0, 2 pi): a cyclic map over the whole circle
        norm, cmap = matplotlib.colors.Normalize(0, 2 * np.pi), plt.get_cmap("twilight")
    else:
        norm, cmap = matplotlib.colors.Normalize(lo, hi if hi > lo else lo + 1), plt.get_cmap("viridis")
    coords = []
    for ax, (run, e, r), c in zip(axes.flat, entries, values):
        zg = e.zg_mu[r]
        xy = tsne(zg) if len(zg) >= 2 else None
        coords.append(xy)
        if xy is not None:
            ax.scatter(xy[:, 0], xy[:, 1], c=c, cmap=cmap, norm=norm, s=28, edgecolors="k", linewidths=0.3)
        else:
            ax.text(0.5, 0.5, "one task: no t-SNE", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(f"{_run_title(run)}\n{len(zg)} test tasks, perplexity {tsne_perplexity(len(zg)):.3g}",
                     fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in list(axes.flat)[len(entries):]:
        ax.set_visible(False)
    fig.colorbar(matplotlib.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes.ravel().tolist(), label=name)
    fig.suptitle(f"Fig. 4 (a): t-SNE of the adapted z_g posterior means, {group.env}, {group.label}",
                 fontsize=10)
    return coords, name, _save(fig, stem)


def draw_local(group: Group, entries: list, stem: str, k: int = LOCAL_TASKS) -> tuple[list[list[int]], list[str]]:
    """Fig. 4 (b): per run (a row) and for k tasks (columns), each z_l dimension's mean at each step of the
    adaptation episode, and on a twin axis the signal it should track (distance to the goal, velocity error)."""
    cols = min(k, max(e.zl_mu.shape[1] for _, e, _ in entries))
    fig, axes = plt.subplots(len(entries), cols, figsize=(4.4 * cols, 2.9 * len(entries)), squeeze=False)
    picked = []
    for row, (run, e, r) in zip(axes, entries):
        tasks = _spread_tasks(None if e.param is None else e.param[r], e.zl_mu.shape[1], k)
        picked.append(tasks)
        for ax, t in zip(row, tasks):
            zl = e.zl_mu[r, t]  # [H, L]
            steps = np.arange(1, zl.shape[0] + 1)
            for d in range(zl.shape[1]):
                ax.plot(steps, zl[:, d], lw=1.2, label=f"z_l[{d}]")
            ax.set_xlabel("step t of the adaptation episode", fontsize=8)
            ax.set_ylabel("mean of q_l(z_l | c_{t-1})", fontsize=8)
            title = _run_title(run) + (f", {e.param_name} {e.param[r, t]:.2f}" if e.param is not None
                                       else f", test task {t}")
            ax.set_title(title, fontsize=9)
            ax.grid(alpha=0.3)
            if e.signal is not None:
                twin = ax.twinx()
                twin.plot(steps, e.signal[r, t], color="k", ls="--", lw=1.5, label=e.signal_name)
                twin.set_ylabel(e.signal_name, fontsize=8)
                if ax is row[0]:
                    handles = ax.get_legend_handles_labels()
                    extra = twin.get_legend_handles_labels()
                    ax.legend(handles[0] + extra[0], handles[1] + extra[1], fontsize=6, loc="best")
            elif ax is row[0]:
                ax.legend(fontsize=6)
        for ax in row[len(tasks):]:
            ax.set_visible(False)
    fig.suptitle(f"Fig. 4 (b): the local embedding along the adaptation episode, {group.env}, {group.label}",
                 fontsize=10)
    fig.tight_layout()
    return picked, _save(fig, stem)


def embedding_figures(groups: list[Group], out_dir: str) -> tuple[list[Fig4], list[str]]:
    """Fig. 4 of every group with embeddings (fig4_<env>_<group>_tsne and, where there is a local embedding,
    _local, .png and .pdf), and notes on the run directories and runs left out."""
    notes: list[str] = []
    loaded: dict[str, Embeddings] = {}
    without = []
    for d in dict.fromkeys(r.dir for g in groups for r in g.runs):
        path = os.path.join(d, EMBEDDINGS_FILE)
        if os.path.exists(path):
            loaded[d] = load_embeddings(path)
        else:
            without.append(d)
    if without:
        notes.append(f"no Fig. 4 from {', '.join(without)}: no {EMBEDDINGS_FILE} there (`python -m "
                     "experiments.evaluate RUN_DIR --tasks test --embeddings` writes it where the checkpoint is)")
    out = []
    stems: set[str] = set()
    for g in groups:
        entries, lacking = [], []
        for run in g.runs:
            e = loaded.get(run.dir)
            r = None if e is None else e.index.get(run_key(run.seed, run.swept))
            if r is not None:
                entries.append((run, e, r))
            elif e is not None:
                lacking.append(run.where())
        if lacking:
            notes.append(f"{g.env}, {g.label}: Fig. 4 leaves out {', '.join(lacking)}, which its "
                         f"{EMBEDDINGS_FILE} does not cover")
        if not entries:
            continue
        stem = base = os.path.join(out_dir, f"fig4_{g.env}_{slug(g.label)}")
        i = 2
        while stem in stems:
            stem, i = f"{base}-{i}", i + 1
        stems.add(stem)
        if len({e.param_name for _, e, _ in entries}) > 1 or any(e.param is None for _, e, _ in entries):
            notes.append(f"{g.env}, {g.label}: Fig. 4's t-SNE is coloured by the test task's index, since its "
                         f"{EMBEDDINGS_FILE} has no task parameter")
        coords, colour_by, paths = draw_tsne(g, entries, f"{stem}_tsne")
        with_local = [x for x in entries if x[1].zl_mu is not None]
        tasks = []
        if with_local:
            tasks, more = draw_local(g, with_local, f"{stem}_local")
            paths += more
            if any(x[1].signal is None for x in with_local):
                notes.append(f"{g.env}, {g.label}: Fig. 4 (b) has no signal beside the local embedding, since "
                             f"{EMBEDDINGS_FILE} has none for {g.env} (evaluate's local_signal)")
        else:
            notes.append(f"{g.env}, {g.label}: no Fig. 4 (b), since its {EMBEDDINGS_FILE} has no local embedding "
                         "(zl_mu; PEARL has none)")
        out.append(Fig4(g, [x[0] for x in entries], coords, colour_by, tasks, paths))
    return out, notes


# ---- Figs. 7-10: ablations -------------------------------------------------------------------------------------

# The paper's ablation figures: (number, name, variant fields, title). Fig. 10's four variants (section V-D)
# cross two fields, so the two are one ablation.
KNOWN_ABLATIONS = (
    (7, "c_mi", ("c_mi",), "MI ablation"),
    (8, "local_encoder", ("local_encoder",), "local encoder structure"),
    (9, "local_prior", ("local_prior",), "local encoder prior"),
    (10, "sample_embedding", ("sample_global_embedding", "sample_local_embedding"), "embedding sampling"),
)
VALUE_NAMES = {
    "local_encoder": {"mlp": "MLP", "gru": "RNN (GRU)"},
    "local_prior": {"previous": "previous step", "normal": "N(0, I)"},
}
FIG10_NAMES = {  # (sample_global_embedding, sample_local_embedding) -> section V-D's name
    (True, True): "GLOBEX (both sampled)",
    (False, True): "global z not sampled",
    (True, False): "local z not sampled",
    (False, False): "both z not sampled",
}


@dataclasses.dataclass
class Bar:
    """One bar of an ablation's final-performance chart, as drawn: the height and the error bar's ends."""

    label: str
    height: float  # the mean over seeds of each seed's final performance
    low: float  # the drawn error bar (the Student-t 95% interval; low == high == height with one seed)
    high: float
    seeds: list[int]


@dataclasses.dataclass
class Ablation:
    """Groups of one env, algorithm and preset that differ only in the ablation's fields."""

    number: int | None  # the paper's figure (7-10), None for another field
    name: str
    fields: tuple[str, ...]
    title: str
    env: str
    algo: str
    preset: str
    fixed: tuple[tuple[str, object], ...]  # the other variant fields, the same in every group
    groups: list[Group]  # in the order of their values
    stem: str = ""
    bars: list[Bar] = dataclasses.field(default_factory=list)
    paths: list[str] = dataclasses.field(default_factory=list)

    def values(self, g: Group) -> tuple:
        v = dict(g.variant)
        return tuple(v[f] for f in self.fields)

    def value_label(self, g: Group) -> str:
        values = self.values(g)
        if self.name == "sample_embedding":
            full = dict(zip(self.fields, values))
            key = (full.get("sample_global_embedding", True), full.get("sample_local_embedding", True))
            if key in FIG10_NAMES:
                return FIG10_NAMES[key]
        parts = []
        for f, v in zip(self.fields, values):
            named = VALUE_NAMES.get(f, {}).get(v)
            parts.append(named if named and len(self.fields) == 1 else f"{f}={_show(v)}")
        return ", ".join(parts)


def _value_order(ab_name: str, fields: tuple[str, ...], values: tuple):
    if ab_name == "sample_embedding":
        full = dict(zip(fields, values))
        key = (full.get("sample_global_embedding", True), full.get("sample_local_embedding", True))
        return (list(FIG10_NAMES).index(key) if key in FIG10_NAMES else len(FIG10_NAMES),)
    out = []
    for f, v in zip(fields, values):
        names = list(VALUE_NAMES.get(f, {}))
        if v in names:
            out.append((0, names.index(v), ""))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append((1, float(v), ""))
        else:
            out.append((2, 0.0, str(v)))
    return tuple(out)


def find_ablations(groups: list[Group]) -> list[Ablation]:
    """Every set of two or more groups of one env, algorithm and preset whose variant fields differ in one
    ablation's fields only (the paper's four, each variant field not among them on its own), with file stems:
    fig<N>_<name>_<env> (or ablation_<field>_<env>), plus the algorithm, preset or fixed values where several
    ablations would otherwise share a name."""
    if not groups:
        return []
    vary = [k for k, _ in groups[0].variant]
    units = [(n, name, tuple(f for f in fields if f in vary), title) for n, name, fields, title in KNOWN_ABLATIONS]
    units = [u for u in units if u[2]]
    known = {f for _, _, fields, _ in KNOWN_ABLATIONS for f in fields}
    units += [(None, f, (f,), f"ablation of {f}") for f in vary if f not in known]
    found = []
    for key in dict.fromkeys((g.env, g.algo, g.preset) for g in groups):
        mine = [g for g in groups if (g.env, g.algo, g.preset) == key]
        for number, name, fields, title in units:
            classes: dict[tuple, list[Group]] = {}
            for g in mine:
                fixed = tuple((k, v) for k, v in g.variant if k not in fields)
                classes.setdefault(fixed, []).append(g)
            for fixed, members in classes.items():
                if len(members) < 2:
                    continue
                ab = Ablation(number, name, fields, title, *key, fixed, members)
                members.sort(key=lambda g: _value_order(name, fields, ab.values(g)))
                found.append(ab)
    by_base: dict[str, list[Ablation]] = {}
    for ab in found:
        prefix = f"fig{ab.number}" if ab.number is not None else "ablation"
        by_base.setdefault(f"{prefix}_{ab.name}_{ab.env}", []).append(ab)
    for base, abs_ in by_base.items():
        for ab in abs_:
            parts = [base]
            if len({a.algo for a in abs_}) > 1:
                parts.append(ab.algo)
            if len({a.preset for a in abs_}) > 1:
                parts.append(f"{ab.preset}-preset")
            for i, (field, value) in enumerate(ab.fixed):
                if len({a.fixed[i][1] for a in abs_ if len(a.fixed) > i}) > 1:
                    parts.append(slug(f"{field}={_show(value)}"))
            ab.stem = "_".join(parts)
    return found


def draw_ablation(ab: Ablation, stem: str) -> list[Bar]:
    """One ablation's figure: adapt_return against env steps (mean over seeds, 95% CI band, one colour per
    value) beside a bar chart of final performance (the mean over seeds of each seed's mean over its last 10
    evaluations, with the Student-t 95% interval and each seed's value as a dot). Returns the bars as drawn."""
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.5, 4), gridspec_kw=dict(width_ratios=[3, 2]))
    finals = []
    for i, g in enumerate(ab.groups):
        colour = colours[i % len(colours)]
        x, mean, low, high = curve(g)
        ax.plot(x, mean, color=colour, label=f"{ab.value_label(g)} ({len(g.seeds)} seeds)")
        ax.fill_between(x, low, high, color=colour, alpha=0.2, lw=0)
        per_seed = g.scalar("adapt_return")
        finals.append(([per_seed[s] for s in g.seeds], stats.mean_ci([per_seed[s] for s in g.seeds])))
    ax.xaxis.set_major_formatter(matplotlib.ticker.EngFormatter())
    ax.set_xlabel("env steps collected for training")
    ax.set_ylabel("adapt_return (test tasks)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    pos = np.arange(len(ab.groups))
    heights = [iv.estimate for _, iv in finals]
    err = np.array([[iv.estimate - (iv.estimate if iv.low is None else iv.low) for _, iv in finals],
                    [(iv.estimate if iv.high is None else iv.high) - iv.estimate for _, iv in finals]])
    container = bx.bar(pos, heights, yerr=err, capsize=4, color=[colours[i % len(colours)] for i in pos],
                       alpha=0.8, error_kw=dict(lw=1.2))
    for i, (values, _) in enumerate(finals):
        bx.scatter(np.full(len(values), i) + np.linspace(-0.15, 0.15, len(values)), values, color="k", s=10,
                   zorder=3)
    bx.axhline(0, color="k", lw=0.6)
    bx.set_xticks(pos, [ab.value_label(g) for g in ab.groups], rotation=20, ha="right", fontsize=7)
    bx.set_ylabel(f"final adapt_return (last {stats.LAST_EVALUATIONS} evaluations)")
    bx.grid(alpha=0.3, axis="y")
    segments = container.errorbar.lines[2][0].get_segments()  # one [[x, low], [x, high]] per bar, as drawn
    bars = [Bar(ab.value_label(g), float(p.get_height()), float(min(s[:, 1])), float(max(s[:, 1])), g.seeds)
            for g, p, s in zip(ab.groups, container.patches, segments)]
    fixed = "".join(f", {k}={_show(v)}" for k, v in ab.fixed)
    number = f"Fig. {ab.number}: " if ab.number is not None else ""
    fig.suptitle(f"{number}{ab.title}, {ab.env} ({ab.algo}, {ab.preset} preset{fixed}): mean over seeds, "
                 f"{stats.CONFIDENCE:.0%} CI", fontsize=10)
    fig.tight_layout()
    ab.paths = _save(fig, stem)
    ab.bars = bars
    return bars


def ablation_figures(groups: list[Group], out_dir: str) -> list[Ablation]:
    """Figs. 7-10 (and a figure for any other variant field): every ablation find_ablations finds, drawn."""
    found = find_ablations(groups)
    for ab in found:
        draw_ablation(ab, os.path.join(out_dir, ab.stem))
    return found
