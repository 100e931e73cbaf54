"""experiments.speed's trainer helpers on the CPU (the benchmark itself is for GPUs: it compiles four programs)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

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
    # the table's count: matmuls on the jaxpr, scan bodies times their length
    mm_phase = speed.matmul_flops(tr.train, state, hyper)
    mm_one = speed.matmul_flops(lambda s, h: tr.update(s, h, jax.random.PRNGKey(0)), state, hyper)
    assert mm_phase == pytest.approx(G * mm_one, rel=1e-6)
    assert 0.8 * one < mm_one <= one  # XLA's count adds the elementwise flops to the same matmuls


def test_matmul_flops_counts_dots_grads_scans_and_vmaps():
    import jax

    x, w = jnp.ones((64, 32)), jnp.ones((32, 16))
    one = 2 * 64 * 32 * 16
    assert speed.matmul_flops(lambda a: a @ w, x) == one
    assert speed.matmul_flops(jax.vmap(lambda a: a @ w), jnp.ones((3, 64, 32))) == 3 * one
    # forward and the weight gradient (x is a constant, so no input gradient)
    assert speed.matmul_flops(jax.grad(lambda v: jnp.sum(jnp.tanh(x @ v))), w) == 2 * one
    sq = jnp.ones((32, 32))
    scan = lambda a: jax.lax.scan(lambda c, _: (c @ sq, None), a, None, length=5)[0]  # noqa: E731
    assert speed.matmul_flops(scan, x) == 5 * 2 * 64 * 32 * 32
    # a product nothing uses is not counted
    assert speed.matmul_flops(lambda a: (a @ w, jnp.sum(a))[1], x) == 0


@pytest.mark.parametrize("text", ["", "0", "1,x", "-1"])
@pytest.mark.parametrize("tool", ["trainer", "profile"])
def test_bad_seed_counts_exit_2(tool, text, capsys):
    assert speed.main([tool, "--env", "point-robot", "--preset", "tiny", "--seeds", text, "--out", ""]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_profile_takes_one_seed_count(capsys):
    assert speed.main(["profile", "--env", "point-robot", "--preset", "tiny", "--seeds", "1,5"]) == 2
    assert "--seeds" in capsys.readouterr().err


def test_bad_field_exits_2(capsys):
    assert speed.main(["trainer", "--env", "point-robot", "--set", "matmul_precision=low", "--out", ""]) == 2
    assert "matmul_precision" in capsys.readouterr().err


@pytest.mark.parametrize("tool", ["envs", "trainer", "profile"])
def test_out_defaults_to_print_only(tool):
    """No subcommand writes a file unless `--out FILE` asks for one (the tracked BENCHMARKS.md above all)."""
    assert speed.build_parser().parse_args([tool]).out == ""
    assert speed.build_parser().parse_args([tool, "--out", "x.md"]).out == "x.md"


def test_report_prints_and_appends_only_when_asked(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    speed._report("trainer: today", ["- command: `x`"], ["| a |", "|---|", "| 1 |"], "")
    printed = capsys.readouterr().out
    assert "## trainer: today" in printed and "- command: `x`" in printed
    assert list(tmp_path.iterdir()) == []
    out = tmp_path / "bench.md"
    speed._report("trainer: today", ["- command: `x`"], ["| a |", "|---|", "| 1 |"], str(out))
    speed._report("trainer: again", ["- command: `y`"], ["| a |", "|---|", "| 2 |"], str(out))
    text = out.read_text()
    assert text.startswith(speed.BENCHMARKS_HEADER) and text.count("# Benchmarks") == 1
    assert "## trainer: today" in text and "| 1 |" in text and "## trainer: again" in text and "| 2 |" in text


def test_versions_line_records_xla_flags(monkeypatch):
    """A table taken with XLA flags (autotuning off, say) must say so next to its versions."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert "XLA_FLAGS" not in speed.versions()
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_autotune_level=0")
    assert speed.versions().endswith("XLA_FLAGS `--xla_gpu_autotune_level=0`")


def _event(pid, name, hlo_op, ts, dur):
    return dict(ph="X", pid=pid, tid=1, name=name, ts=ts, dur=dur, args=dict(hlo_op=hlo_op))


def test_kernel_table_takes_device_kernels_and_merges_overlaps():
    """Device kernels only (host events with an hlo_op are ignored when a device process exists);
    per-run figures; busy time is the union of intervals, so two overlapping streams count once."""
    trace = dict(traceEvents=[
        dict(ph="M", pid=1, name="process_name", args=dict(name="/host:CPU")),
        dict(ph="M", pid=7, name="process_name", args=dict(name="/device:GPU:0")),
        _event(1, "host thunk", "fusion.1", 0.0, 1000.0),
        _event(7, "sm90_gemm_kernel", "custom-call.3", 0.0, 10.0),
        _event(7, "loop_add_fusion", "fusion.2", 5.0, 10.0),  # overlaps the gemm by 5 us
        _event(7, "sm90_gemm_kernel", "custom-call.3", 100.0, 10.0),
        _event(7, "loop_add_fusion", "fusion.2", 105.0, 10.0),
    ])
    rows, summary = speed.kernel_table(trace, runs=2)
    assert sorted(r["hlo_op"] for r in rows) == ["custom-call.3", "fusion.2"]
    assert all(r["count"] == 1 and r["us"] == 10.0 for r in rows)
    assert summary["device"] and summary["kernels"] == 2
    assert summary["busy_us"] == pytest.approx(15.0)  # (0..15) and (100..115), per run
    assert summary["span_us"] == pytest.approx(57.5)  # 0..115 over 2 runs
    assert speed.op_kind("sm90_gemm_kernel custom-call.3") == "matmul"
    assert speed.op_kind("loop_add_fusion fusion.2") == "fusion/other"


def test_hlo_op_names_reads_metadata():
    text = '''
  %fusion.2 = f32[8]{0} fusion(f32[8]{0} %p), kind=kLoop, calls=%fc, metadata={op_name="jit(f)/add" source_file="a.py"}
  ROOT %dot.1 = f32[8,8]{1,0} dot(f32[8,8]{1,0} %a, f32[8,8]{1,0} %b), metadata={op_name="jit(f)/dot_general"}
  %p = f32[8]{0} parameter(0)
'''
    assert speed.hlo_op_names(text) == {"fusion.2": "jit(f)/add", "dot.1": "jit(f)/dot_general"}


def test_profile_of_the_train_phase_runs_on_cpu(tmp_path, capsys):
    """End to end on the tiny point robot: a trace is written and its kernels are tabulated."""
    assert speed.main(["profile", "--env", "point-robot", "--preset", "tiny", "--set", "grad_steps_per_epoch=4",
                       "--repeats", "1", "--top", "3", "--trace-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "kernels a step" in out and "| matmul |" in out
    assert (tmp_path / "train.hlo.txt").stat().st_size > 0


def test_kernel_source_and_module():
    sources = {"gemm_fusion_dot.187": "jit(f)/while/body/jvp(Scalar)/MLP_0/Dense_1/dot_general",
               "fusion.9": "jit(f)/while/body/transpose(jvp(GaussianEncoder))/MLP_0/jit(relu)/max",
               "add.3": "jit(f)/while/body/add"}
    # inside a command buffer: the kernel is named after its HLO instruction
    assert speed.kernel_source("command_buffer_2", "gemm_fusion_dot_187", sources).endswith("Dense_1/dot_general")
    assert speed.kernel_source("fusion.9", "anything", sources) == sources["fusion.9"]
    assert speed.kernel_source("command_buffer_2", "sm80_xmma_gemm_f32f32", sources) == ""
    assert speed.source_module(sources["gemm_fusion_dot.187"]) == "Scalar"
    assert speed.source_module(sources["fusion.9"]) == "GaussianEncoder backward"
    assert speed.source_module(sources["add.3"]) == "(outside the networks)"
    assert speed.source_module("") == "(unnamed: library kernel)"


def test_trainer_tool_writes_no_persistent_cache(tmp_path):
    """`speed trainer` times cold compiles even where JAX_COMPILATION_CACHE_DIR is set: nothing is cached."""
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PLATFORMS="cpu")
    # cheetah-vel: building an MJX env runs (and so compiles) small JAX ops before the tool's own work starts
    cmd = [sys.executable, "-m", "experiments.speed", "trainer", "--env", "cheetah-vel", "--preset", "tiny",
           "--seeds", "1", "--no-fused", "--phases", "rollout", "--repeats", "1", "--ceiling-size", "64", "--out", ""]
    done = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| 1 |" in done.stdout  # the table row was printed
    assert not cache.exists() or not any(cache.iterdir()), sorted(p.name for p in cache.iterdir())
