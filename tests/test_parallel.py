"""parallel_map: the same ordered results on every backend and worker count."""

from __future__ import annotations

import os

import numpy as np
import pytest

from torchctrl.parallel import ParallelConfig, parallel_map
from torchctrl.scenario import ConfigError


def make_noisy_square(scale: float):
    """A worker with per-process state (its pid) whose result depends on the item alone."""
    pid = os.getpid()

    def work(seed: int) -> tuple[int, float, int]:
        value = float(np.random.default_rng(seed).normal() * scale)
        return seed, value * value, pid

    return work


def _values(results):
    return [(seed, value) for seed, value, _ in results]


def test_local_workers_give_the_serial_results_in_order():
    items = list(range(13))
    serial = parallel_map(make_noisy_square, 2.0, items, ParallelConfig(workers=1))
    pooled = parallel_map(make_noisy_square, 2.0, items, ParallelConfig(workers=2))
    assert [s for s, _, _ in serial] == items
    assert _values(pooled) == _values(serial)
    assert len({pid for _, _, pid in serial}) == 1
    assert all(pid != os.getpid() for _, _, pid in pooled)


def test_on_result_sees_every_result():
    seen = []
    parallel_map(make_noisy_square, 1.0, [3, 1, 2], ParallelConfig(workers=2), seen.append)
    assert sorted(s for s, _, _ in seen) == [1, 2, 3]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"backend": "dask"}, "backend"),
        ({"workers": 0}, "workers"),
        ({"address": "x:1"}, "address"),
    ],
)
def test_config_is_validated(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        ParallelConfig(**kwargs)


@pytest.mark.slow
def test_ray_gives_the_local_results():
    ray = pytest.importorskip("ray")
    import sys

    from ray import cloudpickle

    # the test's worker lives in this test module, which Ray's workers cannot import
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    items = list(range(9))
    local = parallel_map(make_noisy_square, 3.0, items, ParallelConfig(workers=2))
    try:
        on_ray = parallel_map(
            make_noisy_square, 3.0, items, ParallelConfig(backend="ray", workers=2)
        )
    finally:
        ray.shutdown()
    assert _values(on_ray) == _values(local)
    assert all(pid != os.getpid() for _, _, pid in on_ray)


def make_failing_worker(kind: str):
    """A worker factory that raises while the process builds it."""
    if kind == "plain":
        raise ValueError("no solver for this scenario")
    raise UnpicklableError()


class UnpicklableError(Exception):
    def __init__(self) -> None:
        super().__init__("holds a lambda")
        self.callback = lambda: None


FAILING_SETUP = """
from tests.test_parallel import make_failing_worker
from torchctrl.parallel import ParallelConfig, parallel_map
for kind in ("plain", "unpicklable"):
    try:
        parallel_map(make_failing_worker, kind, [1, 2, 3], ParallelConfig(workers=2))
    except Exception as exc:
        print(kind, type(exc).__name__, exc)
"""


def test_a_worker_whose_set_up_fails_fails_the_call_instead_of_hanging():
    from tests.conftest import run_python

    # without the guard the pool restarts the failing process for ever: the timeout fails it
    lines = run_python(FAILING_SETUP, timeout=120).splitlines()
    assert lines[0] == "plain ValueError no solver for this scenario"
    assert lines[1].startswith("unpicklable RuntimeError a worker's set-up failed: Unpickl")


def test_a_worker_pool_keeps_its_processes_over_several_maps():
    from torchctrl.parallel import WorkerPool

    serial = parallel_map(make_noisy_square, 2.0, list(range(8)), ParallelConfig(workers=1))
    with WorkerPool(make_noisy_square, 2.0, ParallelConfig(workers=2)) as pool:
        first, second = pool.map(list(range(8))), pool.map(list(range(8)))
    assert _values(first) == _values(second) == _values(serial)
    pids = {pid for _, _, pid in first + second}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2  # the same two processes, not four
    with WorkerPool(make_noisy_square, 2.0, ParallelConfig(workers=1)) as here:
        assert {pid for _, _, pid in here.map([1, 2]) + here.map([3])} == {os.getpid()}
    with pytest.raises(RuntimeError, match="inside a with block"):
        pool.map([1])


def test_a_pool_that_finished_lets_its_processes_exit_and_a_failed_one_terminates_them():
    from torchctrl.parallel import WorkerPool

    with WorkerPool(make_noisy_square, 2.0, ParallelConfig(workers=2)) as pool:
        pool.map(list(range(4)))
        processes = list(pool._pool._pool)
    # exit code 0: they ran their exit handlers (a terminated one leaks its named semaphores)
    assert len(processes) == 2 and [p.exitcode for p in processes] == [0, 0]
    with (
        pytest.raises(KeyError),
        WorkerPool(make_noisy_square, 2.0, ParallelConfig(workers=2)) as pool,
    ):
        pool.map(list(range(4)))
        processes = list(pool._pool._pool)
        raise KeyError("stop")
    for process in processes:
        process.join(timeout=10)
    assert [p.exitcode for p in processes] == [-15, -15]  # SIGTERM: no waiting on a failure


@pytest.mark.slow
def test_the_pool_benchmark_runs_and_finds_the_same_results():
    import json
    import subprocess
    import sys

    from tests.conftest import REPO_ROOT

    script = str(REPO_ROOT / "scripts" / "bench_pools.py")
    done = subprocess.run(
        [sys.executable, script, "--quick"], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    for part in ("reference_scores", "mujoco_cec", "dagger"):
        assert out[part]["same_results"] is True, part
        assert out[part]["baseline"]["median_s"] > 0 and out[part]["pooled"]["median_s"] > 0
