r"""Training losses: the average Hausdorff distance (eq. 8) and the initial-point term (eq. 10).

.. math::
    L_H(\hat X, X_d) = \frac{1}{|\hat X|} \sum_{x \in \hat X} \min_{x_d \in X_d} |x - x_d|
                     + \frac{1}{|X_d|} \sum_{x_d \in X_d} \min_{x \in \hat X} |x - x_d|

The two sets are unordered and may differ in size, so the loss ignores timing: a trajectory
traced faster or slower along the same path costs (almost) nothing.

References:
    Schutze, Esquivel, Lara and Coello. Using the averaged Hausdorff distance as a performance
    measure in evolutionary multiobjective optimization. IEEE TEVC 2012.
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, eq. (8) and eq. (10).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["average_hausdorff", "initial_point_loss", "mse_trajectory_loss", "trajectory_loss"]


def _check_mask(mask: Tensor | None, shape: tuple[int, int], name: str) -> Tensor | None:
    if mask is None:
        return None
    if not isinstance(mask, Tensor) or tuple(mask.shape) != shape or mask.dtype != torch.bool:
        got = (mask.dtype, tuple(mask.shape)) if isinstance(mask, Tensor) else type(mask).__name__
        raise ValueError(f"{name} must be a bool tensor with shape {shape}, got {got}")
    if not mask.any(-1).all():
        raise ValueError(f"{name} leaves a set empty: every row needs at least one True")
    return mask


def average_hausdorff(
    pred: Tensor,
    target: Tensor,
    pred_mask: Tensor | None = None,
    target_mask: Tensor | None = None,
) -> Tensor:
    r"""Average Hausdorff distance of eq. (8), batched, with Euclidean point distance.

    Arguments:
        pred: generated points :math:`\hat X`, shape ``(B, N, d)``.
        target: demonstrated points :math:`X_d`, shape ``(B, M, d)``.
        pred_mask: optional bool ``(B, N)``, ``True`` for points that belong to the set
            (for demos of different lengths padded to one ``N``).
        target_mask: optional bool ``(B, M)``, likewise.

    Returns:
        :math:`L_H` per batch element, shape ``(B,)``; differentiable in both arguments.

    Example:
        >>> import torch
        >>> from stablenode_policy import average_hausdorff
        >>> a = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])
        >>> float(average_hausdorff(a, a))  # eq. (8): zero between a set and itself
        0.0
    """
    for name, x in (("pred", pred), ("target", target)):
        if not isinstance(x, Tensor) or x.ndim != 3:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"{name} must have shape (B, N, d), got {shape}")
    if pred.shape[0] != target.shape[0] or pred.shape[2] != target.shape[2]:
        raise ValueError(
            f"pred {tuple(pred.shape)} and target {tuple(target.shape)} must share B and d"
        )
    B, N, _ = pred.shape
    M = target.shape[1]
    if N == 0 or M == 0:
        raise ValueError(f"both sets must be non-empty, got N={N}, M={M}")
    pm = _check_mask(pred_mask, (B, N), "pred_mask")
    tm = _check_mask(target_mask, (B, M), "target_mask")

    # (B, N, M). cdist's backward is defined (zero) where two points coincide.
    D = torch.cdist(pred, target.to(pred.dtype), compute_mode="donot_use_mm_for_euclid_dist")
    inf = torch.tensor(float("inf"), dtype=D.dtype, device=D.device)
    to_target = (D if tm is None else torch.where(tm[:, None, :], D, inf)).min(dim=2).values
    to_pred = (D if pm is None else torch.where(pm[:, :, None], D, inf)).min(dim=1).values
    return _masked_mean(to_target, pm) + _masked_mean(to_pred, tm)


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return x.mean(-1)
    x = torch.where(mask, x, torch.zeros_like(x))
    return x.sum(-1) / mask.sum(-1).to(x.dtype)


def initial_point_loss(z0: Tensor, z0_demo: Tensor) -> Tensor:
    r""":math:`|z(t_0) - z^d(t_0)|^2` per batch element; ``(B, d)`` and ``(B, d)`` -> ``(B,)``.

    Example:
        >>> import torch
        >>> from stablenode_policy import initial_point_loss
        >>> z0, z0_demo = torch.tensor([[1.0, 2.0], [0.0, 0.0]]), torch.zeros(2, 2)
        >>> initial_point_loss(z0, z0_demo)  # squared distance of each generated start
        tensor([5., 0.])
    """
    if z0.shape != z0_demo.shape or z0.ndim != 2:
        raise ValueError(
            f"z0 and z0_demo must both have shape (B, d), got {tuple(z0.shape)} and "
            f"{tuple(z0_demo.shape)}"
        )
    return ((z0 - z0_demo) ** 2).sum(-1)


def trajectory_loss(
    z: Tensor,
    z_demo: Tensor,
    k: float = 0.0,
    z0: Tensor | None = None,
    demo_mask: Tensor | None = None,
    k_end: float = 0.0,
) -> Tensor:
    r"""Eq. (10), averaged over the batch: :math:`L_H[z, z^d] + k |z(t_0) - z^d(t_0)|^2`.

    Arguments:
        z: generated trajectories, ``(B, T, d)``.
        z_demo: demonstrated trajectories, ``(B, M, d)``, first sample at :math:`t_0`.
        k: weight of the initial-point term (0 for LASA, where :math:`z(t_0)` is given).
        z0: the generated initial point, ``(B, d)``; defaults to ``z[:, 0]``.
        demo_mask: optional bool ``(B, M)`` for padded demos.
        k_end: weight of an end-point term :math:`k_e |z(t_N) - z^d(t_N)|^2` (not in the
            paper; 0 leaves eq. (10) as it is): the generated trajectory's last sample against
            the demo's last valid one.

    Returns:
        A scalar.

    Example:
        >>> import torch
        >>> from stablenode_policy import trajectory_loss
        >>> z = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])  # one path, 3 samples
        >>> float(trajectory_loss(z, z.flip(1)))  # the same points, traced backwards: no cost
        0.0
        >>> float(trajectory_loss(z, z.flip(1), k=1.0))  # the starts are 2 apart: k * 2**2
        4.0
    """
    loss = average_hausdorff(z, z_demo, target_mask=demo_mask)
    if k:
        loss = loss + k * initial_point_loss(z[:, 0] if z0 is None else z0, z_demo[:, 0])
    if k_end:
        if demo_mask is None:
            end = z_demo[:, -1]
        else:
            last = demo_mask.long().sum(1).clamp(min=1) - 1
            end = z_demo[torch.arange(z_demo.shape[0]), last]
        loss = loss + k_end * initial_point_loss(z[:, -1], end)
    return loss.mean()


def mse_trajectory_loss(z: Tensor, z_demo: Tensor, demo_mask: Tensor | None = None) -> Tensor:
    r"""Mean squared error between time-aligned trajectories, averaged over the batch.

    .. math::
        L_{MSE} = \frac{1}{B\,T} \sum_{b, i} |z_{b,i} - z^d_{b,i}|^2

    Unlike :func:`trajectory_loss` this compares sample ``i`` of the generated trajectory with
    sample ``i`` of the demo, so both must be sampled at the same times (the loss Deep Stable
    Dynamics trains with in the paper's LASA comparison).

    Arguments:
        z: generated trajectories, ``(B, T, d)``.
        z_demo: demonstrated trajectories at the same times, ``(B, T, d)``.
        demo_mask: optional bool ``(B, T)``; only ``True`` samples count.

    Returns:
        A scalar.

    Example:
        >>> import torch
        >>> from stablenode_policy import mse_trajectory_loss
        >>> z = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])  # one path, 3 samples
        >>> float(mse_trajectory_loss(z, z))
        0.0
        >>> round(float(mse_trajectory_loss(z, z.flip(1))), 4)  # backwards: (4 + 0 + 4) / 3
        2.6667
    """
    if not isinstance(z, Tensor) or not isinstance(z_demo, Tensor) or z.ndim != 3:
        raise ValueError("z and z_demo must be tensors with shape (B, T, d)")
    if z.shape != z_demo.shape:
        raise ValueError(
            f"mse_trajectory_loss compares time-aligned samples: z {tuple(z.shape)} and z_demo "
            f"{tuple(z_demo.shape)} must have the same shape"
        )
    sq = ((z - z_demo.to(z.dtype)) ** 2).sum(-1)  # (B, T)
    mask = _check_mask(demo_mask, tuple(sq.shape), "demo_mask")
    return _masked_mean(sq, mask).mean()
