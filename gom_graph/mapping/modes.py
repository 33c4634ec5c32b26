"""Mapping modes: GOM, its baselines and ablations, as data on one code path.

A mode is a small record: a *schedule* (which iterations take an observation step and which a
prior step), a *prior step* (how the diffusion prior moves the latent, or none), whether
observation steps may change the shape, which latent to start from and which shape the ICP
initialisation aligns. ``ObjectMapper`` runs every mode with the same loop; ``MODES`` maps the
names a benchmark selects to these records.

=========================  ======================================================================
name                       what it is
=========================  ======================================================================
joint                      GOM: an observation step every iteration, a NoisePredict prior step
                           every ``prior_every`` iterations.
no-prior                   observations only.
prior-icp                  a shape sampled from the prior for the prompt, aligned by ICP; then
                           pose-only observation steps (the shape never sees the observations).
optimize-then-diffuse      all observation steps, then all prior steps.
diffuse-then-optimize      all prior steps, then all observation steps.
direct-diffuse             the joint schedule with DirectDiffuse (move toward the one-step
                           denoised x0 estimate) instead of NoisePredict.
scratch                    vMAP-like: no learned shape space; the detail grids over an analytic
                           sphere, observations only, ``SCRATCH_ITERATION_SCALE`` x the iterations.
=========================  ======================================================================

The sequential modes take the same numbers of observation steps (``iterations``) and prior steps
(``iterations // prior_every``) as the joint mode, so only the ordering differs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from gom_graph.errors import InputError
from gom_graph.prior.base import Condition, ShapePrior


@dataclass(frozen=True)
class Step:
    """What one iteration does."""

    observe: bool
    """Take an observation (rendering) step."""
    prior: bool
    """Take a prior step after it."""


class Schedule(Protocol):
    def plan(self, iterations: int, prior_every: int) -> list[Step]:
        """The steps of a refinement with ``iterations`` observation iterations."""


class Interleaved:
    """Observation step every iteration, prior step every ``prior_every``-th."""

    def plan(self, iterations: int, prior_every: int) -> list[Step]:
        every = max(int(prior_every), 1)
        return [Step(True, (i + 1) % every == 0) for i in range(iterations)]


class ObservationsOnly:
    """Observation steps only."""

    def plan(self, iterations: int, prior_every: int) -> list[Step]:
        return [Step(True, False) for _ in range(iterations)]


@dataclass(frozen=True)
class Sequential:
    """All prior steps before (``prior_first``) or after all observation steps."""

    prior_first: bool

    def plan(self, iterations: int, prior_every: int) -> list[Step]:
        observe = [Step(True, False) for _ in range(iterations)]
        prior = [Step(False, True) for _ in range(iterations // max(int(prior_every), 1))]
        return prior + observe if self.prior_first else observe + prior


class PriorStep(Protocol):
    def delta(self, prior: ShapePrior, z: torch.Tensor, cond: Condition, k: int,
              t_range: tuple[int, int], generator: torch.Generator) -> torch.Tensor:
        """The direction ``Delta`` of the step ``z <- z - prior_lr * Delta``."""


class NoisePredict:
    """GOM's prior gradient: ``Delta = mean_k eps_hat(z_t, c, t) - eps``."""

    def delta(self, prior: ShapePrior, z: torch.Tensor, cond: Condition, k: int,
              t_range: tuple[int, int], generator: torch.Generator) -> torch.Tensor:
        return prior.noise_predict_gradient(z, cond, k=k, t_range=t_range, generator=generator)


class DirectDiffuse:
    """The ablation: ``Delta = z - x0_hat``, the one-step denoised estimate of ``z`` noised to a
    random step, averaged over ``k`` draws."""

    def delta(self, prior: ShapePrior, z: torch.Tensor, cond: Condition, k: int,
              t_range: tuple[int, int], generator: torch.Generator) -> torch.Tensor:
        lo, hi = t_range
        steps = torch.randint(lo, hi, (max(k, 1),), generator=generator)
        targets = [prior.direct_diffuse_target(z, cond, int(t), generator=generator) for t in steps]
        return z.detach() - torch.stack(targets).mean(0)


@dataclass(frozen=True)
class Mode:
    """One mapping method."""

    name: str
    schedule: Schedule
    prior_step: PriorStep | None
    """None: the mode takes no prior steps."""
    shape_from_observations: bool = True
    """Observation steps update the latent (else only the pose)."""
    latent_init: str | None = None
    """Overrides ``MapperConfig.init_latent`` (a key of ``initialisation.LATENT_INITS``)."""
    icp_template: str = "mean"
    """Shape the ICP initialisation aligns: "mean" (the prompt's mean shape) or "initial"
    (the mode's initial latent)."""
    base: str = "decoder"
    """Field under the detail grids: "decoder" (the shared decoder of the latent) or "sphere"
    (an analytic sphere, no learned shape space; the latent is not optimised)."""
    optimise_pose: bool = True
    """``map_object`` refines the pose (False: the initial box is kept, as vMAP keeps the
    object's initial bound; a field from scratch can move inside its box, so box and field
    would drift together)."""
    iteration_scale: float = 1.0
    """``map_object`` runs ``round(iteration_scale * MapperConfig.iterations)`` observation
    iterations (a field from scratch needs more steps than a latent to converge)."""


SCRATCH_ITERATION_SCALE = 2.0
"""The ``scratch`` mode runs this many times ``MapperConfig.iterations`` (400 at the default
200; docs/mapping.md has the loss curve it comes from)."""

MODES: dict[str, Mode] = {
    "joint": Mode("joint", Interleaved(), NoisePredict()),
    "no-prior": Mode("no-prior", ObservationsOnly(), None),
    "prior-icp": Mode("prior-icp", ObservationsOnly(), None, shape_from_observations=False,
                      latent_init="sample", icp_template="initial"),
    "optimize-then-diffuse": Mode("optimize-then-diffuse", Sequential(prior_first=False),
                                  NoisePredict()),
    "diffuse-then-optimize": Mode("diffuse-then-optimize", Sequential(prior_first=True),
                                  NoisePredict()),
    "direct-diffuse": Mode("direct-diffuse", Interleaved(), DirectDiffuse()),
    "scratch": Mode("scratch", ObservationsOnly(), None, base="sphere",
                    optimise_pose=False, iteration_scale=SCRATCH_ITERATION_SCALE),
}
"""Modes by name, for ``ObjectMapper.map_object(..., mode=name)``."""


def get_mode(name: str) -> Mode:
    try:
        return MODES[name]
    except KeyError:
        raise InputError(f"unknown mapping mode '{name}'; known: {', '.join(MODES)}") from None
