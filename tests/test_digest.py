"""experiments.digest: the SHA-256 of a run's whole state, for bit-for-bit checks of changes."""

from __future__ import annotations

import pytest

from experiments.digest import main

ARGS = ["--env", "point-robot", "--preset", "tiny", "--seeds", "0", "--epochs", "1",
        "--set", "grad_steps_per_epoch=2"]


def _digest(out: str) -> str:
    (line,) = [x for x in out.splitlines() if x.startswith("state sha256 ")]
    return line.split()[-1]


@pytest.mark.slow  # three tiny trainings (one compile, two cache reads): about 45 s on a 2-core CPU
def test_the_same_run_twice_gives_the_same_digest_and_another_setting_another(capsys):
    assert main(ARGS) == 0
    first = capsys.readouterr().out
    assert main(ARGS) == 0
    second = capsys.readouterr().out
    assert first == second and len(_digest(first)) == 64
    assert "epoch 1: adapt_return per run " in first
    assert main([*ARGS, "--set", "lr_q=0.001"]) == 0  # a traced field: the same program, another state
    assert _digest(capsys.readouterr().out) != _digest(first)


@pytest.mark.parametrize("extra,message", [
    (["--epochs", "0"], "error: epochs: expected a positive number of epochs"),
    (["--set", "newton_loop=fixed"], "error: newton_loop: point-robot has no MuJoCo constraint solver"),
    (["--set", "no_such_field=1"], "error: unknown config field"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, extra, message):
    assert main([*ARGS, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(message), err
