"""Choosing an object's category with the shape prior itself (``--prompt auto``).

For each candidate category the object is fitted briefly (ICP initialisation with the
category's mean shape, then ``iterations`` observation + prior steps of the joint mode) and
scored by the posterior: the final observation loss plus ``energy_weight`` times the prior's
energy of the fitted latent under the category (``ShapePrior.energy``, lower = more probable),
plus ``size_weight`` times the negative log-likelihood of the fitted box's *seen* extents under
the category's size distribution (``ShapePrior.size_distribution``; the extents the views leave
hidden were completed from the candidate's own typical size, so they would vote for it). Every
candidate is scored on the same ray batches and the same diffusion noise, so the scores differ
only by the fit. The lowest score wins.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from gom_graph.errors import GomGraphError, InputError
from gom_graph.mapping.hypotheses import observation_score
from gom_graph.mapping.initialisation import hidden_axes
from gom_graph.mapping.observations import ObjectObservation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CategoriseConfig:
    """Choosing a category with the prior: a short fit per candidate, scored by the posterior."""

    candidates: tuple[str, ...] = ()
    """Candidate categories; empty = every category the prior knows."""
    iterations: int = 30
    """Observation + prior iterations of each candidate's fit."""
    energy_weight: float = 1.0
    """Weight of the prior's energy against the final observation loss. With the size vote, 1
    names more of the geometric source's objects right than 3 (the earlier default) on the
    fresh mask sets and ties on the benchmark seeds and the dataset's masks
    (benchmarks/RESULTS.md, "Energy weight 1 adopted")."""
    size_weight: float = 0.1
    """Weight of the seen extents' size negative log-likelihood (``size_nll``; 0: the size does
    not vote). 0.1 scored best of 0-3 on the tuning objects (66.7 -> 76.2 %) and raised the
    untuned seed from 85 to 90 % (benchmarks/RESULTS.md)."""
    size_term: str = "two-sided"
    """How the seen extents vote (``SIZE_TERMS``): ``two-sided``, their log-normal density;
    ``lower-bound``, the chance that the category's objects are at least that large."""
    energy_t_range: tuple[int, int] = (200, 800)
    """Diffusion steps the energy is averaged over."""
    energy_steps: int = 8
    """Diffusion steps of the energy."""
    energy_noise: int = 2
    """Noise draws per step of the energy."""
    loss_batches: int = 4
    """Random ray batches the final observation loss is averaged over (same seed for all)."""
    max_views: int = 3
    """Views of the object used for the fits (evenly spread over those that see it)."""
    seed: int = 0
    """Seed of the energy's noise and the loss batches (shared by every candidate)."""

    def __post_init__(self) -> None:
        if self.size_term not in SIZE_TERMS:
            raise InputError(f"masks.categorise.size_term must be one of "
                             f"{', '.join(SIZE_TERMS)}, got '{self.size_term}'")
        if self.size_weight < 0 or self.energy_weight < 0:
            raise InputError("masks.categorise weights must be >= 0")


@dataclass(frozen=True)
class CandidateScore:
    """One candidate category's fit."""

    category: str
    observation_loss: float
    energy: float
    score: float
    """observation_loss + energy_weight * energy + size_weight * size_nll (inf when the fit
    failed)."""
    size_nll: float = 0.0
    """The size term (``SIZE_TERMS[size_term]``) of the fitted box under the category (0
    without a size distribution)."""
    half_extents: tuple[float, float, float] | None = None
    """The fitted box's metric half-extents (None when the fit failed)."""
    hidden: tuple[bool, bool, bool] | None = None
    """Which of its axes the views leave hidden (``initialisation.hidden_axes``)."""


def candidates_of(prior, config: CategoriseConfig) -> list[str]:
    """The configured candidates, else every category the prior knows."""
    candidates = list(config.candidates) or list(getattr(prior, "categories", []))
    if not candidates:
        raise InputError("prompt auto needs candidate categories: the prior lists none, set "
                         "masks.categorise.candidates")
    return candidates


def _seen_scores(sizes, half_extents: np.ndarray, hidden: list[bool]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(z, log std) of the log half-extents under the log-normal, on the seen axes (every
    axis when none is seen)."""
    seen = [i for i in range(3) if not hidden[i]] or [0, 1, 2]
    log_h = np.log(np.clip(np.asarray(half_extents, dtype=np.float64), 1e-6, None))[seen]
    mu, sd = np.asarray(sizes.mean_log)[seen], np.asarray(sizes.std_log)[seen]
    return (log_h - mu) / sd, np.log(sd)


def size_nll(sizes, half_extents: np.ndarray, hidden: list[bool]) -> float:
    """Mean over the seen box axes of the log-normal negative log-likelihood of the metric
    half-extents, normaliser included (``0.5 z^2 + log std``: categories differ in spread);
    0 when ``sizes`` is None."""
    if sizes is None:
        return 0.0
    z, log_sd = _seen_scores(sizes, half_extents, hidden)
    return float(np.mean(0.5 * z ** 2 + log_sd))


def size_lower_bound_nll(sizes, half_extents: np.ndarray, hidden: list[bool]) -> float:
    """Mean over the seen box axes of ``-log P(H >= h)`` under the log-normal: each seen
    extent as a lower bound of the true one (occlusion and one-sided views only shorten what is
    seen), so a box larger than the category's objects costs and a smaller one hardly does;
    0 when ``sizes`` is None."""
    from scipy.special import log_ndtr

    if sizes is None:
        return 0.0
    z, _ = _seen_scores(sizes, half_extents, hidden)
    return float(np.mean(-log_ndtr(-z)))


SIZE_TERMS = {"two-sided": size_nll, "lower-bound": size_lower_bound_nll}
"""The size terms by name (``CategoriseConfig.size_term``)."""


def score_candidate(mapper, batch, category: str, config: CategoriseConfig) -> CandidateScore:
    """The short fit of one candidate and its posterior score."""
    try:
        state = mapper.initialise(batch, category)
        state, _ = mapper.refine(state, batch, category, config.iterations, optimise_pose=True,
                                 mode="joint")
    except GomGraphError as err:
        log.debug("category %s: fit failed (%s)", category, err)
        return CandidateScore(category, float("inf"), float("inf"), float("inf"))
    loss = observation_score(mapper, state, batch, config.loss_batches, config.seed)
    energy = float(mapper.prior.energy(state.z, mapper.prior.encode_prompt(category),
                                       t_range=tuple(config.energy_t_range),
                                       n_steps=config.energy_steps, n_noise=config.energy_noise,
                                       seed=config.seed))
    sizes = getattr(mapper.prior, "size_distribution", lambda prompt: None)(category)
    size, extents, hidden = 0.0, None, None
    if sizes is not None:
        pose = state.pose()
        hidden = tuple(hidden_axes(pose, batch.camera_centres, mapper.config.icp))
        extents = tuple(float(v) for v in pose.scale)
        size = SIZE_TERMS[config.size_term](sizes, pose.scale, hidden)
    score = loss + config.energy_weight * energy + config.size_weight * size
    return CandidateScore(category, loss, energy, score if np.isfinite(score) else float("inf"),
                          size, extents, hidden)


def choose_category(mapper, observations: list[ObjectObservation], config: CategoriseConfig
                    ) -> tuple[str, list[CandidateScore]]:
    """The best candidate category of one object's observations, and every candidate's score."""
    batch = mapper.prepare(observations)
    scores = [score_candidate(mapper, batch, c, config) for c in candidates_of(mapper.prior, config)]
    best = min(scores, key=lambda s: s.score)
    log.info("prompt auto: %s (%s)", best.category,
             ", ".join(f"{s.category} {s.score:.3f}" for s in sorted(scores, key=lambda s: s.score)))
    return best.category, scores


def spread(items: list, n: int) -> list:
    """``n`` of ``items`` evenly spaced (all of them when there are fewer)."""
    if len(items) <= n:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, n).round().astype(int)]
