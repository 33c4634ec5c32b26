"""Step (a) of a back-end round on an executor: per-object latent refinement, poses fixed.

The back-end builds one ``refine_spec`` per mapping run (its workers keep the prior between
rounds), one ``ObjectTask`` per object and round (``refine_task``), and hands them to
``Executor.map_objects``; the graph solve stays on the driver. See docs/scale_out.md.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable

from gom_graph.errors import InputError
from gom_graph.executor import ObjectTask, WorkerSpec, object_seed
from gom_graph.prior.base import ShapePrior


@dataclass(frozen=True)
class RefineJob:
    """The arguments of ``ObjectMapper.refine`` for one object."""

    state: Any
    """ObjectState (z, t, rotvec, log_scale) at the start of the round."""
    observations: Any
    """Sequence of ObjectObservation or a prepared ObservationBatch (smaller to ship: only
    the object's pixels)."""
    prompt: str
    """Text prompt / category label of the object."""
    iterations: int
    """Refinement iterations of this round."""
    optimise_pose: bool = False
    """Poses stay fixed between graph solves."""
    mode: str = "joint"
    """Mapper mode (``gom_graph.mapping.modes``)."""
    start_iteration: int = 0
    """Iteration offset (logging, the mapper's own seed offset)."""


@dataclass
class MapperWorker:
    """What one worker keeps: the prior (built once) and the mapper settings."""

    prior: Any
    config: Any


def build_mapper_worker(prior: Any, mapper_config: Any = None, prior_kwargs: dict | None = None) -> MapperWorker:
    """Worker setup: ``prior`` is a registry name (``PRIORS.create(name, **prior_kwargs)``), a
    factory callable (``prior(**prior_kwargs)``) or a prior object (used as is)."""
    from gom_graph.mapping.object_mapper import MapperConfig

    kwargs = dict(prior_kwargs or {})
    if isinstance(prior, str):
        from gom_graph.registry import PRIORS

        _import_prior_plugins()
        prior = PRIORS.create(prior, **kwargs)
    elif not isinstance(prior, ShapePrior):
        if not callable(prior):
            raise InputError(f"prior must be a registry name, a factory or a ShapePrior, got {prior!r}")
        prior = prior(**kwargs)
    return MapperWorker(prior, MapperConfig() if mapper_config is None else mapper_config)


def _import_prior_plugins() -> None:
    """Fill ``PRIORS`` in a fresh worker process (the modules register themselves)."""
    import gom_graph.prior.bundled  # noqa: F401

    try:
        import gom_graph.prior.shap_e  # noqa: F401
    except ImportError:
        pass


def refine_object(worker: MapperWorker, task: ObjectTask) -> tuple[Any, list[float]]:
    """One object's refinement; the task's seed drives every random draw of the mapper."""
    from gom_graph.mapping.object_mapper import ObjectMapper

    job: RefineJob = task.payload
    mapper = ObjectMapper(worker.prior, replace(worker.config, seed=task.seed))
    return mapper.refine(job.state, job.observations, job.prompt, job.iterations,
                         optimise_pose=job.optimise_pose, mode=job.mode,
                         object_id=task.object_id, start_iteration=job.start_iteration)


def refine_spec(prior: Any, mapper_config: Any = None, prior_kwargs: dict | None = None,
                threads: int | None = 1,
                fn: Callable[[Any, ObjectTask], Any] = refine_object) -> WorkerSpec:
    """The ``WorkerSpec`` of step (a); build it once per mapping run and reuse it every round.

    With ``ray`` a prior object is pickled once per worker; a registry name or factory is
    built on the worker instead (nothing large leaves the driver)."""
    return WorkerSpec(fn=fn, setup=build_mapper_worker, setup_args=(prior, mapper_config, prior_kwargs),
                      threads=threads)


def refine_task(object_id: int, job: RefineJob, base_seed: int, round_index: int) -> ObjectTask:
    """The task of one object in one round, seeded by (base seed, object, round)."""
    return ObjectTask(object_id, job, object_seed(base_seed, object_id, round_index))
