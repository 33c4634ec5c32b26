"""Pose hypotheses scored by the posterior (issue: a prior that informs pose and extents).

ICP scores a hypothesis by how well the observed points fit the category's *mean* shape. A
wrong yaw or a wrong hidden depth can fit that template about as well as the right one, and
the shape then has to bend around the wrong box. Here each of the best few hypotheses gets a
short refinement in the mapping mode (shape and pose, the mode's own prior steps), and is then
scored by what the refinement optimises:

    score = observation loss (fixed rays, no noise between hypotheses)
            + energy_weight * prior energy of the refined latent (modes with a prior only)

The prior energy is the denoising loss averaged over fixed steps and noise
(``ShapePrior.energy``), an ELBO proxy: the hypothesis whose refined shape the prior finds more
probable wins a tie of the observations. The best hypothesis continues from its refined state.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from gom_graph.errors import InputError
from gom_graph.mapping.initialisation import box_yaw
from gom_graph.mapping.modes import get_mode
from gom_graph.mapping.observations import ObservationBatch
from gom_graph.mapping.state import ObjectState
from gom_graph.prior.base import ShapePrior
from gom_graph.types import ObjectPose

log = logging.getLogger(__name__)


class RefiningMapper(Protocol):
    """What scoring needs of a mapper; ``object_mapper.ObjectMapper`` (which calls the scorer
    from ``initialise``) is one."""

    prior: ShapePrior

    def refine(self, state: ObjectState, observations: ObservationBatch, prompt: str,
               iterations: int | None = None, optimise_pose: bool = True,
               mode: str = "joint") -> tuple[ObjectState, list[float]]:
        """``state`` refined for ``iterations`` of ``mode``'s schedule, and the losses."""

    def observation_losses(self, state: ObjectState, batch: ObservationBatch,
                           points_world: torch.Tensor,
                           generator: torch.Generator) -> dict[str, torch.Tensor]:
        """Unweighted loss terms of one random batch of rays and points."""

    def total_loss(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weighted sum of ``terms``."""


@dataclass
class HypothesisConfig:
    """Posterior scoring of the ICP pose hypotheses."""

    n_candidates: int = 1
    """How many of the best ICP hypotheses get a short refinement (1: keep ICP's best)."""
    extent_factors: tuple[float, ...] = ()
    """Also try each candidate with its hidden (not seen in full) horizontal extent scaled by
    these factors, e.g. (0.7, 1.4): the views cannot tell how deep a one-sided object is."""
    iterations: int = 30
    """Refinement iterations per hypothesis (the mode's schedule)."""
    energy_weight: float = 1.0
    """Weight of the prior energy against the observation loss (modes with a prior only)."""
    score_batches: int = 4
    """Ray batches (of the mapper's ``rays_per_iteration``) the observation loss is averaged
    over; the same seeded batches score every hypothesis."""
    energy_t_range: tuple[int, int] = (200, 800)
    """Diffusion steps the energy averages over."""
    seed: int = 1234
    """Seed of the scoring rays and of the energy's noise."""

    def __post_init__(self) -> None:
        if self.n_candidates < 1 or self.iterations < 0 or self.score_batches < 1:
            raise InputError("hypotheses: n_candidates and score_batches must be >= 1 and "
                             "iterations >= 0")
        if any(not f > 0 for f in self.extent_factors):
            raise InputError(f"hypotheses.extent_factors must be positive, got "
                             f"{self.extent_factors}")


@dataclass
class ScoredHypothesis:
    """One refined hypothesis with its score terms."""

    pose: ObjectPose
    state: ObjectState
    observation: float
    energy: float
    score: float = field(init=False)

    def total(self, energy_weight: float) -> "ScoredHypothesis":
        self.score = self.observation + energy_weight * self.energy
        return self


def hidden_extent_variants(pose: ObjectPose, camera_centres: np.ndarray,
                           factors: tuple[float, ...]) -> list[ObjectPose]:
    """``pose`` with the horizontal box axis the cameras look most *along* (its depth is the
    least observed) scaled by each factor, the box growing or shrinking away from the
    cameras (its visible face stays where it is)."""
    if not factors:
        return []
    R, centre, half = pose.R_world_obj, pose.t_world_obj, pose.scale
    cams = (camera_centres - centre) @ R
    cos = np.abs(cams[:, :2]) / np.linalg.norm(cams, axis=1, keepdims=True).clip(1e-9)
    axis = int(np.argmax(cos.mean(0)))
    toward = float(np.sign(np.mean(cams[:, axis])) or 1.0)
    out = []
    for f in factors:
        new_half = half.copy()
        new_half[axis] = half[axis] * f
        shift = np.zeros(3)
        shift[axis] = -toward * (new_half[axis] - half[axis])  # keep the near face fixed
        out.append(ObjectPose(R, centre + R @ shift, new_half))
    return out


@torch.no_grad()
def observation_score(mapper: RefiningMapper, state: ObjectState, batch: ObservationBatch,
                      batches: int, seed: int) -> float:
    """The mapper's total observation loss averaged over ``batches`` ray batches drawn in turn
    from one generator seeded with ``seed``: every state scored with the same seed sees the
    same rays and points."""
    points = torch.as_tensor(batch.points_world, dtype=torch.float32)
    generator = torch.Generator().manual_seed(seed)
    values = [float(mapper.total_loss(mapper.observation_losses(state, batch, points, generator)))
              for _ in range(max(int(batches), 1))]
    return float(np.mean(values))


def score_hypotheses(mapper: RefiningMapper, batch: ObservationBatch, prompt: str, mode: str,
                     poses: list[ObjectPose], z0: torch.Tensor,
                     config: HypothesisConfig) -> list[ScoredHypothesis]:
    """Refine each pose briefly in ``mode`` from latent ``z0`` and score it; best first."""
    with_prior = get_mode(mode).prior_step is not None
    cond = mapper.prior.encode_prompt(prompt)
    scored = []
    for pose in poses:
        state, _ = mapper.refine(ObjectState.from_pose(pose, z0), batch, prompt,
                                 config.iterations, mode=mode)
        if not state.is_finite():
            continue
        obs = observation_score(mapper, state, batch, config.score_batches, config.seed)
        energy = float(mapper.prior.energy(state.z, cond, config.energy_t_range,
                                           seed=config.seed)) if with_prior else 0.0
        scored.append(ScoredHypothesis(pose, state, obs, energy).total(config.energy_weight))
    if not scored:
        raise InputError("every pose hypothesis diverged during its refinement")
    scored.sort(key=lambda h: h.score)
    for h in scored:
        log.debug("hypothesis yaw %.2f half %s: obs %.4f energy %.4f score %.4f",
                  box_yaw(h.pose),
                  np.round(h.pose.scale, 3), h.observation, h.energy, h.score)
    return scored


def candidate_poses(icp_poses: list[ObjectPose], camera_centres: np.ndarray,
                    config: HypothesisConfig) -> list[ObjectPose]:
    """The best ``n_candidates`` ICP poses, each with its hidden-extent variants."""
    out = []
    for pose in icp_poses[: config.n_candidates]:
        out.append(pose)
        out += hidden_extent_variants(pose, camera_centres, config.extent_factors)
    return out
