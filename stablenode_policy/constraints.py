r"""Phase-space constraints: a candidate Lyapunov function whose sublevel set is a given region.

The paper's remark after Theorem 1: if :math:`V_\theta` is maximal on the boundary of a closed,
bounded set :math:`X`, then :math:`X` is forward invariant, since :math:`V_\theta` decreases
along solutions (its Fig. 3b: one target, an outer circle and an inner circle). This module
builds such a :math:`V` from any unconstrained candidate :math:`V_0` and a region made of an
outer ball with ball obstacles removed.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Fig. 3b and the proof of Theorem 1 (Appendix A).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .checks import check_number
from .lyapunov import Lyapunov

__all__ = ["RegionLyapunov"]

Point = Tensor | Sequence[float]


def _point(name: str, value: object, dim: int) -> Tensor:
    try:
        x = torch.as_tensor(value, dtype=torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name} must be a point with shape ({dim},), got {value!r}") from e
    if x.shape != (dim,) or not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be a finite point with shape ({dim},), got {value!r}")
    return x.detach().clone()


def _radius(name: str, value: object) -> float:
    """A positive finite length; a value that is no real number at all is a ``TypeError``."""
    return check_number(name, value, 0, strict=True, finite=True, type_error=True)


class RegionLyapunov(Lyapunov):
    r"""A candidate Lyapunov function equal to ``level`` exactly on the boundary of a region.

    The allowed region is an outer ball with ball obstacles removed,

    .. math::
        \Omega = \{x : |x - o| < R,\ |x - c_j| > r_j \ \forall j\}.

    Its clearance :math:`H` is a product of one smooth factor per wall, each positive on the
    allowed side of its wall, zero on it and at most 1:

    .. math::
        H(x) = \Big(1 - \frac{|x-o|^2}{R^2}\Big)
               \prod_j \frac{|x-c_j|^2 - r_j^2}{|x-c_j|^2 + r_j^2},

    so :math:`\Omega = \{H > 0\}` and :math:`\partial\Omega = \{H = 0\}` (the obstacles must
    be pairwise disjoint and inside the outer ball; the constructor checks it). With the base
    candidate :math:`V_0`, the boundary value :math:`c` (``level``), the layer width
    :math:`\kappa` (``width``) and :math:`u = H / (\kappa V_0)`,

    .. math::
        V(x) = \begin{cases}
            c\,\dfrac{\kappa V_0(x)}{H(x) + \kappa V_0(x)} = \dfrac{c}{1 + u}
                & H(x) > 0 \ \ (x \in \Omega) \\[1ex]
            c\,(1 - u + u^2) & H(x) \le 0
        \end{cases}

    The second branch is the second-order Taylor expansion of the first in :math:`H` at
    :math:`H = 0`, so the two join with matching value and first and second derivatives:
    ``V`` is as smooth as :math:`V_0` up to :math:`C^2`, and finite everywhere (a barrier
    such as :math:`V_0 / H` is infinite on and beyond the wall, and an adaptive solver that
    tries a step across it stalls). Properties, with :math:`V_0 \ge 0` zero only at its
    attractors, which must lie in :math:`\Omega`:

    - ``V >= 0``, and ``V = 0`` exactly where :math:`V_0 = 0`: at the attractors, nowhere else.
    - ``V < c`` on :math:`\Omega`, ``V = c`` on :math:`\partial\Omega` and ``V > c`` outside
      (:math:`1 - u + u^2 > 1` for :math:`u < 0`). Hence :math:`\Omega = \{V < c\}` exactly:
      ``V`` is maximal on the boundary, and constant there.

    What is guaranteed (forward invariance). Along an exact solution of
    :math:`\dot x = \hat f(x)` (eq. 4, for any nominal field :math:`f_\theta`),
    :math:`\dot V \le 0` wherever :math:`V > 1/(s\alpha)`, in each of the three branches of
    eq. (4) (the proof of Theorem 1), so :math:`V(x(t)) \le \max(V(x_0), 1/(s\alpha))` for all
    :math:`t \ge 0`. If :math:`1/(s\alpha) < c`, a solution from any :math:`x_0 \in \Omega`
    has :math:`V(x(t)) < c` for all :math:`t`, so it never reaches :math:`\partial\Omega`,
    where :math:`V = c`: it never leaves the outer ball and never enters an obstacle. Since
    ``V`` is constant on the whole boundary, this holds for every start in :math:`\Omega`,
    not only for starts below some boundary minimum. :meth:`guarantees_invariance` checks
    :math:`1/(s\alpha) < c`.

    What is not guaranteed:

    - A numerical solution only approximates the exact one: a start within the solver's
      tolerance of the wall (``V(x0)`` within that tolerance of ``c``) may cross it.
    - Convergence to the attractor. Theorem 1 gives convergence to
      :math:`\{V \le 1/(s\alpha)\} \cup X_c`, and a ``V`` that is maximal on the boundary of a
      region with holes must have critical points besides the attractor (at least one per
      obstacle, typically a saddle behind it as seen from the attractor). Each is an
      equilibrium of :math:`\hat f` (there ``L = alpha V > 0`` and ``u = -f``); starts on its
      stable manifold end there, and a field trained on demos that pass behind an obstacle
      can stall at it.
    - Nothing is claimed for starts outside :math:`\Omega` (they need not enter it), nor for
      any start if :math:`1/(s\alpha) \ge c` (``V`` may then rise to ``c`` and cross).

    Shape: where :math:`H \gg \kappa V_0`, ``V`` is about :math:`c\kappa V_0 / H`; it
    rises to ``c`` within :math:`H \lesssim \kappa V_0` of a wall, where
    :math:`|\nabla V| \approx c |\nabla H| / (\kappa V_0)`. Eq. (4) divides by
    :math:`|\nabla V|^2`, so :math:`\hat f` stays bounded there: it removes the outward
    component of :math:`f_\theta` and slides along the level sets of ``V``. A larger
    :math:`\kappa` gives a wider, gentler layer (an easier ODE, and second derivatives that
    stay far from float32 overflow in training).

    Arguments:
        base: the unconstrained candidate :math:`V_0` (e.g. a
            :class:`~stablenode_policy.lyapunov.ConvexLyapunov`); its attractors are this
            function's attractors and must lie in the region.
        outer_center: the outer ball's centre :math:`o`, shape ``(d,)``.
        outer_radius: :math:`R > 0`.
        obstacles: ``(c_j, r_j)`` pairs: centre ``(d,)`` and radius ``> 0`` of each obstacle.
        level: :math:`c > 0`, the value of ``V`` on the boundary.
        width: :math:`\kappa > 0`, the wall layer's width in :math:`H` per unit of :math:`V_0`.

    Example:
        >>> import torch
        >>> from stablenode_policy import ConvexLyapunov, RegionLyapunov
        >>> V = RegionLyapunov(ConvexLyapunov(2), outer_center=[0.0, 0.0], outer_radius=2.0,
        ...                    obstacles=[([1.0, 0.0], 0.3)], level=10.0)  # a disc with a hole
        >>> x = torch.tensor([[0.0, 1.0], [1.0, 0.0]])  # in the region; in the hole
        >>> V.contains(x), V(x) < V.level  # the region is exactly {V < level}
        (tensor([ True, False]), tensor([ True, False]))
        >>> V.guarantees_invariance(1 / (10.0 * 1.0))  # 1/(s alpha) < level: no exit
        True
    """

    def __init__(
        self,
        base: Lyapunov,
        outer_center: Point,
        outer_radius: float,
        obstacles: Sequence[tuple[Point, float]] = (),
        level: float = 1e3,
        width: float = 1.0,
    ) -> None:
        super().__init__()
        if not isinstance(base, Lyapunov):
            raise TypeError(f"base must be a stablenode_policy Lyapunov, got {base!r}")
        self.base, self.dim = base, base.dim
        self.register_buffer("outer_center", _point("outer_center", outer_center, self.dim))
        self.outer_radius = _radius("outer_radius", outer_radius)
        self._level = _radius("level", level)
        self.width = _radius("width", width)
        centers, radii = [], []
        for j, item in enumerate(obstacles):
            if not (isinstance(item, (tuple, list)) and len(item) == 2):
                raise ValueError(f"obstacles[{j}] must be a (center, radius) pair, got {item!r}")
            centers.append(_point(f"obstacles[{j}] center", item[0], self.dim))
            radii.append(_radius(f"obstacles[{j}] radius", item[1]))
        dtype = self.outer_center.dtype
        c = torch.stack(centers).to(dtype) if centers else torch.zeros(0, self.dim, dtype=dtype)
        self.register_buffer("obstacle_centers", c.clone())
        self.register_buffer("obstacle_radii", torch.tensor(radii, dtype=dtype))
        self._check_geometry()
        self._check_inside(base.attractors)

    def _check_geometry(self) -> None:
        o, R = self.outer_center, self.outer_radius
        c, r = self.obstacle_centers, self.obstacle_radii
        for j in range(len(r)):
            if float(torch.linalg.vector_norm(c[j] - o)) + float(r[j]) >= R:
                raise ValueError(
                    f"obstacle {j} (center {c[j].tolist()}, radius {float(r[j]):g}) must lie "
                    f"inside the outer ball (center {o.tolist()}, radius {R:g})"
                )
            for i in range(j):
                if float(torch.linalg.vector_norm(c[j] - c[i])) <= float(r[i] + r[j]):
                    raise ValueError(f"obstacles {i} and {j} overlap; they must be disjoint")

    def _check_inside(self, points: Tensor) -> None:
        points = points.detach()
        inside = self.contains(points)
        if not bool(inside.all()):
            raise ValueError(
                f"the attractors must lie inside the region; got {points.tolist()} "
                f"(inside: {inside.tolist()})"
            )

    @property
    def attractors(self) -> Tensor:
        return self.base.attractors

    @attractors.setter
    def attractors(self, value: Tensor) -> None:
        self.base.attractors = value
        self._check_inside(self.base.attractors)
        self._forget()

    @property
    def level(self) -> float:
        """The value of ``V`` on the region's boundary."""
        return self._level

    def guarantees_invariance(self, level_of_E: float) -> bool:
        r"""Whether Theorem 1's level :math:`1/(s\alpha)`
        (:func:`~stablenode_policy.theorem1.level_of_E`) is below :attr:`level`: then every
        exact solution of eq. (4) with that ``alpha`` and ``s`` that starts in the region stays
        in it."""
        return level_of_E < self.level

    def clearance(self, x: Tensor) -> Tensor:
        r""":math:`H(x)` with shape ``(B,)`` for ``x`` ``(B, d)``: in ``(0, 1]`` inside the
        region, 0 on its boundary, negative outside."""
        o = self.outer_center.to(x)
        H = 1.0 - ((x - o) ** 2).sum(-1) / self.outer_radius**2
        for c, r in zip(self.obstacle_centers.to(x), self.obstacle_radii.to(x), strict=True):
            e2 = ((x - c) ** 2).sum(-1)
            H = H * (e2 - r**2) / (e2 + r**2)
        return H

    def contains(self, x: Tensor) -> Tensor:
        """``True`` where ``x`` ``(B, d)`` lies strictly inside the region, shape ``(B,)``."""
        return self.clearance(x) > 0

    def forward(self, x: Tensor) -> Tensor:
        r"""Evaluate :math:`V(x)`; ``x`` with shape ``(B, d)``, returns shape ``(B,)``."""
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[1] != self.dim:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"RegionLyapunov expects x with shape (B, {self.dim}), got {shape}")
        V0, H, c, k = self.base(x), self.clearance(x), self._level, self.width
        inside = H > 0
        # Each branch gets safe inputs where it is not used, so neither puts inf or NaN into
        # the backward pass through torch.where. Inside, the form k V0 / (H + k V0) stays
        # exact at the attractor (V0 = 0, u infinite).
        H_in = torch.where(inside, H, torch.ones_like(H))
        V_in = c * k * V0 / (H_in + k * V0)
        V0_out = torch.where(inside, torch.ones_like(V0), V0).clamp_min(torch.finfo(x.dtype).tiny)
        u = torch.where(inside, torch.zeros_like(H), H) / (k * V0_out)
        V_out = c * (1.0 - u + u * u)
        return torch.where(inside, V_in, V_out)

    def extra_repr(self) -> str:
        return (
            f"outer_center={self.outer_center.tolist()}, outer_radius={self.outer_radius:g}, "
            f"obstacles={len(self.obstacle_radii)}, level={self._level:g}, width={self.width:g}"
        )
