"""Embarrassingly parallel work on local processes or on a Ray cluster, with the same results.

:func:`parallel_map`: each process builds its state once, ``make_worker(worker_args)`` (one CasADi
solver per process). ``"local"``: a ``spawn`` pool (scripts need the ``__main__`` guard), one
torch thread each; ``"ray"``: a :mod:`ray.util.multiprocessing` pool. A result depends on its
item alone, so every backend and worker count gives the same results, bit for bit. An error in
a worker's set-up or task is raised here, with its type where it pickles."""

import functools
import multiprocessing as mp
import os
import pickle
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Literal

from torchctrl.scenario import ConfigError, require, require_int

BACKENDS = ("local", "ray")
WorkerFactory = Callable[[Any], Callable[[Any], Any]]  # make_worker(args)(item) -> result


@dataclass(frozen=True)
class ParallelConfig:
    """Where embarrassingly parallel work (CEC labelling, evaluation sweeps, bound draws) runs."""

    backend: Literal["local", "ray"] = "local"
    """``"local"``: processes on this machine; ``"ray"``: Ray actors (local or a cluster)."""
    workers: int = 2
    """Worker processes (local) or Ray actors; each holds one copy of the worker's state."""
    address: str | None = None
    """Ray only: the cluster to join (None: ``RAY_ADDRESS``, or a local Ray when that is unset)."""

    def __post_init__(self) -> None:
        backend_ok = self.backend in BACKENDS
        require(backend_ok, "backend", f"must be one of {BACKENDS}, got {self.backend!r}")
        require_int(self.workers, "workers", 1)
        address_ok = self.address is None or self.backend == "ray"
        require(address_ok, "address", "is only used with backend = 'ray'")


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """torch's intra-op thread count is ``count`` inside the block, and what it was after."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


_PROCESS_WORKER: list[Callable[[Any], Any]] = []  # a pool process's worker, set by its initializer


def _init_process(make_worker: WorkerFactory, worker_args: Any) -> None:
    import torch

    torch.set_num_threads(1)  # the pool's processes share the cores
    try:
        worker = make_worker(worker_args)
    except Exception as exc:  # a pool restarts a process whose initializer raised, for ever
        worker = functools.partial(_raise_setup_error, _sendable(exc))
    _PROCESS_WORKER[:] = [worker]


def _sendable(exc: Exception) -> Exception:
    """``exc`` if it survives pickling (so the caller gets its type), else a RuntimeError."""
    try:
        pickle.loads(pickle.dumps(exc))
    except Exception:
        return RuntimeError(f"a worker's set-up failed: {exc!r}")
    return exc


def _raise_setup_error(exc: Exception, _item: Any) -> Any:
    """Every task of a process whose worker could not be built fails with the set-up error."""
    raise exc


def _run_in_process(indexed: tuple[int, Any]) -> tuple[int, Any]:
    return indexed[0], _PROCESS_WORKER[0](indexed[1])


def _pool(config: ParallelConfig, processes: int, init: tuple[WorkerFactory, Any]) -> Any:
    """A pool of ``processes`` local processes or Ray actors, each running ``_init_process``."""
    if config.backend == "local":
        return mp.get_context("spawn").Pool(processes, _init_process, init)
    try:
        import ray
        from ray.util.multiprocessing import Pool
    except ImportError as exc:
        message = "backend: 'ray' needs Ray, which is an optional extra: pip install -e '.[ray]'"
        raise ConfigError(message) from exc
    address = config.address or os.environ.get("RAY_ADDRESS") or None
    if not ray.is_initialized() and address:
        ray.init(address=address, log_to_driver=False)
    elif not ray.is_initialized():
        ray.init(num_cpus=config.workers, include_dashboard=False, log_to_driver=False)
    return Pool(processes, _init_process, init, ray_remote_args={"num_cpus": 1})


class WorkerPool:
    """Processes (or Ray actors) that keep their worker, ``make_worker(worker_args)``, over several
    :meth:`map` calls, so that a pool's start (spawn, imports, a solver build per process) is paid
    once. A context manager, whose processes start at the first call; with ``workers = 1``
    (local), or inside a pool's process, the worker is built once in this process (``size``: at
    most this many processes)."""

    def __init__(
        self,
        make_worker: WorkerFactory,
        worker_args: Any,
        config: ParallelConfig | None = None,
        size: int | None = None,
    ) -> None:
        self.make_worker, self.worker_args = make_worker, worker_args
        self.config = config or ParallelConfig()
        self.processes = min(self.config.workers, size if size is not None else self.config.workers)
        nested = mp.current_process().daemon  # a pool's process cannot start a pool of its own
        serial = self.config.backend == "local" and (self.processes <= 1 or nested)
        self.local = serial or self.processes < 1  # no items: no pool either
        self._pool: Any = None
        self._worker: Callable[[Any], Any] | None = None
        self._open = False

    def __enter__(self) -> "WorkerPool":
        self._open = True
        return self

    def __exit__(self, *exc: Any) -> None:
        self._open = False
        if self._pool is not None:
            pool, self._pool = self._pool, None
            if exc[0] is None:
                # let the processes exit on their own: a terminated process skips its exit
                # handlers and leaks its named semaphores (tqdm's lock, made in every process)
                pool.close()
                pool.join()
            else:
                pool.__exit__(*exc)

    def stream(self, items: Sequence[Any]) -> Iterator[tuple[int, Any]]:
        """(index, result) pairs as they finish; the processes start at the first call."""
        if not self._open:
            raise RuntimeError("WorkerPool: use it inside a with block")
        if self.local:
            if self._worker is None:
                self._worker = self.make_worker(self.worker_args)
            yield from ((index, self._worker(item)) for index, item in enumerate(items))
        elif items:
            if self._pool is None:
                init = (self.make_worker, self.worker_args)
                self._pool = _pool(self.config, self.processes, init).__enter__()
            yield from self._pool.imap_unordered(_run_in_process, list(enumerate(items)))

    def map(
        self, items: Sequence[Any], on_result: Callable[[Any], None] | None = None
    ) -> list[Any]:
        """``[worker(item) for item in items]`` in order; ``on_result(result)`` as each finishes."""
        results: list[Any] = [None] * len(items)
        for index, result in self.stream(items):
            results[index] = result
            if on_result is not None:
                on_result(result)
        return results


def parallel_map(
    make_worker: WorkerFactory,
    worker_args: Any,
    items: Sequence[Any],
    config: ParallelConfig | None = None,
    on_result: Callable[[Any], None] | None = None,
) -> list[Any]:
    """``[make_worker(worker_args)(item) for item in items]`` in parallel (a
    :class:`WorkerPool` for this call); ``on_result(result)``."""
    with WorkerPool(make_worker, worker_args, config, size=len(items)) as pool:
        return pool.map(items, on_result)
