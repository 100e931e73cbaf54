"""--devices worker: the CLI on a CPU that shows 4 devices, for tests/test_devices.py.

Needs XLA_FLAGS=--xla_force_host_platform_device_count=4 in its environment: XLA reads it when jax starts, so it
cannot be set from inside a process that has imported jax (the test's own). Runs, in a temporary directory,
2 tiny epochs of 4 point-robot runs (2 seeds x a 2-value sweep):
- `one`: --devices 1;
- `four`: --devices 4;
- `resumed`: --devices 4 stopped after epoch 1, then --resume with --devices 2;
and the CLI's refusals of device counts; then `experiments.speed trainer --devices 2`. The epoch programs are
compiled once per device count (the second --devices 4 run reads them back from the persistent compilation
cache). Prints one JSON object per line.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile

import jax

from experiments import train
from globex_jax import run

BASE = ["--preset", "tiny", "--env", "point-robot", "--epochs", "2", "--quiet"]
RUN = BASE + ["--seeds", "0,1", "--sweep", "lr_policy=0.0003,0.001"]
COLLECTIVES = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter")

placements: dict[int, dict] = {}
_epoch = run.Experiment.epoch


def recording_epoch(self, states, epoch_idx):
    """Experiment.epoch, noting (once per device count) where the state lives and what the program exchanges."""
    if self.devices not in placements:
        leaves = jax.tree.leaves(states)
        info = dict(devices_per_leaf=sorted({len(x.sharding.device_set) for x in leaves}),
                    specs=sorted({str(list(getattr(x.sharding, "spec", ()))) for x in leaves}))
    out = _epoch(self, states, epoch_idx)
    if self.devices not in placements:
        hlo = self._compiled.as_text()
        info["collectives"] = {c: hlo.count(f" {c}(") + hlo.count(f" {c}-start(") for c in COLLECTIVES}
        placements[self.devices] = info
    return out


run.Experiment.epoch = recording_epoch


def cli(*args: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = train.main(list(args))
    return code, err.getvalue()


def rows(run_dir: str) -> list[dict]:
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def emit(**kw) -> None:
    print(json.dumps(kw), flush=True)


def main() -> int:
    emit(local_devices=len(jax.local_devices()))
    with tempfile.TemporaryDirectory() as tmp:
        refusals = {}
        for name, args in dict(uneven=BASE + ["--seeds", "0,1,2", "--devices", "2"],
                               too_many=RUN + ["--devices", "5"], zero=RUN + ["--devices", "0"],
                               word=RUN + ["--devices", "many"]).items():
            out = os.path.join(tmp, f"refused-{name}")
            code, err = cli(*args, "--out", out)
            refusals[name] = dict(code=code, err=err.strip().splitlines()[-1] if err.strip() else "",
                                  wrote=os.path.exists(out))
        emit(refusals=refusals)

        results = {}
        for name, devices in (("one", "1"), ("four", "4")):
            out = os.path.join(tmp, name)
            code, err = cli(*RUN, "--devices", devices, "--out", out)
            assert code == 0, err
            with open(os.path.join(out, "summary.json")) as f:
                summary = json.load(f)
            with open(os.path.join(out, "config.json")) as f:
                recorded = json.load(f)["devices"]
            results[name] = dict(rows=rows(out), summary_devices=summary["devices"], config_devices=recorded)

        out = os.path.join(tmp, "resumed")
        code, err = cli(*RUN, "--devices", "4", "--stop-after", "1", "--out", out)
        assert code == 0, err
        stopped = rows(out)
        code, err = cli("--resume", out, "--devices", "2", "--quiet")
        assert code == 0, err
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.load(f)
        results["resumed"] = dict(rows=rows(out), stopped_rows=stopped, summary_devices=summary["devices"],
                                  resumed_from=summary["resumed_from_epoch"], resume_note=err.strip())
        emit(results=results, placements={str(k): v for k, v in placements.items()})

    # Last: the speed tool turns the persistent compilation cache off for the rest of the process.
    from experiments import speed

    speed_args = ["trainer", "--env", "point-robot", "--preset", "tiny", "--no-fused",
                  "--repeats", "1", "--ceiling-size", "16", "--set", "grad_steps_per_epoch=2", "--devices", "2"]
    code, err = speed_cli(speed, *speed_args, "--seeds", "3")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        speed_code, _ = speed_cli(speed, *speed_args, "--seeds", "2")
    table = [line for line in out.getvalue().splitlines() if line.startswith("| ")]
    emit(speed=dict(refused=dict(code=code, err=err.strip().splitlines()[-1]), code=speed_code,
                    header=[c.strip() for c in table[0].strip("|").split("|")],
                    row=[c.strip() for c in table[1].strip("|").split("|")]))
    return 0


def speed_cli(speed, *args: str) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = speed.main(list(args))
    return code, err.getvalue()


if __name__ == "__main__":
    sys.exit(main())
