"""studies.executor: the local and Ray backends run the same tasks to the same results.

One local Ray instance (2 CPUs) is shared by the whole module; starting one costs ~8 s here.
"""

from __future__ import annotations

import os
import socket
import time

import numpy as np
import pytest

from studies.runtime.executor import TaskError, LocalExecutor, RayExecutor, make_executor

ray = pytest.importorskip("ray")


# Cell functions live at module level: Ray pickles them by reference and its workers import this
# module (a local instance hands them the test process's sys.path).
def _noise_sum(item: dict) -> dict:
    """A deterministic task: the sum of n seeded normals, and which process computed it."""
    x = np.random.default_rng(item["seed"]).standard_normal(item["n"])
    return {"seed": item["seed"], "sum": float(x.sum()), "pid": os.getpid()}


def _sleep_then_return(seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def _fail_on_two(x: int) -> int:
    if x == 2:
        raise ValueError(f"bad item {x}")
    return 10 * x


_local_calls: list = []


def _record_call(x: int) -> int:
    _local_calls.append(("fn", x))
    return x


@pytest.fixture(scope="module")
def ray_executor():
    ex = make_executor("ray", num_cpus=2)
    assert isinstance(ex, RayExecutor)
    yield ex
    ex.close()
    assert not ray.is_initialized()


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there any more
    return port


ITEMS = [{"seed": s, "n": 1000 + 7 * s} for s in range(5)]


def test_local_and_ray_give_the_same_results_in_input_order(ray_executor):
    expected = [float(np.random.default_rng(it["seed"]).standard_normal(it["n"]).sum()) for it in ITEMS]
    local = LocalExecutor().map(_noise_sum, ITEMS)
    remote = ray_executor.map(_noise_sum, ITEMS)
    assert [r["seed"] for r in remote] == [it["seed"] for it in ITEMS]
    # Same seeds, same NumPy: bit-identical, not merely close.
    assert [r["sum"] for r in local] == expected
    assert [r["sum"] for r in remote] == expected
    assert all(r["pid"] == os.getpid() for r in local)
    assert all(r["pid"] != os.getpid() for r in remote)  # really ran in Ray workers
    assert ray_executor.parallelism == 2


def test_ray_calls_on_result_in_completion_order(ray_executor):
    # Task 0 sleeps 2 s, task 1 returns at once; with 2 CPUs both run concurrently, so task 1
    # is reported first (the 2 s margin dwarfs worker scheduling jitter).
    calls = []
    results = ray_executor.map(_sleep_then_return, [2.0, 0.0], on_result=lambda i, r: calls.append((i, r)))
    assert results == [2.0, 0.0]
    assert calls == [(1, 0.0), (0, 2.0)]


def test_local_reports_each_cell_before_running_the_next():
    _local_calls.clear()
    results = LocalExecutor().map(
        _record_call, [3, 4], on_result=lambda i, r: _local_calls.append(("done", i, r))
    )
    assert results == [3, 4]
    assert _local_calls == [("fn", 3), ("done", 0, 3), ("fn", 4), ("done", 1, 4)]


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_a_failing_cell_is_reraised_naming_the_cell(kind, ray_executor):
    ex = LocalExecutor() if kind == "local" else ray_executor
    done = []
    with pytest.raises(TaskError) as info:
        ex.map(_fail_on_two, [0, 1, 2, 3], on_result=lambda i, r: done.append(i),
               names=lambda x: f"item-{x}")
    err = info.value
    assert err.index == 2 and err.item == 2 and err.label == "item-2"
    assert isinstance(err.cause, ValueError) and "bad item 2" in str(err.cause)
    assert str(err).startswith("task 2 (item-2) failed: ValueError: bad item 2")
    assert 2 not in done
    if kind == "local":
        assert done == [0, 1]  # stops at the first failure


def test_ray_executor_still_works_after_a_failure(ray_executor):
    assert ray_executor.map(_fail_on_two, [0, 1]) == [0, 10]


def test_unreachable_address_fails_fast_with_a_clear_message():
    port = _closed_port()
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=rf"--ray-address 127\.0\.0\.1:{port}: no Ray cluster reachable"):
        make_executor("ray", address=f"127.0.0.1:{port}", connect_timeout=5.0)
    assert time.perf_counter() - t0 < 15.0


def test_address_that_is_not_a_ray_server_is_refused():
    # A listening socket that never speaks HTTP/2: the handshake times out after connect_timeout.
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    try:
        t0 = time.perf_counter()
        with pytest.raises(ValueError, match="not a Ray|no answer within 1 s"):
            make_executor("ray", address=f"127.0.0.1:{port}", connect_timeout=1.0)
        assert time.perf_counter() - t0 < 5.0
    finally:
        srv.close()


def test_malformed_address_is_refused():
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        make_executor("ray", address="no-port-here")


def test_unknown_kind_lists_the_valid_kinds():
    with pytest.raises(ValueError, match=r"unknown executor 'dask'; valid executors: local, ray"):
        make_executor("dask")


def test_local_kind_refuses_a_ray_address():
    with pytest.raises(ValueError, match="--ray-address needs --executor ray"):
        make_executor("local", address="127.0.0.1:6379")


def test_local_executor_is_a_context_manager():
    with make_executor() as ex:
        assert ex.kind == "local" and ex.parallelism == 1
        assert ex.map(_record_call, []) == []
        assert ex.describe() == {"kind": "local", "parallelism": 1}
