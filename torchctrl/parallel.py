"""Embarrassingly parallel work on local processes or on a Ray cluster, with the same results.

:func:`parallel_map` applies a worker to a list of items and returns the results in the order
of the items. Each worker process builds its expensive state once (a CasADi solver, a loaded
policy) with ``make_worker(worker_args)``, then serves many items; CasADi's thread map with
IPOPT is not safe, so every backend runs one solver per *process*, never per thread.

Backends (:class:`ParallelConfig`):

- ``"local"``: ``workers`` processes of a :mod:`multiprocessing` pool started with ``spawn``
  (a forked child of a process whose torch/OpenMP thread pool has run can deadlock), each with
  one torch thread, or the calling process itself when ``workers == 1``. A script that starts
  them needs the usual ``if __name__ == "__main__":`` guard.
- ``"ray"``: ``workers`` Ray actors. ``address`` (or ``RAY_ADDRESS``) joins a running cluster
  (``ray start --head`` on one machine, ``ray start --address …`` on the others); with neither,
  a local Ray with ``workers`` CPUs is started. Ray is an optional extra:
  ``pip install -e '.[ray]'``.

Determinism: a result depends only on its item (every item carries its own seed), so both
backends, any number of workers and any scheduling order give the same results, bit for bit.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from torchctrl.scenario import ConfigError, require, require_int

BACKENDS = ("local", "ray")
"""Where the parallel work runs."""

WorkerFactory = Callable[[Any], Callable[[Any], Any]]
"""``make_worker(worker_args) -> worker``; ``worker(item) -> result``. Must be picklable (a
module-level function), because it is sent to the worker processes."""


@dataclass(frozen=True)
class ParallelConfig:
    """Where embarrassingly parallel work (CEC labelling, evaluation sweeps, bound draws) runs."""

    backend: Literal["local", "ray"] = "local"
    """``"local"``: processes on this machine; ``"ray"``: Ray actors (local or a cluster)."""
    workers: int = 2
    """Worker processes (local) or Ray actors; each holds one copy of the worker's state."""
    address: str | None = None
    """Ray only: the cluster to join (``ray start --head`` prints it); ``None`` uses the
    ``RAY_ADDRESS`` environment variable, or starts a local Ray when that is unset too."""

    def __post_init__(self) -> None:
        backend_ok = self.backend in BACKENDS
        require(backend_ok, "backend", f"must be one of {BACKENDS}, got {self.backend!r}")
        require_int(self.workers, "workers", 1)
        address_ok = self.address is None or self.backend == "ray"
        require(address_ok, "address", "is only used with backend = 'ray'")


_PROCESS_WORKER: list[Callable[[Any], Any]] = []
"""The worker of a local pool's child process (set once by its initializer)."""


def _init_process(make_worker: WorkerFactory, worker_args: Any) -> None:
    import torch

    torch.set_num_threads(1)  # the pool's processes share the cores
    _PROCESS_WORKER[:] = [make_worker(worker_args)]


def _run_in_process(indexed: tuple[int, Any]) -> tuple[int, Any]:
    index, item = indexed
    return index, _PROCESS_WORKER[0](item)


def _local_map(
    make_worker: WorkerFactory, worker_args: Any, items: Sequence[Any], workers: int
) -> Iterator[tuple[int, Any]]:
    if workers == 1 or len(items) <= 1:
        worker = make_worker(worker_args)
        yield from ((index, worker(item)) for index, item in enumerate(items))
        return
    processes, init = min(workers, len(items)), (make_worker, worker_args)
    with mp.get_context("spawn").Pool(processes, _init_process, init) as pool:
        yield from pool.imap_unordered(_run_in_process, list(enumerate(items)))


def _ray_map(
    make_worker: WorkerFactory,
    worker_args: Any,
    items: Sequence[Any],
    workers: int,
    address: str | None,
) -> Iterator[tuple[int, Any]]:
    try:
        import ray
        from ray.util import ActorPool
    except ImportError as exc:
        raise ConfigError(
            "backend: 'ray' needs Ray, which is an optional extra: pip install -e '.[ray]'"
        ) from exc
    address = address or os.environ.get("RAY_ADDRESS") or None
    if not ray.is_initialized():
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)

    @ray.remote(num_cpus=1)
    class _Actor:
        def __init__(self, factory: WorkerFactory, args: Any) -> None:
            self.worker = factory(args)

        def run(self, indexed: tuple[int, Any]) -> tuple[int, Any]:
            return indexed[0], self.worker(indexed[1])

    args_ref = ray.put(worker_args)
    actors = [_Actor.remote(make_worker, args_ref) for _ in range(min(workers, len(items)))]
    pool = ActorPool(actors)
    yield from pool.map_unordered(lambda actor, job: actor.run.remote(job), list(enumerate(items)))
    for actor in actors:
        ray.kill(actor)


def parallel_map(
    make_worker: WorkerFactory,
    worker_args: Any,
    items: Sequence[Any],
    config: ParallelConfig | None = None,
    on_result: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``[make_worker(worker_args)(item) for item in items]``, computed in parallel.

    ``make_worker`` (picklable, module-level) builds one worker per process from
    ``worker_args`` (sent once to each); each result must depend on its item alone (seed it from
    the item); ``config`` defaults to 2 local processes; ``on_result`` is called in the caller's
    process with each result as it arrives (progress). Returns the results in the order of
    ``items``, whatever the backend and the scheduling.
    """
    config = config or ParallelConfig()
    if config.backend == "ray":
        stream = _ray_map(make_worker, worker_args, items, config.workers, config.address)
    else:
        stream = _local_map(make_worker, worker_args, items, config.workers)
    results: list[Any] = [None] * len(items)
    for index, result in stream:
        results[index] = result
        if on_result is not None:
            on_result(result)
    return results
