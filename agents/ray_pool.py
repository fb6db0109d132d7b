"""A process pool on Ray: the same ``imap`` as ``multiprocessing.Pool``, run by Ray actors.

Each actor is one worker process that runs the pool's initializer once (loading the policy, the
sampler and its bank), then takes tasks one at a time; results come back in task order, so a
seeded run gives the same results on either backend. On a cluster the actors spread over its
nodes; the driver only sends tasks and gathers results.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from types import ModuleType
from typing import Any

# Tasks submitted per actor beyond the one it runs: enough that no actor waits for the driver.
TASKS_AHEAD_PER_ACTOR = 2


def require_ray() -> ModuleType:
    """Import ray, or say how to install it."""
    try:
        import ray
    except ImportError as error:
        raise ImportError(
            "this needs Ray with RLlib, which the core install leaves out: pip install 'transfusor-env[ray]'"
        ) from error
    return ray


class _Worker:
    """One Ray actor: the pool's initializer once, then one task per call."""

    def __init__(self, initializer: Callable[..., None] | None, initargs: tuple) -> None:
        if initializer is not None:
            initializer(*initargs)

    def run(self, function: Callable[[Any], Any], task: Any) -> Any:
        return function(task)


class RayPool:
    """``with RayPool(workers, initializer, initargs) as pool: pool.imap(run_episode, tasks)``.

    :param workers: actors (one CPU each)
    :param initializer: called once in each actor before its first task (as in multiprocessing.Pool)
    :param initargs: its arguments
    :param address: a Ray cluster address ('auto', 'ray://head:10001'); None starts a local Ray
        with ``workers`` CPUs, or joins the one this process already runs
    """

    def __init__(
        self,
        workers: int,
        initializer: Callable[..., None] | None = None,
        initargs: tuple = (),
        address: str | None = None,
    ) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {workers!r}")
        self._ray = require_ray()
        self._started = not self._ray.is_initialized()
        if self._started:
            local = {"num_cpus": workers} if address is None else {}
            self._ray.init(address=address, include_dashboard=False, log_to_driver=False,
                           runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}}, **local)  # fmt: skip
        actor = self._ray.remote(num_cpus=1)(_Worker)
        self._actors = [actor.remote(initializer, initargs) for _ in range(workers)]

    def imap(self, function: Callable[[Any], Any], tasks: Iterable[Any]) -> Iterator[Any]:
        """Results of ``function(task)`` in task order, as each becomes available.

        ``tasks`` is read as the actors take them, a few ahead of each actor (``ActorPool.map``
        would submit every task at once, holding them all in memory).
        """
        from ray.util import ActorPool

        pool = ActorPool(self._actors)
        ahead = TASKS_AHEAD_PER_ACTOR * len(self._actors)
        for submitted, task in enumerate(tasks, 1):
            pool.submit(lambda actor, task: actor.run.remote(function, task), task)
            if submitted >= ahead:
                yield self._next(pool)
        while pool.has_next():
            yield self._next(pool)

    def _next(self, pool) -> Any:
        # A task's exception comes back as it was raised, as multiprocessing.Pool gives it: Ray's
        # RayTaskError carries the worker's whole traceback in its message, which a command line
        # that reports a bad policy in one line would print. The traceback stays in the chain.
        try:
            return pool.get_next()
        except self._ray.exceptions.RayTaskError as error:
            cause = getattr(error, "cause", None)
            if isinstance(cause, Exception):
                raise cause from error
            raise

    def close(self) -> None:
        for actor in self._actors:
            self._ray.kill(actor)
        self._actors = []
        if self._started:
            self._ray.shutdown()

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()
