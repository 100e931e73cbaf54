"""Metric sinks written between compiled epochs: JSON lines, CSV and TensorBoard events."""

from __future__ import annotations

import csv
import io
import json
import os

from globex_jax.config import ConfigError


class MetricsLog:
    """Appends one row per evaluated epoch per run to metrics.jsonl and metrics.csv, and to TensorBoard."""

    def __init__(self, out_dir: str, purge_step: int | None = None):
        """purge_step: on resume, the first env step whose old TensorBoard events TensorBoard must discard."""
        self.out_dir = out_dir
        self.jsonl = open(os.path.join(out_dir, "metrics.jsonl"), "a")
        self.csv_path = os.path.join(out_dir, "metrics.csv")
        self._csv = None
        self._writer = None
        self._fields: list[str] | None = None
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(os.path.join(out_dir, "tb"), purge_step=purge_step)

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
            tag = "/".join(f"{k}={v}" for k, v in row.items() if k not in _METRIC_KEYS and k != "epoch")
            for k, v in row.items():
                if k in _METRIC_KEYS:
                    self.tb.add_scalar(f"{tag}/{k}", v, row["env_steps"])
        self.jsonl.flush()
        if self._csv is not None:
            self._csv.flush()

    def close(self) -> None:
        self.jsonl.close()
        if self._csv is not None:
            self._csv.close()
        self.tb.close()


def keep_rows_through(out_dir: str, epoch: int) -> list[dict]:
    """Drop the metrics rows after `epoch` from metrics.jsonl and metrics.csv (a resume restored that epoch).

    A process killed mid-write can leave a cut-off last line; it is dropped too. Both files are rewritten
    from the kept JSON rows, each by an atomic rename. Returns the kept rows.
    """
    path = os.path.join(out_dir, "metrics.jsonl")
    lines = open(path).read().splitlines() if os.path.exists(path) else []
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise ConfigError(f"metrics: line {i + 1} of {path} is not JSON; the run directory is damaged") from None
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
    "adapt_return", "adapt_return_std", "explore_return", "grad_steps", "evictions",
    "adapt_return_chain", "adapt_return_std_chain", "explore_return_chain",
    "loss/q", "loss/v", "loss/policy", "loss/transition", "loss/kl_g", "loss/kl_l", "loss/mi", "loss/club",
}
