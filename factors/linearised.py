"""Forward-mode derivatives of a field through its closed-form point Jacobian.

The factors' Jacobians are forward-mode AD (``torch.func.jvp``) through the field at the
canonical points of their rays and depth points. A rendering factor pushes six ray tangents
through every layer of the decoder, each at float64. A field whose value depends on the rays
only through the points it is read at needs three: ``d field / d p``. ``point_linearised(field)``
wraps a field that has ``point_jacobian(latent, points) -> (sdf, rgb, d sdf / d p, d rgb / d p)``
(``ShapeDecoder``, ``DetailField``) in a ``torch.autograd.Function`` whose forward-mode rule is
the product of that Jacobian with the points' tangent, so forward-mode AD no longer enters the
network. The values are the field's own; the derivatives equal forward-mode AD's to rounding
(``tests/test_factors.py``).

Only forward mode w.r.t. the points is defined: the latent is held fixed in the factors (a
tangent on it is ignored), and reverse mode through the wrapper raises.
"""

from __future__ import annotations

from typing import Any, Callable

import torch

from gom_graph.errors import InputError


class _PointLinearisedField(torch.autograd.Function):
    """(latent, points) -> (sdf, rgb, d sdf / d p, d rgb / d p), forward mode in closed form."""

    generate_vmap_rule = True

    @staticmethod
    def forward(latent: torch.Tensor, points: torch.Tensor, point_jacobian: Callable
                ) -> tuple[torch.Tensor, ...]:
        return tuple(point_jacobian(latent, points))

    @staticmethod
    def setup_context(ctx: Any, inputs: tuple, output: tuple) -> None:
        ctx.mark_non_differentiable(output[2], output[3])
        ctx.save_for_forward(output[2], output[3])

    @staticmethod
    def jvp(ctx: Any, latent_t: torch.Tensor | None, points_t: torch.Tensor | None,
            _: None) -> tuple[torch.Tensor, ...]:
        # latent_t is ignored: the factors hold the latent fixed (torch.func passes zeros)
        sdf_p, rgb_p = ctx.saved_tensors
        if points_t is None:
            return torch.zeros_like(sdf_p[..., 0]), torch.zeros_like(rgb_p[..., 0]), None, None
        sdf_t = (sdf_p * points_t).sum(-1)
        rgb_t = (rgb_p * points_t[..., None, :]).sum(-1)
        return sdf_t, rgb_t, None, None

    @staticmethod
    def backward(ctx: Any, *grads: torch.Tensor) -> tuple:
        raise NotImplementedError("point_linearised fields define forward mode only")


class PointLinearisedField:
    """A ``FieldModel`` with the values of ``field`` whose forward-mode derivative w.r.t. the
    points is the field's closed-form point Jacobian (see the module docstring)."""

    def __init__(self, field: Any) -> None:
        if not supports_point_jacobian(field):
            raise InputError(f"{type(field).__name__} has no point_jacobian")
        self.field = field

    def __call__(self, latent: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sdf, rgb, _, _ = _PointLinearisedField.apply(latent, points, self.field.point_jacobian)
        return sdf, rgb


def supports_point_jacobian(field: Any) -> bool:
    """Whether ``field`` has a ``point_jacobian`` that can run (a ``DetailField`` needs one in
    its decoder too)."""
    if not hasattr(field, "point_jacobian"):
        return False
    check = getattr(field, "supports_point_jacobian", None)
    return check() if check is not None else True


def point_linearised(field: Any) -> Any:
    """``PointLinearisedField(field)`` where the field supports it, else ``field`` itself
    (analytic test fields: forward-mode AD through them as before)."""
    return PointLinearisedField(field) if supports_point_jacobian(field) else field
