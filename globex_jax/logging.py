"""Metric sinks written between compiled epochs: JSON lines, CSV and TensorBoard events."""

from __future__ import annotations

import csv
import io
import json
import os

from globex_jax.config import ConfigError
from globex_jax.metrics_file import DamagedMetrics, read_rows


class MetricsLog:
    """Appends one row per evaluated epoch per run to metrics.jsonl and metrics.csv, and to TensorBoard.

    TensorBoard gets one event directory per run, tb/<run> (`run_name`: the seed and the swept values), with
    one scalar per metric tagged by its name (`adapt_return`, `loss/q`, ...) at step = env steps, so that
    TensorBoard draws each metric as one curve per run.
    """

    def __init__(self, out_dir: str, swept: list[str], purge_step: int | None = None):
        """swept: the swept fields' names; purge_step: on resume, the first env step whose old TensorBoard
        events TensorBoard must discard."""
        self.out_dir = out_dir
        self.swept = list(swept)
        self.purge_step = purge_step
        self.jsonl = open(os.path.join(out_dir, "metrics.jsonl"), "a")
        self.csv_path = os.path.join(out_dir, "metrics.csv")
        self._csv = None
        self._writer = None
        self._fields: list[str] | None = None
        self._tb: dict = {}

    def _board(self, row: dict):
        name = run_name(row, self.swept)
        if name not in self._tb:
            from tensorboardX import SummaryWriter

            self._tb[name] = SummaryWriter(os.path.join(self.out_dir, "tb", name), purge_step=self.purge_step)
        return self._tb[name]

    def write(self, rows: list[dict]) -> None:
        for row in rows:
            self.jsonl.write(json.dumps(row) + "\n")
            if self._writer is None:
                new = not os.path.exists(self.csv_path) or os.path.getsize(self.csv_path) == 0
                self._csv = open(self.csv_path, "a", newline="")
                self._fields = list(row)
                self._writer = csv.DictWriter(self._csv, fieldnames=self._fields)
                if new:
                    self._writer.writeheader()
            self._writer.writerow(row)
            board = self._board(row)
            for k, v in row.items():
                if k in _METRIC_KEYS:
                    board.add_scalar(k, v, row["env_steps"])
        self.jsonl.flush()
        if self._csv is not None:
            self._csv.flush()
        for board in self._tb.values():
            board.flush()

    def close(self) -> None:
        self.jsonl.close()
        if self._csv is not None:
            self._csv.close()
        for board in self._tb.values():
            board.close()


def run_name(row: dict, swept: list[str]) -> str:
    """A run's directory name under tb/: seed_0, or seed_0-c_mi_0.05 with swept values."""
    return "-".join([f"seed_{row['seed']}"] + [f"{k}_{row[k]:g}" for k in swept])


def keep_rows_through(out_dir: str, epoch: int) -> list[dict]:
    """Drop the metrics rows after `epoch` from metrics.jsonl and metrics.csv (a resume restored that epoch).

    A process killed mid-write can leave a cut-off last line; it is dropped too. Both files are rewritten
    from the kept JSON rows, each by an atomic rename. Returns the kept rows.
    """
    path = os.path.join(out_dir, "metrics.jsonl")
    try:
        rows = read_rows(path) if os.path.exists(path) else []
    except DamagedMetrics as e:
        raise ConfigError(str(e)) from None
    rows = [r for r in rows if r["epoch"] <= epoch]
    _replace(path, "".join(json.dumps(r) + "\n" for r in rows))
    table = io.StringIO()
    if rows:
        w = csv.DictWriter(table, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _replace(os.path.join(out_dir, "metrics.csv"), table.getvalue())
    return rows


def _replace(path: str, text: str) -> None:
    with open(path + ".tmp", "w", newline="") as f:
        f.write(text)
    os.replace(path + ".tmp", path)


_METRIC_KEYS = {
    "adapt_return", "adapt_return_std", "explore_return", "grad_steps", "evictions", "wall_s",
    "adapt_return_chain", "adapt_return_std_chain", "explore_return_chain", "success_rate", "success_rate_chain",
    "loss/q", "loss/v", "loss/policy", "loss/transition", "loss/kl_g", "loss/kl_l", "loss/mi", "loss/club",
    # the MetaCURE family's
    "all_episode_return", "r_int", "loss/kl", "loss/q_e", "loss/v_e", "loss/policy_e", "loss/dec_r", "loss/dec_s",
    "loss/oracle_r", "loss/oracle_s",
}
