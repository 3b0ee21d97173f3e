"""Running independent jobs in parallel: a local process pool or a Dask cluster.

What ``gateway analyze --jobs/--scheduler`` and ``gateway sweep --jobs/--scheduler`` share:
each job is a picklable call ``fn(item, **kwargs)``; the results come back in the order
of ``items`` whatever order they finish in, and ``progress`` is told the fraction done
as each one finishes.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

from .config import ConfigError


def parallel_map(fn: Callable[..., Any], items: Sequence[Any], jobs: int = 1,
                 scheduler: str | None = None,
                 progress: Callable[[float], None] | None = None, **kwargs: Any) -> list[Any]:
    """``[fn(item, **kwargs) for item in items]`` in this process (``jobs`` 1), on ``jobs``
    processes here, or on the workers of the Dask scheduler at ``scheduler``
    (``tcp://host:8786``), which must have this package installed.

    Raises
    ------
    ConfigError
        dask.distributed missing, or the scheduler out of reach.
    """
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done / len(items))

    if scheduler is None and (jobs == 1 or len(items) == 1):
        results = []
        for item in items:
            results.append(fn(item, **kwargs))
            tick()
        return results
    if scheduler is not None:
        try:
            from dask.distributed import Client, as_completed
        except ImportError as exc:
            raise ConfigError("--scheduler needs dask.distributed: pip install "
                              "'hydraulic-hil[dask]'") from exc
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") \
                from exc
        with client:
            futures = client.map(fn, list(items), pure=False, **kwargs)
            for _ in as_completed(futures):
                tick()
            return list(client.gather(futures))
    from concurrent.futures import ProcessPoolExecutor, as_completed as finished

    with ProcessPoolExecutor(max_workers=max(1, min(jobs, len(items)))) as pool:
        futures = [pool.submit(fn, item, **kwargs) for item in items]
        for _ in finished(futures):
            tick()
        return [f.result() for f in futures]
