"""Reading a run's metrics.jsonl: no jax here, so that tools reading run directories stay light."""

from __future__ import annotations

import json


class DamagedMetrics(ValueError):
    """A line of metrics.jsonl other than the last is not JSON."""


def read_rows(path: str) -> list[dict]:
    """The JSON rows of a metrics.jsonl. A process killed mid-write can leave a cut-off last line: it is
    dropped; any other unreadable line raises DamagedMetrics naming it."""
    with open(path) as f:
        lines = f.read().splitlines()
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise DamagedMetrics(f"metrics: line {i + 1} of {path} is not JSON; the run directory is "
                                     "damaged") from None
    return rows
