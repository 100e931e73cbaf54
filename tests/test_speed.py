"""experiments.speed's trainer helpers on the CPU (the benchmark itself is for GPUs: it compiles four programs)."""

from __future__ import annotations

import jax.numpy as jnp
import pytest

from experiments import speed


def test_matmul_ceiling_is_a_rate():
    assert speed.matmul_ceiling((2, 64, 32, 32), "highest", repeats=1) > 0


@pytest.mark.parametrize("compiled", [False, True])
def test_cost_analysis_probe_matches_a_scan(compiled):
    """The probe's answer predicts how a scan of 4 products is counted against one product."""
    import jax

    x = jnp.ones((32, 32))
    one = speed.flop_count(lambda a: a @ a, x, compiled=compiled)
    scan = speed.flop_count(lambda a: jax.lax.scan(lambda c, _: (c @ a, None), a, None, length=4)[0], x,
                            compiled=compiled)
    assert one > 0
    assert (scan < 2 * one) == speed.loop_body_counted_once(compiled=compiled)


def test_train_phase_flops_are_grad_steps_times_one_update():
    """The table's count (lowered train phase, scaled by the probe) equals G updates' worth of flops."""
    import jax

    from globex_jax.config import make_config
    from globex_jax.run import Experiment, make_specs

    G = 3
    cfg = make_config("point-robot", "globex", "tiny", dict(grad_steps_per_epoch=G))
    exp = Experiment(cfg, make_specs([0], {}))
    state = jax.tree.map(lambda x: x[0], exp.init_state())
    hyper = jax.tree.map(lambda x: x[0], exp.hyper)
    tr = exp.trainer
    phase = speed.flop_count(tr.train, state, hyper)
    phase *= G if speed.loop_body_counted_once() else 1
    one = speed.flop_count(lambda s, h: tr.update(s, h, jax.random.PRNGKey(0)), state, hyper)
    assert one > 0
    assert phase == pytest.approx(G * one, rel=0.05)


@pytest.mark.parametrize("text", ["", "0", "1,x", "-1"])
def test_bad_seed_counts_exit_2(text, capsys):
    assert speed.main(["trainer", "--env", "point-robot", "--preset", "tiny", "--seeds", text, "--out", ""]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_bad_field_exits_2(capsys):
    assert speed.main(["trainer", "--env", "point-robot", "--set", "matmul_precision=low", "--out", ""]) == 2
    assert "matmul_precision" in capsys.readouterr().err


def test_versions_line_records_xla_flags(monkeypatch):
    """A table taken with XLA flags (autotuning off, say) must say so next to its versions."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert "XLA_FLAGS" not in speed.versions()
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=0")
    assert speed.versions().endswith("XLA_FLAGS `--xla_gpu_autotune_level=0`")
