"""The back-end's one entry point for object shapes: initialise new objects and refine their
latents with the poses fixed (step (a) of a round), with the run's prompts and mode, in this
process or as the tasks of an executor (local or Ray).

The batch solver (``graph.batch``) and the object layer of the incremental mapper
(``graph.object_layer``) both call ``Refinement``; nothing else passes prompts or modes to a
mapper. See docs/factor_graph.md and docs/scale_out.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

from gom_graph.errors import InputError
from gom_graph.graph.objects import LatentRefiner, ObjectRecord
from gom_graph.viz.sink import NullSink, Sink

log = logging.getLogger(__name__)


@dataclass
class Refinement:
    """Initialisation and latent refinement of the back-end's objects.

    ``initialise`` always runs here, with ``mapper``. ``refine`` runs with ``mapper`` in this
    process when there is no ``executor``, else as one executor task per object: the same
    per-object seeds (base seed, object id, round) whichever executor runs them, so local and
    Ray give identical results. On an executor a failed object keeps its previous state (and
    is logged); in this process its error propagates."""

    mapper: LatentRefiner
    """Initialises new objects; without an executor it also refines them."""
    prompts: Mapping[str, str] = field(default_factory=dict)
    """Category label -> text prompt (a label without an entry is its own prompt)."""
    mode: str | None = None
    """Mapper mode (``gom_graph.mapping.modes``). When set, the mapper gets it with the
    object id and iteration offset (``ObjectMapper``'s keywords); None calls a plain
    ``LatentRefiner`` (the test fakes) without them."""
    executor: Any = None
    """A ``gom_graph.executor.Executor`` that refines the objects, or None (this process)."""
    spec: Any = None
    """The executor's ``WorkerSpec`` (``mapping.distributed.refine_spec``), built once per
    run; required with an executor."""
    base_seed: int = 0
    """Base of the executor tasks' seeds (``executor.object_seed``)."""
    mapper_config: Any = None
    """The mapper's settings (``MapperConfig``: detail grid sizes, mesh resolution); None: the
    mapper's own ``config`` when it has one, else the defaults."""
    sink: Sink = field(default_factory=NullSink)
    """Where the executor tasks' loss histories are logged (workers have no sink)."""

    def __post_init__(self) -> None:
        if self.mapper_config is None:
            self.mapper_config = getattr(self.mapper, "config", None)
        if self.executor is not None and self.spec is None:
            raise InputError("Refinement on an executor needs its WorkerSpec (refine_spec)")

    def prompt_of(self, label: str) -> str:
        """The text prompt of a category label."""
        return self.prompts.get(label, label)

    def mesh_resolution(self, override: int | None = None) -> int:
        """The result meshes' marching-cubes resolution: ``override``
        (``BackendConfig.mesh_resolution``) unless None, else the mapper's."""
        resolution = override
        if resolution is None:
            resolution = getattr(self.mapper_config, "mesh_resolution", None)
        if resolution is None:
            from gom_graph.mapping.object_mapper import MapperConfig

            resolution = MapperConfig().mesh_resolution
        return int(resolution)

    def initialise(self, observations: list, label: str) -> Any:
        """The starting state of a new object from its observations."""
        if self.mode is None:
            return self.mapper.initialise(observations, self.prompt_of(label))
        return self.mapper.initialise(observations, self.prompt_of(label), mode=self.mode)

    def refine(self, records: Sequence[ObjectRecord], observations: Sequence[list],
               iterations: int, round_index: int) -> None:
        """Refine every record's latent (pose fixed) from its observations (``observations[i]``
        belongs to ``records[i]``): updates ``record.state``, extends ``record.losses``.
        ``round_index`` numbers the calls of a run (seeds and iteration offsets)."""
        if iterations <= 0 or not records:
            return
        if len(observations) != len(records):
            raise InputError(f"{len(records)} objects but {len(observations)} observation lists")
        if self.executor is None:
            self._refine_here(records, observations, iterations, round_index)
        else:
            self._refine_on_executor(records, observations, iterations, round_index)

    def _refine_here(self, records: Sequence[ObjectRecord], observations: Sequence[list],
                     iterations: int, round_index: int) -> None:
        for record, obs in zip(records, observations):
            prompt = self.prompt_of(record.label)
            if self.mode is None:
                state, losses = self.mapper.refine(record.state, obs, prompt, iterations,
                                                   optimise_pose=False)
            else:
                state, losses = self.mapper.refine(
                    record.state, obs, prompt, iterations, optimise_pose=False, mode=self.mode,
                    object_id=record.object_id, start_iteration=round_index * iterations)
            record.state = state
            record.losses.extend(float(x) for x in losses)

    def _refine_on_executor(self, records: Sequence[ObjectRecord], observations: Sequence[list],
                            iterations: int, round_index: int) -> None:
        from gom_graph.mapping.distributed import RefineJob, refine_task

        mode = "joint" if self.mode is None else self.mode
        tasks = [refine_task(r.object_id, RefineJob(r.state, obs, self.prompt_of(r.label),
                                                    iterations, mode=mode,
                                                    start_iteration=round_index * iterations),
                             self.base_seed, round_index)
                 for r, obs in zip(records, observations)]
        for record, result in zip(records, self.executor.map_objects(self.spec, tasks)):
            if not result.ok:
                log.warning("object %d: refinement failed, keeping its previous shape: %s",
                            record.object_id, result.error)
                continue
            record.state, losses = result.value
            for i, loss in enumerate(losses):
                self.sink.log_scalar(f"objects/{record.object_id}/loss", float(loss),
                                     round_index * iterations + i)
            record.losses.extend(float(x) for x in losses)
