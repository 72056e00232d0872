"""The stage runner: map one pure-ish function over work items, locally or on a Ray cluster.

Every stage splits its input into shards and calls :func:`map_shards`. ``engine="local"`` runs the
function in this process (``workers=1``) or in a pool of worker processes; ``engine="ray"`` runs the
very same function as Ray tasks (on the cluster named by ``RAY_ADDRESS``, or a local one started
with ``workers`` CPUs). Results come back in input order; ``on_done`` is called as each finishes,
which is how the CLI drives its progress bar.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any, TypeVar

from bcsac.errors import RequestError

T = TypeVar("T")
R = TypeVar("R")

log = logging.getLogger(__name__)
ENGINES = ("local", "ray")


def _limit_threads() -> None:
    """Keep each worker process to one compute thread so workers don't fight over cores."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "POLARS_MAX_THREADS"):
        os.environ[var] = "1"
    try:
        import pyarrow as pa

        pa.set_cpu_count(1)
        pa.set_io_thread_count(1)
    except ImportError:  # pragma: no cover
        pass


def map_shards(
    fn: Callable[[T], R],
    items: Sequence[T],
    *,
    workers: int = 1,
    engine: str = "local",
    on_done: Callable[[int, R], None] | None = None,
) -> list[R]:
    """Apply ``fn`` to every item; return results in item order."""
    if check_engine(engine) == "ray":
        return _map_ray(fn, items, workers, on_done)
    if workers <= 1 or len(items) <= 1:
        results = []
        for i, item in enumerate(items):
            r = fn(item)
            if on_done is not None:
                on_done(i, r)
            results.append(r)
        return results
    return _map_pool(fn, items, workers, on_done)


def _pool_context(fn: Callable[..., Any]) -> Any:
    """A forkserver that has already imported ``fn``'s module (workers start in milliseconds and
    inherit no threads), or plain spawn where forkserver does not exist."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    module = getattr(getattr(fn, "func", fn), "__module__", None)
    if module and module != "__main__":
        ctx.set_forkserver_preload([module])
    return ctx


def _map_pool(
    fn: Callable[[T], R], items: Sequence[T], workers: int, on_done: Callable[[int, R], None] | None
) -> list[R]:
    ctx = _pool_context(fn)
    out: dict[int, R] = {}
    with ProcessPoolExecutor(
        max_workers=min(workers, len(items)), mp_context=ctx, initializer=_limit_threads
    ) as pool:
        pending: dict[Future[R], int] = {pool.submit(fn, item): i for i, item in enumerate(items)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                i = pending.pop(fut)
                out[i] = fut.result()
                if on_done is not None:
                    on_done(i, out[i])
    return [out[i] for i in range(len(items))]


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else :class:`~bcsac.errors.RequestError`."""
    if engine not in ENGINES:
        raise RequestError(f"unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    return engine


def start_ray(num_cpus: int) -> tuple[Any, bool]:
    """The ``ray`` module, initialised -> (ray, started here). Joins the cluster at
    ``RAY_ADDRESS`` when set, else starts a local one with ``num_cpus`` CPUs; a Ray already
    running is used as it is. Whoever started it (``started here``) shuts it down."""
    try:
        import ray
    except ImportError as exc:  # pragma: no cover
        raise RequestError("--engine ray needs Ray: pip install 'bcsac[ray]'") from exc
    if ray.is_initialized():
        return ray, False
    if os.environ.get("RAY_ADDRESS"):
        ray.init(address=os.environ["RAY_ADDRESS"])
    else:
        ray.init(num_cpus=max(num_cpus, 1), include_dashboard=False, log_to_driver=False)
    return ray, True


def _map_ray(
    fn: Callable[[T], R], items: Sequence[T], workers: int, on_done: Callable[[int, R], None] | None
) -> list[R]:
    ray, started_here = start_ray(workers)
    try:
        remote: Any = ray.remote(num_cpus=1)(_ray_call)
        refs = {remote.remote(fn, item): i for i, item in enumerate(items)}
        out: dict[int, R] = {}
        waiting = list(refs)
        while waiting:
            done, waiting = ray.wait(waiting, num_returns=1)
            i = refs[done[0]]
            out[i] = ray.get(done[0])
            if on_done is not None:
                on_done(i, out[i])
        return [out[i] for i in range(len(items))]
    finally:
        if started_here:
            ray.shutdown()


def _ray_call(fn: Callable[[T], R], item: T) -> R:
    _limit_threads()
    return fn(item)
