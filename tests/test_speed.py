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


def test_matmul_flops_of_a_dynamic_while_loop_is_refused_or_counted_at_the_stated_trips():
    import jax

    x, sq = jnp.ones((64, 32)), jnp.ones((32, 32))
    per_trip = 2 * 64 * 32 * 32

    def dynamic(a, n):  # a trip count known only at run time, as MetaCURE's oracle rounds
        return jax.lax.fori_loop(0, n, lambda i, c: c @ sq, a)

    with pytest.raises(ValueError, match="no static trip count"):
        speed.matmul_flops(dynamic, x, jnp.int32(3))
    loops = []
    assert speed.matmul_flops(dynamic, x, jnp.int32(3), while_trips=2, loops=loops) == 2 * per_trip
    assert loops == [per_trip]
    # inside a scan of 4: the loop is met once in the jaxpr and counted on every trip of the scan
    scanned = lambda a, n: jax.lax.scan(lambda c, _: (dynamic(c, n), None), a, None, length=4)[0]  # noqa: E731
    loops = []
    assert speed.matmul_flops(scanned, x, jnp.int32(3), while_trips=1, loops=loops) == 4 * per_trip
    assert loops == [per_trip]
    # static bounds make a scan: counted exactly, no while_trips needed
    assert speed.matmul_flops(lambda a: jax.lax.fori_loop(0, 3, lambda i, c: c @ sq, a), x) == 3 * per_trip
    # a while loop without matmuls costs nothing and needs no trip count
    assert speed.matmul_flops(lambda a, n: jax.lax.fori_loop(0, n, lambda i, c: c + 1.0, a) @ sq, x,
                              jnp.int32(3)) == per_trip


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


@pytest.mark.parametrize("tool", ["envs", "trainer", "profile", "checkpoint"])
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


def test_tables_name_the_source_commit_of_a_copy(monkeypatch):
    """A GPU machine's copy reports the commit stamped before the call (scripts/gpu_stamp.sh), not its own git's."""
    from experiments.train import git_record

    monkeypatch.delenv("GLOBEX_SOURCE_COMMIT", raising=False)
    here = speed.git_commit()
    assert "GLOBEX_SOURCE_COMMIT" not in here and "source_commit" not in git_record()
    monkeypatch.setenv("GLOBEX_SOURCE_COMMIT", "abc1234+dirty")
    assert speed.git_commit() == f"abc1234+dirty (GLOBEX_SOURCE_COMMIT; git here: {here})"
    assert git_record()["source_commit"] == "abc1234+dirty"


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


@pytest.mark.slow  # the profile tool compiles and traces the train phase: about 25 s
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


@pytest.mark.slow  # compiles the trainer tool's programs with the persistent cache off: over a minute
def test_trainer_tool_writes_no_persistent_cache(tmp_path):
    """`speed trainer` times cold compiles even where JAX_COMPILATION_CACHE_DIR is set: nothing is cached."""
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PLATFORMS="cpu")
    # cheetah-vel: building an MJX env runs (and so compiles) small JAX ops before the tool's own work starts
    cmd = [sys.executable, "-m", "experiments.speed", "trainer", "--env", "cheetah-vel", "--preset", "tiny",
           "--seeds", "1", "--no-fused", "--phases", "rollout", "--repeats", "1", "--ceiling-size", "64", "--out", "",
           "--no-floor"]
    done = subprocess.run(cmd, cwd=Path(__file__).resolve().parents[1], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "| 1 |" in done.stdout  # the table row was printed
    row = _row(done.stdout)
    assert row["floor ms/step (batch)"] == "n/a"  # --no-floor: one compile fewer on the CPU
    assert row["HBM MB/step: XLA / HLO count"] == "n/a / n/a" and row["HBM GB/s (from)"] == "n/a"  # no train phase
    assert not cache.exists() or not any(cache.iterdir()), sorted(p.name for p in cache.iterdir())


# ------------------------------------------------------------------ roofline: HBM bytes, ceilings, floor

HAND_HLO = """HloModule hand, entry_computation_layout={(f32[100,8]{1,0}, f32[16,8]{1,0})->f32[10]{0}}

%fused_slice (param_0: f32[100,8], param_1: s32[]) -> f32[1,8] {
  %param_0 = f32[100,8]{1,0} parameter(0)
  %param_1 = s32[] parameter(1)
  %c0 = s32[] constant(0)
  ROOT %ds = f32[1,8]{1,0} dynamic-slice(%param_0, %param_1, %c0), dynamic_slice_sizes={1,8}
}

%fused_dus (param_0: f32[100,8], param_1: f32[1,8], param_2: s32[]) -> f32[100,8] {
  %param_0 = f32[100,8]{1,0} parameter(0)
  %param_1 = f32[1,8]{1,0} parameter(1)
  %param_2 = s32[] parameter(2)
  %neg = f32[1,8]{1,0} negate(%param_1)
  %c0 = s32[] constant(0)
  ROOT %dus = f32[100,8]{1,0} dynamic-update-slice(%param_0, %neg, %param_2, %c0)
}

%fused_add (param_0: f32[16,8], param_1: f32[16,8]) -> f32[16,8] {
  %param_0 = f32[16,8]{1,0} parameter(0)
  %param_1 = f32[16,8]{1,0} parameter(1)
  ROOT %add = f32[16,8]{1,0} add(%param_0, %param_1)
}

%body (arg: (s32[], f32[100,8], f32[16,8], f32[8,4])) -> (s32[], f32[100,8], f32[16,8], f32[8,4]) {
  %arg = (s32[], f32[100,8]{1,0}, f32[16,8]{1,0}, f32[8,4]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%arg), index=0
  %buf = f32[100,8]{1,0} get-tuple-element(%arg), index=1
  %x = f32[16,8]{1,0} get-tuple-element(%arg), index=2
  %w = f32[8,4]{1,0} get-tuple-element(%arg), index=3
  %row = f32[1,8]{1,0} fusion(%buf, %i), kind=kLoop, calls=%fused_slice
  %gemm = (f32[16,4]{1,0}, s8[1024]{0}) custom-call(f32[16,8]{1,0} %x, f32[8,4]{1,0} %w), custom_call_target="__cublas$gemm", backend_config={"alpha_real":1}
  %y = f32[16,4]{1,0} get-tuple-element(%gemm), index=0
  %idx = s32[4,1]{1,0} iota(), iota_dimension=0
  %g = f32[4,8]{1,0} gather(%buf, %idx), offset_dims={1}, collapsed_slice_dims={0}, start_index_map={0}, index_vector_dim=1, slice_sizes={1,8}
  %x2 = f32[16,8]{1,0} fusion(%x, %x), kind=kLoop, calls=%fused_add, metadata={op_name="jit(f)/add(x)"}
  %buf2 = f32[100,8]{1,0} fusion(%buf, %row, %i), kind=kLoop, calls=%fused_dus
  %cp = f32[16,8]{1,0} copy(%x2)
  %bc = f32[128]{0} bitcast(%cp)
  %one = s32[] constant(1)
  %i2 = s32[] add(%i, %one)
  ROOT %t = (s32[], f32[100,8]{1,0}, f32[16,8]{1,0}, f32[8,4]{1,0}) tuple(%i2, %buf2, %cp, %w)
}

%cond (arg: (s32[], f32[100,8], f32[16,8], f32[8,4])) -> pred[] {
  %arg = (s32[], f32[100,8]{1,0}, f32[16,8]{1,0}, f32[8,4]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%arg), index=0
  %n = s32[] constant(10)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

%body2 (a: (f32[10])) -> (f32[10]) {
  %a = (f32[10]{0}) parameter(0)
  %v = f32[10]{0} get-tuple-element(%a), index=0
  %n = f32[10]{0} negate(%v)
  ROOT %t = (f32[10]{0}) tuple(%n)
}

%cond2 (a: (f32[10])) -> pred[] {
  %a = (f32[10]{0}) parameter(0)
  ROOT %c = pred[] constant(false)
}

%branch_a (p: f32[10]) -> f32[10] {
  %p = f32[10]{0} parameter(0)
  ROOT %n = f32[10]{0} negate(%p)
}

%branch_b (p: f32[10]) -> f32[10] {
  %p = f32[10]{0} parameter(0)
  %e = f32[10]{0} exponential(%p)
  ROOT %m = f32[10]{0} multiply(%e, %e)
}

%command_buffer (p: f32[16,8]) -> f32[16,8] {
  %p = f32[16,8]{1,0} parameter(0)
  ROOT %cp = f32[16,8]{1,0} copy(%p)
}

ENTRY %main (p0: f32[100,8], p1: f32[16,8], p2: f32[8,4], v: f32[10], k: s32[]) -> f32[10] {
  %p0 = f32[100,8]{1,0} parameter(0), metadata={op_name="p0"}
  %p1 = f32[16,8]{1,0} parameter(1)
  %p2 = f32[8,4]{1,0} parameter(2)
  %v = f32[10]{0} parameter(3)
  %k = s32[] parameter(4)
  %z = s32[] constant(0)
  %init = (s32[], f32[100,8]{1,0}, f32[16,8]{1,0}, f32[8,4]{1,0}) tuple(%z, %p0, %p1, %p2)
  %loop = (s32[], f32[100,8]{1,0}, f32[16,8]{1,0}, f32[8,4]{1,0}) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"10"}}
  %cmd = f32[16,8]{1,0} call(%p1), to_apply=%command_buffer
  %c = f32[10]{0} conditional(%k, %v, %v), branch_computations={%branch_a, %branch_b}
  %t2 = (f32[10]{0}) tuple(%c)
  %w2 = (f32[10]{0}) while(%t2), condition=%cond2, body=%body2
  ROOT %out = f32[10]{0} get-tuple-element(%w2), index=0
}
"""

# The hand count of HAND_HLO's loop body, instruction by instruction (4-byte elements):
BODY = {
    "row": 4 * 8 + 4 + 4 * 8,  # a row read through the fused dynamic slice (not the [100, 8] buffer), index, row out
    "gemm": 4 * (16 * 8 + 8 * 4 + 16 * 4),  # operands and result; the s8 workspace excluded
    "idx": 4 * 4,  # iota: its result
    "g": 2 * 4 * (4 * 8) + 4 * 4,  # gather: the 4 rows read and written, the indices read
    "x2": 3 * 4 * 16 * 8,  # two operands and the result
    "buf2": 4 * 8 + 4 + 4 * 8,  # in place: the row and index read, the row written (the buffer untouched)
    "cp": 2 * 4 * 16 * 8,
    "i2": 3 * 4,
}
COND = 4 + 4 + 1


def test_shape_bytes():
    assert speed.shape_bytes("f32[64,32]{1,0}") == 4 * 64 * 32
    assert speed.shape_bytes("(f32[2]{0}, s8[16]{0})") == 24
    assert speed.shape_bytes("bf16[4,4]{1,0:T(8,128)(2,1)}") == 32
    assert speed.shape_bytes("pred[]") == 1 and speed.shape_bytes("f32[]") == 4
    assert speed.shape_bytes("s4[4]{0}") == 2 and speed.shape_bytes("f8e4m3fn[8]{0}") == 8


def test_hlo_bytes_of_a_hand_written_module():
    """Every top-level instruction's operands and result; slices and in-place updates count what they touch;
    loops times their trip counts (once where unknown), a conditional's largest branch, a call's body."""
    h = speed.HloBytes(HAND_HLO)
    assert h.entry == "main"
    body = dict((n, b) for n, _, b in h.breakdown("body"))
    assert {n: b for n, b in body.items() if b} == BODY
    per_trip = sum(BODY.values()) + COND
    step = h.step_bytes(10)
    assert step.per_step == per_trip and step.loop.name == "loop" and "10 trips" in step.how
    # a trip count that divides the steps: the loop was unrolled, a trip runs steps / trips of them
    assert h.step_bytes(20).per_step == per_trip / 2
    # one that does not: a trip taken as one step, and said so
    assert h.step_bytes(7).per_step == per_trip and "does not divide 7" in h.step_bytes(7).how
    # the whole program: the loop 10 times, the command buffer's copy, branch_b (the larger), the loop
    # of unknown trip count once (and counted as such)
    assert h.computation_bytes("main") == 10 * per_trip + 2 * 4 * 16 * 8 + (80 + 120) + 80
    assert h.unknown_trips == 1
    assert [w.name for w in h.outer_loops()] == ["loop", "w2"]


def test_hlo_bytes_of_a_scanned_matmul():
    """A [64, 32] x [32, 16] matmul in a scan of 5, compiled: the step counts the matmul's operands and result,
    the slice of xs it reads and the row of ys it writes, not the whole stacked xs and ys."""
    import jax

    w, xs = jnp.ones((32, 16)), jnp.ones((5, 64, 32))
    compiled = jax.jit(lambda xs, w: jax.lax.scan(lambda c, x: (c, x @ w), jnp.zeros(()), xs)[1]).lower(
        xs, w).compile()
    h = speed.HloBytes(compiled.as_text())
    step = h.step_bytes(5)
    assert speed.trip_count(step.loop) == 5
    matmul = 4 * (64 * 32 + 32 * 16 + 64 * 16)  # x, w and x @ w
    insts = h.comps[step.loop.attr("body")]
    shapes = {i.name: i.shape for i in insts}

    def has_dot(inst):  # a dot, or a fusion of one
        return inst.opcode == "dot" or any(i.opcode == "dot" for i in h.comps.get(inst.attr("calls"), []))

    assert [h.instruction_bytes(i, shapes) for i in insts if has_dot(i)] == [matmul]
    # + the x slice read from xs and written (once, where the matmul reads it from xs itself), the product
    # read and its row of ys written in place; scalars (the loop counter, slice indices) at most 64 bytes
    row, x = 4 * 64 * 16, 4 * 64 * 32
    assert matmul + x + 2 * row <= step.per_step <= matmul + 2 * x + 2 * row + 64
    assert step.per_step < matmul + 4 * 5 * 64 * 32  # the stacked xs is not read whole


def test_hlo_flops_of_a_hand_written_module():
    """The loop's cuBLAS GEMM ([16, 8] x [8, 4], no dimension numbers given: the standard contraction) counts
    2 x M x K x N a trip; the whole program runs the loop 10 times; nothing else is a matmul."""
    h = speed.HloBytes(HAND_HLO)
    gemm = 2 * 16 * 8 * 4
    assert h.step_flops(10) == gemm and h.step_flops(20) == gemm / 2
    assert h.computation_flops("main") == 10 * gemm


def test_hlo_flops_reads_a_library_gemms_dimension_numbers():
    """A batched cuBLAS GEMM with its dimension numbers in the backend_config (as XLA's GPU compiler prints
    them), its rhs contracted on dimension 2: batch 5 x M 64 x K 32 x N 16."""
    text = (
        "HloModule g\n\n"
        "ENTRY %main (a: bf16[5,64,32], b: bf16[5,16,32]) -> bf16[5,64,16] {\n"
        "  %a = bf16[5,64,32]{2,1,0} parameter(0)\n"
        "  %b = bf16[5,16,32]{2,1,0} parameter(1)\n"
        '  %g = (bf16[5,64,16]{2,1,0}, s8[4194304]{0}) custom-call(bf16[5,64,32]{2,1,0} %a, bf16[5,16,32]{2,1,0} %b), '
        'custom_call_target="__cublas$gemm", backend_config={"operation_queue_id":"0","gemm_backend_config":'
        '{"alpha_real":1,"beta":0,"dot_dimension_numbers":{"lhs_contracting_dimensions":["2"],'
        '"rhs_contracting_dimensions":["2"],"lhs_batch_dimensions":["0"],"rhs_batch_dimensions":["0"]}}}\n'
        "  ROOT %y = bf16[5,64,16]{2,1,0} get-tuple-element(%g), index=0\n"
        "}\n"
    )
    h = speed.HloBytes(text)
    assert h.computation_flops("main") == 2 * 5 * 64 * 32 * 16


def test_hlo_flops_count_what_xla_runs_after_cse():
    """A scan of 5 matmuls, one vmapped (batched) matmul, and a product computed twice: the optimised HLO counts
    the scan's matmul 5 times, the batch once per member, and the duplicate once (XLA's CSE merges it), where
    the jaxpr counts it twice."""
    import jax

    w, xs = jnp.ones((32, 16)), jnp.ones((5, 64, 32))
    scanned = jax.jit(lambda xs, w: jax.lax.scan(lambda c, x: (c, x @ w), jnp.zeros(()), xs)[1])
    h = speed.HloBytes(scanned.lower(xs, w).compile().as_text())
    assert h.step_flops(5) == 2 * 64 * 32 * 16
    assert h.computation_flops(h.entry) == 5 * 2 * 64 * 32 * 16

    a, b = jnp.ones((3, 8, 4)), jnp.ones((3, 4, 5))
    batched = jax.jit(jax.vmap(lambda a, b: a @ b))
    hb = speed.HloBytes(batched.lower(a, b).compile().as_text())
    assert hb.computation_flops(hb.entry) == 2 * 3 * 8 * 4 * 5

    def twice(x, y):
        return jnp.tanh(x @ y) + jnp.sin(x @ y)

    x, y = jnp.arange(64.0).reshape(8, 8), jnp.arange(64.0).reshape(8, 8) / 7
    one = 2 * 8 * 8 * 8
    assert speed.matmul_flops(twice, x, y) == 2 * one
    ht = speed.HloBytes(jax.jit(twice).lower(x, y).compile().as_text())
    assert ht.computation_flops(ht.entry) == one


def test_matmul_ceiling_takes_the_compute_dtype():
    assert speed.matmul_ceiling((1, 64, 32, 32), "highest", "bfloat16", repeats=1) > 0


def test_hbm_bandwidth():
    class Dev:
        def __init__(self, platform, kind):
            self.platform, self.device_kind = platform, kind

    assert speed.hbm_bandwidth(None, Dev("cpu", "cpu"))[0] is None
    assert speed.hbm_bandwidth(None, Dev("gpu", "NVIDIA H100 80GB HBM3"))[0] == 3350
    assert speed.hbm_bandwidth(None, Dev("gpu", "NVIDIA H200"))[0] == 4800
    assert speed.hbm_bandwidth(2000.0, Dev("cpu", "cpu"))[0] == 2000


def _row(out: str, seeds: int = 1) -> dict[str, str]:
    lines = [ln for ln in out.splitlines() if ln.startswith("|")]
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    row = next(ln for ln in lines if ln.startswith(f"| {seeds} |"))
    return dict(zip(header, (c.strip() for c in row.strip("|").split("|"))))


@pytest.mark.slow  # compiles the trainer tool's phases and ceilings: about 25 s
def test_trainer_tool_reports_each_phase_against_its_roofline(monkeypatch, capsys):
    """Point robot, tiny, bfloat16: the ceilings are measured at the run's compute dtype, and the row has the
    train step's HBM bytes (XLA's and the HLO count), GB/s and % of --hbm-gbs, and the rollout's ms per
    sequential step against the floor at its batch (a stand-in floor: the MJX one compiles for minutes here)."""
    dtypes, floors, shapes = [], [], []
    ceiling = speed.matmul_ceiling
    monkeypatch.setattr(speed, "matmul_ceiling", lambda shape, prec, dtype="float32", repeats=5: (
        dtypes.append(dtype), shapes.append(shape), ceiling(shape, prec, dtype, repeats=1))[2])

    class Floor:  # the raw mjx.step floor's plumbing, without an MJX compile on the CPU
        best_ms = 0.5

        def sample(self):
            pass

    monkeypatch.setattr(speed, "bench_floor", lambda env, batch, steps, key: (floors.append(batch), Floor())[1])
    monkeypatch.setitem(speed.MJX_ENVS, "point-robot", "as if an MJX robot")
    assert speed.main(["trainer", "--env", "point-robot", "--preset", "tiny", "--seeds", "1", "--no-fused",
                       "--repeats", "1", "--ceiling-size", "64", "--hbm-gbs", "100",
                       "--set", "grad_steps_per_epoch=4", "--set", "compute_dtype=bfloat16",
                       "--set", "pad_hidden_to=24", "--set", "gemm_reductions=true"]) == 0
    out = capsys.readouterr().out
    assert dtypes == ["bfloat16", "bfloat16"]
    # the step-shape ceiling is taken at the matmuls' own (padded) width: tiny's rl_hidden 16 -> 24
    assert shapes[1] == (1, 16, 24, 24) and "pad_hidden_to 24, gemm_reductions true;" in out
    row = _row(out)
    xla, hlo = (float(x) for x in row["HBM MB/step: XLA / HLO count"].split(" / "))
    assert xla > 0 and hlo > 0
    gbs, source = row["HBM GB/s (from)"].split(" ", 1)
    # on this CPU XLA counts a loop's body once (loop_body_counted_once), so the HLO count is the step's
    assert source == ("(HLO count)" if speed.loop_body_counted_once(True, "bytes accessed") else "(XLA)")
    # "train s" is printed rounded: the GB/s (from the unrounded time) lies between the figures of its two ends
    text = row["train s"]
    half = 0.5 * 10.0 ** -(len(text.partition(".")[2]))
    mb = hlo if "HLO" in source else xla
    lo, hi = (mb / 1e3 / ((float(text) + d) / 4) if float(text) + d > 0 else float("inf") for d in (half, -half))
    assert lo - 0.05 <= float(gbs) <= hi + 0.05, (gbs, text, lo, hi)
    assert float(row["% of HBM"]) == pytest.approx(100 * float(gbs) / 100, rel=0.05, abs=0.05)
    # both printed rounded (a rollout of a few ms shows as 0.006 s): the figure lies between its two ends' values
    text, ms = row["rollout s"], row["rollout ms/seq step"]
    half, half_ms = (0.5 * 10.0 ** -(len(t.partition(".")[2])) for t in (text, ms))
    assert 1e3 * (float(text) - half) / 40 - half_ms <= float(ms) <= 1e3 * (float(text) + half) / 40 + half_ms
    # the floor at the rollout's batch: seeds x B episodes side by side in a pass (tiny: max(2 + 2 x 2, 2 + 2))
    assert floors == [6] and row["floor ms/step (batch)"] == "0.500 (6)"
    assert float(row["rollout / floor"]) == pytest.approx(float(row["rollout ms/seq step"]) / 0.5, rel=0.05,
                                                          abs=0.01)
    assert "bfloat16 inputs and result" in out


def test_hlo_instruction_parse_forms():
    """Operands printed with their shapes or bare, names with or without %; literals are no operands."""
    inst = speed.parse_hlo_instruction(
        '%custom-call.1.0 = (f32[1000,1000]{1,0}, s8[4194304]{0}) custom-call(f32[1000,1000]{1,0} %Arg_0.1.0, '
        'f32[1000,1000]{1,0} %Arg_1.2.0), custom_call_target="__cublas$gemm", metadata={op_name="jit(f)/dot"}')
    assert (inst.name, inst.opcode, inst.operands) == ("custom-call.1.0", "custom-call", ["Arg_0.1.0", "Arg_1.2.0"])
    assert speed.shape_bytes(inst.shape) == 4e6 + 4194304
    shapes = {"Arg_0.1.0": "f32[1000,1000]{1,0}", "Arg_1.2.0": "f32[1000,1000]{1,0}"}
    assert speed.HloBytes(HAND_HLO).instruction_bytes(inst, shapes) == 3 * 4e6  # the workspace is no traffic
    bare = speed.parse_hlo_instruction("ROOT d = f32[10]{0} add(p0, p1)")
    assert bare.root and bare.operands == ["p0", "p1"]
    assert speed.parse_hlo_instruction("%c = s32[] constant(0)").operands == []
    assert speed.parse_hlo_instruction("%c = pred[] constant(false)").operands == []
    assert speed.parse_hlo_instruction("%p = f32[2]{0} parameter(1)").args == "1"


def test_rollout_figures_count_each_familys_collection_by_hand():
    from envs.registry import make_env
    from globex_jax.algos import make_trainer
    from globex_jax.config import make_config

    env = make_env("point-robot")  # H = 20; the tiny preset: 2 draws an epoch, 2 test tasks, evaluated at epoch 0
    cfg = make_config("point-robot", "metacure", "tiny")
    # 2 draws x (2 pi_e meta-episodes of 2 episodes + 1 prior, 2 posterior, 1 extra pi episode) x 20 steps = 320;
    # sequential: the meta-episode's 2 x 20, then pi's 20; B: the 8 pi episodes of pass 2 beside the 2 test tasks'
    steps, sequential, B, _ = speed.rollout_figures(cfg, make_trainer(cfg, env).sizes)
    assert (steps, sequential, B) == (320, 60, 10)
    cfg = make_config("point-robot", "globex", "tiny")
    # 2 draws x (1 prior + 1 posterior slot) x 20 = 80; two passes of 20; pass 1: 2 slots + 2 test tasks x 2 episodes
    steps, sequential, B, _ = speed.rollout_figures(cfg, make_trainer(cfg, env).sizes)
    assert (steps, sequential, B) == (80, 40, 6)


@pytest.mark.slow  # the fused kernels' tool (an option off by default)
def test_kernels_tool_times_flax_layers_and_fused_kernels(tmp_path, capsys):
    """`speed kernels` on a small critic: a row for flax's layers (with and without gemm_reductions) and one per
    fused launch, each with its timings and its error against the float32 layers, appended to --out; a bad
    launch or width exits 2."""
    out = tmp_path / "kernels.md"
    assert speed.main(["kernels", "--seeds", "2", "--rows", "96", "--input", "9", "--hidden", "64,64", "--launch",
                       "32x4,64x8", "--calls", "2", "--repeats", "1", "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith("| flax") or line.startswith("| fused")]
    assert [r.split(" | ")[:2] for r in rows] == [["| flax layers", "-"], ["| flax layers, gemm_reductions", "-"],
                                                  ["| fused kernels", "32 x 4"], ["| fused kernels", "64 x 8"]]
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert float(cells[3]) > 0 and float(cells[4]) > 0, r  # forward, forward + backward us
        assert float(cells[8]) < 2e-2, r  # y within bfloat16's rounding of the float32 layers
    assert speed.main(["kernels", "--launch", "64"]) == 2
    assert speed.main(["kernels", "--hidden", "300"]) == 2
    assert "multiples of 64" in capsys.readouterr().err


def test_checkpoint_tool_times_each_staging_and_removes_its_checkpoints(tmp_path, capsys):
    """`speed checkpoint --no-epoch` on the tiny point robot: one row per staging and save, with the staging
    auto chose (host on the CPU backend), the background write's time, and the checkpoints removed; bad
    arguments exit 2 before anything is built."""
    out, where = tmp_path / "ckpt.md", tmp_path / "ckpts"
    assert speed.main(["checkpoint", "--env", "point-robot", "--preset", "tiny", "--seeds", "2", "--staging",
                       "host,device,auto", "--saves", "2", "--no-epoch", "--dir", str(where), "--out", str(out)]) == 0
    rows = [line for line in out.read_text().splitlines() if line.startswith(("| host", "| device", "| auto"))]
    assert [r.split(" | ")[:2] for r in rows] == [["| host (host)", "1"], ["| host (host)", "2"],
                                                  ["| device (device)", "1"], ["| device (device)", "2"],
                                                  ["| auto (host)", "1"], ["| auto (host)", "2"]]
    for r in rows:
        cells = [c.strip() for c in r.strip("|").split("|")]
        assert float(cells[2]) >= 0 and cells[3] == "n/a" and float(cells[6]) > 0, r
    assert not where.exists()
    capsys.readouterr()
    assert speed.main(["checkpoint", "--env", "point-robot", "--preset", "tiny", "--staging", "disk"]) == 2
    assert "--staging" in capsys.readouterr().err
    assert speed.main(["checkpoint", "--env", "point-robot", "--preset", "tiny", "--seeds", "1,2"]) == 2
    assert "--seeds" in capsys.readouterr().err
    where.mkdir()
    assert speed.main(["checkpoint", "--env", "point-robot", "--preset", "tiny", "--dir", str(where)]) == 2
    assert "--dir" in capsys.readouterr().err and where.exists()
