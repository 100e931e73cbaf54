"""--devices (issue 21): the stacked runs sharded over local devices give the single-device numbers, and a
checkpoint of sharded state resumes onto another device count.

The CPU shows 4 devices only with XLA_FLAGS=--xla_force_host_platform_device_count=4 set before jax starts, so
the runs are made by tests/devices_worker.py in one subprocess (2 seeds x a 2-value sweep, 2 tiny epochs on the
point robot, for each device count) and checked here.
"""

from __future__ import annotations

import os

import pytest

from tests.conftest import start_worker, worker_results

pytestmark = pytest.mark.slow  # a 4-device worker: over 3 minutes of compiles on a 2-core CPU (make test-slow)

TOLERANCE = 1e-3  # |adapt_return difference| allowed between device counts (issue 21)


@pytest.fixture(scope="module")
def devices_run():
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "devices_worker.py")
    # Three device counts compile three epoch programs; a lower LLVM optimisation level halves their compiles
    # (as for the smoke worker), and every run of the comparison is compiled with it.
    proc = start_worker(script, [], "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0")
    try:
        return worker_results(proc, timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def by_run(rows):
    return {(r["epoch"], r["seed"], r["lr_policy"]): r for r in rows}


def assert_same_numbers(rows, reference):
    got, want = by_run(rows), by_run(reference)
    assert sorted(got) == sorted(want) and len(want) == 2 * 4  # 2 epochs x 4 runs
    for key, row in want.items():
        assert abs(got[key]["adapt_return"] - row["adapt_return"]) <= TOLERANCE, key
        assert got[key]["env_steps"] == row["env_steps"] and got[key]["grad_steps"] == row["grad_steps"], key


def test_the_worker_sees_four_devices(devices_run):
    assert devices_run["local_devices"] == 4


def test_four_devices_give_the_one_device_numbers(devices_run):
    res = devices_run["results"]
    assert_same_numbers(res["four"]["rows"], res["one"]["rows"])


def test_the_state_is_sharded_along_the_runs_with_no_communication(devices_run):
    placed = devices_run["placements"]
    assert placed["1"]["devices_per_leaf"] == [1]
    assert placed["4"]["devices_per_leaf"] == [4]
    assert placed["4"]["specs"] == ["['runs']"]  # NamedSharding(mesh, P("runs")) on every leaf
    assert placed["2"]["devices_per_leaf"] == [2]  # the resumed run's restored state
    for n, info in placed.items():
        assert not any(info["collectives"].values()), (n, info["collectives"])


def test_a_sharded_checkpoint_resumes_onto_another_device_count(devices_run):
    res = devices_run["results"]
    resumed = res["resumed"]
    assert resumed["resumed_from"] == 1
    assert "resumed" in resumed["resume_note"] and "from epoch 1" in resumed["resume_note"]
    assert [r["epoch"] for r in resumed["stopped_rows"]] == [1] * 4
    assert_same_numbers(resumed["rows"], res["one"]["rows"])


def test_the_device_count_is_recorded(devices_run):
    res = devices_run["results"]
    assert (res["one"]["config_devices"], res["one"]["summary_devices"]) == (1, 1)
    assert (res["four"]["config_devices"], res["four"]["summary_devices"]) == (4, 4)
    assert res["resumed"]["summary_devices"] == 2  # the finishing process's count


def test_device_counts_that_cannot_run_are_refused_before_anything_is_written(devices_run):
    refused = devices_run["refusals"]
    for name, r in refused.items():
        assert r["code"] == 2 and r["err"].startswith("error: devices:"), (name, r)
        assert not r["wrote"], name
    assert "3 runs" in refused["uneven"]["err"] and "--devices 2" in refused["uneven"]["err"]
    assert "--devices 5" in refused["too_many"]["err"] and "4 local cpu devices" in refused["too_many"]["err"]


def test_the_speed_tool_reports_per_device(devices_run):
    res = devices_run["speed"]
    refused = res["refused"]
    assert refused["code"] == 2 and "3 runs" in refused["err"] and "--devices 2" in refused["err"]
    assert res["code"] == 0
    row = dict(zip(res["header"], res["row"]))
    assert (row["seeds"], row["devices"]) == ("2", "2")
    assert float(row["state GiB per device"]) > 0
    per_device = float(row["env steps/s per device"].replace(",", ""))
    assert per_device > 0 and row["peak GiB per device"] == "n/a"  # a CPU keeps no peak
    runs, runs_per_device = row["runs/h (per device)"].replace(",", "").rstrip(")").split(" (")
    assert float(runs_per_device) == pytest.approx(float(runs) / 2, rel=1e-3)
