"""Executors: where per-object work and per-sequence work run.

Two kinds of work fan out:

* ``map_objects(spec, tasks)``: step (a) of a back-end round, one task per object (latent
  refinement with poses fixed). The expensive state a task needs (the shape prior, a mapper)
  is built by ``spec.setup`` ONCE per worker and reused by every task that worker runs, and by
  every later call with the same ``WorkerSpec`` object (the workers stay up until ``close()``).
* ``map_sequences(fn, items)``: batch mapping, one independent task per sequence.

``local`` runs everything in this process, one task after the other. ``ray`` runs per-object
tasks on Ray actors (one CPU each) and per-sequence tasks as Ray tasks. Ray is an optional
dependency (``pip install gom-graph[ray]``): this module never imports it at import time.

Each result is a ``TaskResult`` carrying a value or an error string, so one failing object
(an exception, or a worker process that dies) costs only that object, after ``max_retries``
retries. Every task carries its own seed; the worker seeds torch with it and runs with a fixed
number of torch and Open3D threads, so ``local`` and ``ray`` give the same results. See
docs/scale_out.md.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import re
import traceback
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from gom_graph.errors import InputError
from gom_graph.threads import compute_threads as _compute_threads

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- task types
@dataclass(frozen=True)
class ObjectTask:
    """One object's share of a round."""

    object_id: int
    """Identifies the object (results are returned in task order and carry it too)."""
    payload: Any
    """Arguments of ``WorkerSpec.fn`` for this object (must pickle for ``ray``)."""
    seed: int = 0
    """Seed of everything random in this task; see ``object_seed``."""


@dataclass
class TaskResult:
    """Outcome of one task: ``value`` when ``error`` is None."""

    key: int
    """The task's ``object_id`` (``map_objects``) or the item's index (``map_sequences``)."""
    value: Any = None
    """What the task function returned (None on failure)."""
    error: str | None = None
    """Why the last attempt failed (exception type and message, or the worker's death)."""
    attempts: int = 1
    """How many times the task ran."""

    @property
    def ok(self) -> bool:
        return self.error is None


def _no_setup() -> None:
    return None


@dataclass(frozen=True, eq=False)
class WorkerSpec:
    """Per-object work: ``fn(setup(*setup_args, **setup_kwargs), task)``.

    Compared by identity: reuse one spec object across rounds to keep its workers (and the
    state they built) alive."""

    fn: Callable[[Any, ObjectTask], Any]
    """The per-object function; module-level (picklable) for ``ray``."""
    setup: Callable[..., Any] = _no_setup
    """Builds the expensive worker state (e.g. ``gom_graph.registry.PRIORS.create``), once
    per worker."""
    setup_args: tuple = ()
    """Positional arguments of ``setup``."""
    setup_kwargs: Mapping[str, Any] = field(default_factory=dict)
    """Keyword arguments of ``setup``."""
    threads: int | None = 1
    """torch and Open3D threads while a task runs (None: leave as is). Part of determinism: a
    float reduction may round differently with another thread count."""


def object_seed(base_seed: int, object_id: int, round_index: int = 0) -> int:
    """A 31-bit seed of one object in one round, independent of task order and placement."""
    state = np.random.SeedSequence([int(base_seed), int(object_id), int(round_index)])
    return int(state.generate_state(1)[0] & 0x7FFFFFFF)


def describe_error(err: BaseException) -> str:
    """``Type: message`` of an exception (the message only, no traceback)."""
    return f"{type(err).__name__}: {err}"


# ----------------------------------------------------------------------------- worker side
def run_object_task(spec: WorkerSpec, state: Any, task: ObjectTask) -> Any:
    """Run one task the same way on every executor: seed torch, fix the threads, call fn."""
    import torch

    with _compute_threads(spec.threads):
        torch.manual_seed(task.seed)
        return spec.fn(state, task)


def run_sequence_task(fn: Callable[[Any], Any], threads: int | None, item: Any) -> Any:
    """Run one per-sequence task the same way on every executor: ``fn(item)`` with a fixed
    number of torch and Open3D threads (see ``gom_graph.threads.compute_threads``)."""
    with _compute_threads(threads):
        return fn(item)


class ObjectWorker:
    """Holds one worker's state; becomes a Ray actor class under ``RayExecutor``."""

    def __init__(self, spec: WorkerSpec) -> None:
        self.spec = spec
        with _compute_threads(spec.threads):
            self.state = spec.setup(*spec.setup_args, **dict(spec.setup_kwargs))

    def run(self, task: ObjectTask) -> Any:
        return run_object_task(self.spec, self.state, task)

    def ping(self) -> None:
        """An empty call (round-trip overhead)."""
        return None


# ----------------------------------------------------------------------------- executors
class Executor(ABC):
    """Runs per-object and per-sequence work; a context manager (``close()`` on exit)."""

    @abstractmethod
    def map_objects(self, spec: WorkerSpec, tasks: Sequence[ObjectTask]) -> list[TaskResult]:
        """One result per task, in task order."""

    @abstractmethod
    def map_sequences(self, fn: Callable[[Any], Any], items: Sequence[Any],
                      threads: int | None = 1) -> list[TaskResult]:
        """``fn(item)`` for every item, one result per item in order (key = index). ``fn`` gets
        its seed from the item: nothing random is shared between items. Each task runs with
        ``threads`` torch and Open3D threads (None: leave as is), the same on every executor."""

    def close(self) -> None:
        """Release the workers."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_tasks(tasks: Sequence[ObjectTask]) -> None:
    ids = [task.object_id for task in tasks]
    if len(set(ids)) != len(ids):
        raise InputError(f"map_objects: object ids must be unique, got {ids}")


class LocalExecutor(Executor):
    """Everything in this process, one task after the other (the default)."""

    def __init__(self, max_retries: int = 0) -> None:
        if max_retries < 0:
            raise InputError(f"max_retries must be >= 0, got {max_retries}")
        self.max_retries = max_retries
        self._workers: dict[WorkerSpec, ObjectWorker] = {}

    @classmethod
    def from_config(cls, config: "ExecutorConfig") -> "LocalExecutor":
        return cls(max_retries=config.local_max_retries)

    def map_objects(self, spec: WorkerSpec, tasks: Sequence[ObjectTask]) -> list[TaskResult]:
        _check_tasks(tasks)
        if not tasks:
            return []
        worker = self._workers.get(spec)
        if worker is None:
            worker = self._workers[spec] = ObjectWorker(spec)
        return [self._attempt(task.object_id, worker.run, task) for task in tasks]

    def map_sequences(self, fn: Callable[[Any], Any], items: Sequence[Any],
                      threads: int | None = 1) -> list[TaskResult]:
        task = functools.partial(run_sequence_task, fn, threads)
        return [self._attempt(i, task, item) for i, item in enumerate(items)]

    def _attempt(self, key: int, fn: Callable[[Any], Any], arg: Any) -> TaskResult:
        for attempt in range(1, self.max_retries + 2):
            try:
                return TaskResult(key, fn(arg), attempts=attempt)
            except Exception as err:  # noqa: BLE001 - reported per task by design
                log.debug("task %s failed (attempt %d): %s", key, attempt, traceback.format_exc())
                error = describe_error(err)
        log.warning("task %s failed after %d attempts: %s", key, self.max_retries + 1, error)
        return TaskResult(key, error=error, attempts=self.max_retries + 1)

    def close(self) -> None:
        self._workers.clear()


@dataclass
class _Job:
    key: int
    arg: Any
    attempts: int = 0


class RayExecutor(Executor):
    """Per-object tasks on Ray actors, per-sequence tasks as Ray tasks.

    Connects to ``address`` ("auto": the running cluster, "ray://host:10001": Ray client) or,
    with ``address=None`` and no Ray running in this process, starts a new local instance with
    ``num_cpus`` CPUs (None: all). When this process already called ``ray.init`` that instance
    is used (and left running by ``close()``). Retries (a raising task or a dead worker) are
    driven from here, so a result is always reported per task; a dead actor is replaced (its
    setup runs again). Actors that the cluster cannot place (``num_workers`` above its free
    CPUs) wait for CPUs: keep ``num_workers`` at or below them."""

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 max_retries: int = 2, num_workers: int | None = None,
                 cpus_per_worker: float = 1.0, runtime_env: dict | None = None) -> None:
        try:
            import ray
        except ImportError as err:
            raise InputError("the 'ray' executor needs Ray: pip install 'gom-graph[ray]'") from err
        if max_retries < 0:
            raise InputError(f"max_retries must be >= 0, got {max_retries}")
        self._ray = ray
        self.max_retries = max_retries
        self.num_workers = num_workers
        self.cpus_per_worker = cpus_per_worker
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            init_kwargs: dict[str, Any] = {"address": address or "local", "include_dashboard": False,
                                           "runtime_env": runtime_env, "log_to_driver": True}
            if address is None:  # a new local instance, never someone else's cluster
                init_kwargs["num_cpus"] = num_cpus
            try:
                ray.init(**init_kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                where = f"the Ray cluster at {address!r}" if address else "a local Ray instance"
                raise InputError(f"cannot connect to {where}: {str(err).splitlines()[0]}") from None
        elif address is not None or num_cpus is not None:
            log.info("Ray is already initialised in this process; address/num_cpus are ignored")
        self._actor_cls = ray.remote(num_cpus=cpus_per_worker, max_restarts=0)(ObjectWorker)
        self._pools: dict[WorkerSpec, list[Any]] = {}

    @classmethod
    def from_config(cls, config: "ExecutorConfig") -> "RayExecutor":
        return cls(address=config.ray_address, num_cpus=config.num_cpus,
                   max_retries=config.max_retries, num_workers=config.num_workers)

    # ------------------------------------------------------------------ objects
    def workers_for(self, spec: WorkerSpec, n_tasks: int) -> list[Any]:
        """The actor pool of ``spec`` (created on first use; grown up to the worker count).

        One pool at a time: its actors hold the cluster's CPUs, so a new spec's pool first
        releases the pools of other specs."""
        for other in [s for s in self._pools if s is not spec]:
            self.release(other)
        pool = self._pools.setdefault(spec, [])
        wanted = min(max(n_tasks, 1), self._worker_count())
        while len(pool) < wanted:
            pool.append(self._actor_cls.remote(spec))
        return pool

    def map_objects(self, spec: WorkerSpec, tasks: Sequence[ObjectTask]) -> list[TaskResult]:
        _check_tasks(tasks)
        if not tasks:
            return []
        pool = self.workers_for(spec, len(tasks))
        jobs = deque(_Job(task.object_id, task) for task in tasks)
        free = deque(range(len(pool)))
        in_flight: dict[Any, tuple[int, _Job]] = {}
        results: dict[int, TaskResult] = {}
        while jobs or in_flight:
            while jobs and free:
                slot, job = free.popleft(), jobs.popleft()
                job.attempts += 1
                in_flight[pool[slot].run.remote(job.arg)] = (slot, job)
            [ref], _ = self._ray.wait(list(in_flight), num_returns=1)
            slot, job = in_flight.pop(ref)
            error, died = self._collect(ref, job, results)
            if died:
                log.warning("worker %d died (%s); starting a new one", slot, error)
                with contextlib.suppress(Exception):
                    self._ray.kill(pool[slot], no_restart=True)
                pool[slot] = self._actor_cls.remote(spec)
            if error is not None:
                self._retry_or_fail(job, error, jobs, results)
            free.append(slot)
        return [results[task.object_id] for task in tasks]

    def ping_workers(self, spec: WorkerSpec, n_calls: int) -> None:
        """``n_calls`` empty calls spread over the pool of ``spec`` (to measure overhead)."""
        pool = self.workers_for(spec, len(self._pools.get(spec, [])) or 1)
        self._ray.get([pool[i % len(pool)].ping.remote() for i in range(n_calls)])

    # ------------------------------------------------------------------ sequences
    def map_sequences(self, fn: Callable[[Any], Any], items: Sequence[Any],
                      threads: int | None = 1) -> list[TaskResult]:
        for spec in list(self._pools):  # idle actors would hold the CPUs the tasks need
            self.release(spec)
        remote = self._ray.remote(num_cpus=self.cpus_per_worker, max_retries=0)(run_sequence_task)
        jobs = deque(_Job(i, item) for i, item in enumerate(items))
        in_flight: dict[Any, _Job] = {}
        results: dict[int, TaskResult] = {}
        while jobs or in_flight:
            while jobs:  # Ray queues them by resources
                job = jobs.popleft()
                job.attempts += 1
                in_flight[remote.remote(fn, threads, job.arg)] = job
            [ref], _ = self._ray.wait(list(in_flight), num_returns=1)
            job = in_flight.pop(ref)
            error, _ = self._collect(ref, job, results)
            if error is not None:
                self._retry_or_fail(job, error, jobs, results)
        return [results[i] for i in range(len(items))]

    # ------------------------------------------------------------------ helpers
    def _collect(self, ref: Any, job: _Job, results: dict[int, TaskResult]) -> tuple[str | None, bool]:
        """Store the value of a finished call; else (error string, whether the worker died)."""
        exceptions = self._ray.exceptions
        try:
            results[job.key] = TaskResult(job.key, self._ray.get(ref), attempts=job.attempts)
            return None, False
        except exceptions.RayTaskError as err:
            cause = getattr(err, "cause", None)
            return describe_error(cause) if cause is not None else str(err).splitlines()[0], False
        except exceptions.RayError as err:  # actor died, worker crashed or OOM-killed, node lost
            return f"worker died: {describe_error(err).splitlines()[0]}", True

    def _retry_or_fail(self, job: _Job, error: str, jobs: deque, results: dict[int, TaskResult]) -> None:
        if job.attempts <= self.max_retries:
            log.info("task %s failed (attempt %d), retrying: %s", job.key, job.attempts, error)
            jobs.append(job)
        else:
            log.warning("task %s failed after %d attempts: %s", job.key, job.attempts, error)
            results[job.key] = TaskResult(job.key, error=error, attempts=job.attempts)

    def _worker_count(self) -> int:
        if self.num_workers is not None:
            return max(1, int(self.num_workers))
        cpus = self._ray.cluster_resources().get("CPU", 1.0)
        return max(1, int(cpus // self.cpus_per_worker))

    def release(self, spec: WorkerSpec) -> None:
        """Stop the actors of ``spec`` (a later call with it builds its state again)."""
        for actor in self._pools.pop(spec, []):
            with contextlib.suppress(Exception):
                self._ray.kill(actor, no_restart=True)

    def close(self) -> None:
        for spec in list(self._pools):
            self.release(spec)
        if self._owns_ray and self._ray.is_initialized():
            self._ray.shutdown()
        self._owns_ray = False


# ----------------------------------------------------------------------------- selection
@dataclass
class ExecutorConfig:
    """Which executor runs per-object and per-sequence work."""

    name: str = "local"
    """Executor name in ``EXECUTORS`` ("local", "ray")."""
    ray_address: str | None = None
    """ray: None starts a local instance; "auto" joins the running cluster;
    "ray://host:10001" connects through Ray client."""
    num_cpus: int | None = None
    """ray: CPUs of a local instance (None: all); ignored when joining a cluster."""
    num_workers: int | None = None
    """ray: actors per worker pool (None: one per cluster CPU)."""
    max_retries: int = 2
    """ray: retries of a task that raised or whose worker died."""
    local_max_retries: int = 0
    """local: retries of a task that raised (deterministic code fails again, hence 0)."""
    sequence_threads: int | None = 1
    """torch and Open3D threads of each per-sequence task (batch mapping), the same on both
    executors so that ``local`` and ``ray`` give the same maps (None: each process's own
    counts, which may differ in the last bits). The per-object refinement inside a sequence
    runs on one thread either way."""
    open3d_threads: int | None = 1
    """Open3D threads of a run's own work outside these tasks: the open3d RGB-D odometry, the
    step check's ICP, the pose initialisation's ICP where it runs in the run's process (the
    category fits of ``--prompt auto``). Open3D's parallel reductions round by the threads' schedule and its
    thread count ignores ``OMP_NUM_THREADS``, so on more threads two runs of one sequence
    differ in the last bits, which the alternation can grow into other maps (one 640x480
    scene: box IoU 0.671-0.693 over three runs). One thread makes a run bit-reproducible.
    None: Open3D's own count (every core)."""


EXECUTORS: dict[str, type[Executor]] = {"local": LocalExecutor, "ray": RayExecutor}
"""Executor name -> class (each has ``from_config``)."""


def get_executor(name: str, **kwargs: Any) -> Executor:
    """``EXECUTORS[name](**kwargs)``, e.g. ``get_executor("ray", address="auto")``."""
    if name not in EXECUTORS:
        raise InputError(f"unknown executor '{name}'; known: {', '.join(sorted(EXECUTORS))}")
    return EXECUTORS[name](**kwargs)


RAY_ADDRESS = re.compile(r"(auto|local|ray://[^\s/:]+(:\d+)?|[^\s/:]+:\d+)")
"""Accepted ``ray_address`` forms: auto, local, ray://host[:port] (Ray client), host:port."""


def check_executor_config(config: ExecutorConfig) -> None:
    """InputError for an unknown executor or a malformed Ray address (before any work)."""
    if config.name not in EXECUTORS:
        raise InputError(f"unknown executor '{config.name}'; known: {', '.join(sorted(EXECUTORS))}")
    address = config.ray_address
    if address is not None and not RAY_ADDRESS.fullmatch(address):
        raise InputError(f"bad Ray address {address!r}: expected auto, local, "
                         "ray://host:port or host:port")


def executor_from_config(config: ExecutorConfig) -> Executor:
    """The executor a config names, with the options that executor takes."""
    check_executor_config(config)
    return EXECUTORS[config.name].from_config(config)
