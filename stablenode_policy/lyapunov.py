r"""Candidate Lyapunov functions :math:`V_\theta` for StableNODE (Definition 2, Theorem 1).

Every class here maps a batch of latent states ``x`` with shape ``(B, d)`` to ``V(x)`` with shape
``(B,)``, is exactly zero at each of its attractors, positive elsewhere and continuously
differentiable, and exposes the attractors as a ``(K, d)`` tensor through ``attractors``.

The attractors can be reassigned (``lyap.attractors = x_star``) with a tensor that carries a
graph: :class:`~stablenode_policy.model.StableNODE` does so before every solve with
:math:`x^*_i = \psi_\theta^{-1}(z^*_i)`, so the loss also trains the output map through them.

Why one module: the three candidates are one family built on one base class (its attractor
handling, the ICNN anchoring), tested as one by the conformance suite; apart, each would
import the others' pieces.

References:
    Amos, Xu and Kolter. Input Convex Neural Networks. ICML 2017.
    Kolter and Manek. Learning Stable Deep Dynamics Models. NeurIPS 2019.
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs (sections "Stable Neural ODEs" and "Results on the LASA dataset").
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_int, check_number
from .nets import ICNN

T = TypeVar("T")

__all__ = ["Lyapunov", "ConvexLyapunov", "SigmoidBlendLyapunov", "ProductLyapunov"]


def _check_input(x: Tensor, dim: int, who: str) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{who} expects a torch.Tensor x, got {type(x).__name__}")
    if x.ndim != 2 or x.shape[1] != dim:
        raise ValueError(f"{who} expects x with shape (B, {dim}), got {tuple(x.shape)}")


class Lyapunov(nn.Module):
    """Base class: a candidate Lyapunov function with a ``(K, d)`` tensor of ``attractors``.

    Terms that depend only on the parameters and the attractors (``g(c)``, ``grad g(c)``, the
    product's scales) are recomputed at every call, unless inside :meth:`cached`, which an ODE
    solve uses: within one solve the parameters do not change.

    Example:
        A subclass gives ``dim``, ``attractors`` and ``forward``; the base class's
        :meth:`value_and_grad` takes the gradient by autograd.

        >>> import torch
        >>> from stablenode_policy import Lyapunov
        >>> class Quadratic(Lyapunov):  # V(x) = |x|^2: zero at its one attractor, the origin
        ...     dim = 2
        ...     attractors = property(lambda self: torch.zeros(1, 2))
        ...     def forward(self, x):
        ...         return (x**2).sum(-1)
        >>> Quadratic().value_and_grad(torch.tensor([[1.0, 2.0]]))  # V and grad V = 2x
        (tensor([5.]), tensor([[2., 4.]]))
    """

    dim: int
    _cache: dict | None = None

    def __getstate__(self) -> dict:
        # Transient state (a memo, an attractor tensor that carries a graph) is not copied or
        # pickled: deepcopy of a non-leaf tensor is an error, and the next solve rebuilds both.
        state = dict(super().__getstate__())
        state["_cache"] = None
        state.pop("_live_center", None)
        return state

    @contextlib.contextmanager
    def cached(self, memo: list[dict] | None = None) -> Iterator[list[dict]]:
        """Memoize the parameter-only terms of this function and its parts until exit.

        Yields the memo, one dict per part; passing it back as ``memo`` resumes it (valid only
        while the parameters and attractors are unchanged: the caller's responsibility)."""
        parts = [m for m in self.modules() if isinstance(m, Lyapunov)]
        memo = [{} for _ in parts] if memo is None else memo
        if len(memo) != len(parts):
            raise ValueError(f"memo has {len(memo)} parts, this function {len(parts)}")
        for m, cache in zip(parts, memo, strict=True):
            m._cache = cache
        try:
            yield memo
        finally:
            for m in parts:
                m._cache = None

    def _forget(self) -> None:
        """Drop this function's memo (its attractors changed); its parts drop their own."""
        if self._cache is not None:
            self._cache.clear()

    def _memo(self, name: str, like: Tensor, compute: Callable[[], T]) -> T:
        # Keyed by grad mode too: a term computed without a graph must not serve a solve that
        # backpropagates through it.
        if self._cache is None:
            return compute()
        key = (name, like.dtype, like.device, torch.is_grad_enabled())
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    @property
    def attractors(self) -> Tensor:
        raise NotImplementedError

    @attractors.setter
    def attractors(self, value: Tensor) -> None:
        raise NotImplementedError

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r""":math:`V(x)` ``(B,)`` and :math:`\nabla V(x)` ``(B, d)``, without a graph to the
        weights (for solves that do not train). By autograd here; the ICNN-based classes
        override it with a hand-written gradient."""
        with torch.enable_grad():
            x_ = x.detach().requires_grad_(True)
            V = self(x_)
            (grad,) = torch.autograd.grad(V.sum(), x_)
        return V.detach(), grad

    def _check_attractors(self, value: Tensor, k: int) -> Tensor:
        if not isinstance(value, Tensor):
            value = torch.as_tensor(value, dtype=torch.get_default_dtype())
        if value.ndim == 1:
            value = value.unsqueeze(0)
        if value.shape != (k, self.dim):
            raise ValueError(
                f"{type(self).__name__} expects attractors with shape ({k}, {self.dim}), "
                f"got {tuple(value.shape)}"
            )
        if not torch.isfinite(value).all():
            raise ValueError(f"{type(self).__name__} attractors must be finite, got {value}")
        return value


class ConvexLyapunov(Lyapunov):
    r"""Convex positive-definite candidate anchored at one attractor ``center`` :math:`c`.

    .. math::
        V(x) = g(x) - g(c) - \nabla g(c)^\top (x - c) + q\,|x - c|^2

    where :math:`g` is an :class:`ICNN`. The first three terms are the Bregman divergence of the
    convex :math:`g`, which is :math:`\ge 0` and zero at :math:`x = c`; the quadratic makes ``V``
    strictly convex, so :math:`c` is its only minimum and only critical point, ``V(c) = 0`` and
    ``V > 0`` elsewhere. ``V`` is smooth (softplus activations).

    The first-order anchoring replaces the ``ReHU(g(x) - g(c)) + q|x-c|^2`` form of Kolter and
    Manek: a random ICNN has regions where :math:`g(x) < g(c)`, and the thin, steep ReHU band
    at their edge makes :math:`\hat f` nearly discontinuous there, so solvers chatter on it.

    Arguments:
        dim: state dimension :math:`d`.
        center: the attractor :math:`c`, shape ``(d,)``.
        hidden: ICNN hidden widths.
        q: weight of the quadratic term, ``> 0``.

    Example:
        >>> import torch
        >>> from stablenode_policy import ConvexLyapunov
        >>> V = ConvexLyapunov(2, center=[0.5, -0.3])
        >>> float(V(torch.tensor([[0.5, -0.3]])).detach())  # zero at its attractor
        0.0
        >>> bool((V(torch.randn(100, 2)) > 0).all())  # positive elsewhere
        True
    """

    def __init__(
        self,
        dim: int,
        center: Tensor | Sequence[float] | None = None,
        hidden: Sequence[int] = (64, 64),
        q: float = 1e-2,
    ) -> None:
        super().__init__()
        self.dim = check_int("dim", dim, 1, type_error=True)
        self.q = check_number("q", q, 0, strict=True)
        self.g = ICNN(self.dim, hidden, affine_output=False)
        if center is None:
            center = torch.zeros(self.dim)
        self.register_buffer("center", self._check_attractors(center, 1)[0].clone())

    @property
    def attractors(self) -> Tensor:
        return self._center().unsqueeze(0)

    @attractors.setter
    def attractors(self, value: Tensor) -> None:
        value = self._check_attractors(value, 1)[0]
        # The buffer holds a detached copy (saved in state_dicts, safe to deepcopy); a value
        # that carries a graph (psi^{-1}(z*) during training) is used as is until replaced.
        self.center = value.detach().clone()
        self._live_center = value if value.requires_grad else None
        self._forget()

    def _center(self) -> Tensor:
        live = self.__dict__.get("_live_center")
        return self.center if live is None else live

    def _anchor(self, like: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """:math:`c`, :math:`g(c)` and :math:`\nabla g(c)` in the dtype of ``like``."""
        c = self._center().to(like)
        keep_graph = torch.is_grad_enabled()
        with torch.enable_grad():
            c_ = c if c.requires_grad else c.detach().requires_grad_(True)
            g_c = self.g(c_.unsqueeze(0))
            # Keep the graph whenever autograd is on: grad V then reaches the ICNN weights.
            (dg_c,) = torch.autograd.grad(g_c.sum(), c_, create_graph=keep_graph)
        if not keep_graph:
            g_c, dg_c = g_c.detach(), dg_c.detach()
        return c, g_c, dg_c

    def forward(self, x: Tensor) -> Tensor:
        r"""Evaluate :math:`V(x)`; ``x`` with shape ``(B, d)``, returns shape ``(B,)``."""
        _check_input(x, self.dim, type(self).__name__)
        c, g_c, dg_c = self._memo("anchor", x, lambda: self._anchor(x))
        dx = x - c
        # The Bregman divergence is >= 0 by convexity; the clamp only removes round-off.
        bregman = torch.clamp(self.g(x) - g_c - dx @ dg_c, min=0.0)
        return bregman + self.q * (dx * dx).sum(-1)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """:math:`V` and :math:`\nabla V` by the ICNN's hand-written backward pass. Without
        autograd (planning) neither carries a graph; with autograd on, both are built from
        differentiable operations, so a loss backpropagates through :math:`\nabla V` to ``x``
        and the weights by ordinary first-order autograd (``StableDynamics(grad_V="analytic")``
        trains this way, without autograd's double backward)."""
        _check_input(x, self.dim, type(self).__name__)
        c, g_c, dg_c = self._memo("anchor", x, lambda: self._anchor(x))
        dx = x - c
        g, dg = self.g.value_and_grad(x)
        raw = g - g_c - dx @ dg_c
        # clamp's derivative, as autograd takes it: 1 where raw >= 0
        d_bregman = torch.where((raw >= 0).unsqueeze(-1), dg - dg_c, torch.zeros_like(dg))
        V = torch.clamp(raw, min=0.0) + self.q * (dx * dx).sum(-1)
        return V, d_bregman + 2 * self.q * dx


class SigmoidBlendLyapunov(Lyapunov):
    r"""Two-attractor candidate: the paper's sigmoid blend of two single-attractor candidates.

    The paper writes :math:`V = \sigma_\gamma(x) V_1(x) + (1 - \sigma_\gamma(x)) V_2(x)`.
    Orientation of the blend: with attractors :math:`x^*_1` (of ``v1``) and :math:`x^*_2`
    (of ``v2``), midpoint :math:`m` and unit axis :math:`n = (x^*_1 - x^*_2)/|x^*_1 - x^*_2|`,

    .. math::
        \sigma_\gamma(x) = \mathrm{sigmoid}\big(\gamma\, n^\top (x - m)\big),

    so :math:`\sigma_\gamma \to 1` on the side of :math:`x^*_1` (``V`` follows ``v1``) and
    :math:`\to 0` on the side of :math:`x^*_2` (``V`` follows ``v2``); the switch happens on
    the hyperplane through :math:`m` normal to the axis, over a width of about :math:`4/\gamma`.

    ``form="convex"`` is the paper's convex combination literally. It is not zero at the
    attractors: :math:`V(x^*_1) = (1-\sigma_\gamma(x^*_1)) V_2(x^*_1) > 0`, so its minima sit
    slightly off :math:`x^*_i` and Theorem 1's assumption fails. The default ``form="harmonic"``
    blends the same two functions with the same weight as a weighted harmonic mean,

    .. math::
        \frac{1}{V} = \frac{\sigma_\gamma}{V_1} + \frac{1-\sigma_\gamma}{V_2}
        \iff V = \frac{V_1 V_2}{\sigma_\gamma V_2 + (1-\sigma_\gamma) V_1},

    which equals the paper's blend wherever the sigmoid saturates, is exactly zero at both
    attractors, positive elsewhere and smooth (the denominator never vanishes).

    Arguments:
        v1: candidate for the first attractor (one attractor, e.g. :class:`ConvexLyapunov`).
        v2: candidate for the second attractor.
        gamma: sigmoid scale :math:`\gamma > 0` (in inverse units of ``x``).
        form: ``"harmonic"`` (exact zeros) or ``"convex"`` (the paper's formula).

    Example:
        >>> import torch
        >>> from stablenode_policy import ConvexLyapunov, SigmoidBlendLyapunov
        >>> V1, V2 = ConvexLyapunov(2, center=[1.0, 0.0]), ConvexLyapunov(2, center=[-1.0, 0.0])
        >>> V = SigmoidBlendLyapunov(V1, V2)
        >>> V(torch.tensor([[1.0, 0.0], [-1.0, 0.0]])).abs().max().item() < 1e-6  # zero at both
        True
    """

    def __init__(
        self, v1: Lyapunov, v2: Lyapunov, gamma: float = 70.0, form: str = "harmonic"
    ) -> None:
        super().__init__()
        for name, v in (("v1", v1), ("v2", v2)):
            if not isinstance(v, Lyapunov) or v.attractors.shape[0] != 1:
                raise TypeError(f"{name} must be a single-attractor Lyapunov, got {v!r}")
        if v1.dim != v2.dim:
            raise ValueError(f"v1 and v2 must share dim, got {v1.dim} and {v2.dim}")
        gamma = check_number("gamma", gamma, 0, strict=True)
        if form not in ("harmonic", "convex"):
            raise ValueError(f"form must be 'harmonic' or 'convex', got {form!r}")
        self.v1, self.v2, self.gamma, self.form, self.dim = v1, v2, gamma, form, v1.dim

    @property
    def attractors(self) -> Tensor:
        return torch.cat([self.v1.attractors, self.v2.attractors])

    @attractors.setter
    def attractors(self, value: Tensor) -> None:
        value = self._check_attractors(value, 2)
        self.v1.attractors, self.v2.attractors = value[:1], value[1:]
        self._forget()

    def weight(self, x: Tensor) -> Tensor:
        r""":math:`\sigma_\gamma(x)` with shape ``(B,)``: 1 towards ``v1``'s attractor."""
        c1, c2 = self.v1.attractors[0].to(x), self.v2.attractors[0].to(x)
        n = (c1 - c2) / torch.linalg.vector_norm(c1 - c2)
        return torch.sigmoid(self.gamma * ((x - 0.5 * (c1 + c2)) @ n))

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.dim, type(self).__name__)
        s, V1, V2 = self.weight(x), self.v1(x), self.v2(x)
        if self.form == "convex":
            return s * V1 + (1 - s) * V2
        return V1 * V2 / (s * V2 + (1 - s) * V1)


class ProductLyapunov(Lyapunov):
    r"""N-attractor candidate: the paper's product :math:`V = \prod_i V_i / D_i`.

    Each factor :math:`V_i` is a single-attractor candidate, so ``V`` is exactly zero at every
    attractor and positive elsewhere. It has spurious critical points between the attractors
    (the set :math:`X_c` of Theorem 1).

    Normalization (``normalize=True``): a raw product of K quadratic-like factors spans many
    orders of magnitude, and the corrective term :math:`\alpha V \nabla V / (|\nabla V|^2 +
    \epsilon)` near a critical point peaks at :math:`\alpha V / (2\sqrt\epsilon)`, so an
    unscaled V makes the ODE needlessly stiff and :math:`\epsilon` meaningless. Each factor is
    divided by :math:`D_i`, its mean value at the other attractors,
    :math:`D_i = \frac{1}{K-1}\sum_{j \ne i} V_i(x^*_j)`, so ``V`` is dimensionless and of
    order one at the scale of the attractor spacing. :math:`D_i` follows the parameters (it is
    part of the graph). With one factor, or ``normalize=False``, :math:`D_i = 1`.

    Arguments:
        vs: the single-attractor factors :math:`V_i`, all of one ``dim``.
        normalize: divide each factor by :math:`D_i`.

    Example:
        >>> import torch
        >>> from stablenode_policy import ConvexLyapunov, ProductLyapunov
        >>> V1, V2 = ConvexLyapunov(2, center=[1.0, 0.0]), ConvexLyapunov(2, center=[-1.0, 0.0])
        >>> V = ProductLyapunov([V1, V2])
        >>> V(torch.tensor([[1.0, 0.0], [-1.0, 0.0]])).abs().max().item() < 1e-6  # zero at both
        True
    """

    def __init__(self, vs: Sequence[Lyapunov], normalize: bool = True) -> None:
        super().__init__()
        vs = list(vs)
        if len(vs) == 0:
            raise ValueError("ProductLyapunov needs at least one factor, got an empty list")
        for i, v in enumerate(vs):
            if not isinstance(v, Lyapunov) or v.attractors.shape[0] != 1:
                raise TypeError(f"vs[{i}] must be a single-attractor Lyapunov, got {v!r}")
        dims = {v.dim for v in vs}
        if len(dims) != 1:
            raise ValueError(f"all factors must share dim, got dims {sorted(dims)}")
        self.vs = nn.ModuleList(vs)
        self.dim = vs[0].dim
        self.normalize = bool(normalize)

    @property
    def attractors(self) -> Tensor:
        return torch.cat([v.attractors for v in self.vs])

    @attractors.setter
    def attractors(self, value: Tensor) -> None:
        value = self._check_attractors(value, len(self.vs))
        for i, v in enumerate(self.vs):
            v.attractors = value[i : i + 1]
        self._forget()  # the scales D_i and the stacked anchors depend on them

    def scales(self) -> Tensor:
        r""":math:`D_i` with shape ``(K,)``."""
        K = len(self.vs)
        if not self.normalize or K == 1:
            return torch.ones(K, dtype=self.attractors.dtype, device=self.attractors.device)
        X = self.attractors
        return self.factors(X).sum(0) / (K - 1)  # factors(X)[j, i] = V_i(x*_j), 0 if i == j

    def factors(self, x: Tensor) -> Tensor:
        """The unnormalized factors :math:`V_i(x)` with shape ``(B, K)``."""
        return torch.stack([v(x) for v in self.vs], dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        _check_input(x, self.dim, type(self).__name__)
        D = self._memo("scales", x, lambda: self.scales().to(x))
        return (self.factors(x) / D).prod(-1)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r"""The product rule, :math:`\nabla V = \sum_i \nabla r_i \prod_{j \ne i} r_j` with
        :math:`r_i = V_i / D_i` (no division by a factor, so exact at the attractors)."""
        _check_input(x, self.dim, type(self).__name__)
        with torch.no_grad():
            D = self._memo("scales", x, lambda: self.scales().to(x))
            stacked = self._memo("stacked", x, lambda: self._stacked(x))
            if stacked is not None:
                V_i, dV_i = _stacked_convex_value_and_grad(stacked, x)
            else:
                parts = [v.value_and_grad(x) for v in self.vs]
                V_i = torch.stack([V for V, _ in parts], dim=-1)
                dV_i = torch.stack([g for _, g in parts], dim=1)
            r = V_i / D  # (B, K)
            dr = dV_i / D[:, None]  # (B, K, d)
            K = r.shape[-1]
            eye = torch.eye(K, dtype=torch.bool, device=x.device)
            others = torch.where(eye, torch.ones_like(r[:, None, :]), r[:, None, :]).prod(-1)
            return r.prod(-1), (others.unsqueeze(-1) * dr).sum(1)

    def _stacked(self, like: Tensor) -> dict[str, Any] | None:
        """The factors' weights stacked along a first axis of size K, when every factor is a
        :class:`ConvexLyapunov` with the same ICNN widths (then one batched matrix product
        serves all K networks); ``None`` otherwise."""
        vs = list(self.vs)
        if not all(type(v) is ConvexLyapunov for v in vs):
            return None
        if len({v.g.hidden for v in vs}) != 1:
            return None
        anchors = [v._memo("anchor", like, lambda v=v: v._anchor(like)) for v in vs]
        n = len(vs[0].g.W)
        return {
            "W": [torch.stack([v.g.W[k].weight for v in vs]).to(like) for k in range(n)],
            "b": [torch.stack([v.g.W[k].bias for v in vs]).to(like) for k in range(n)],
            "U": [torch.stack([F.softplus(v.g.U_raw[k]) for v in vs]).to(like) for k in range(n)],
            "c": torch.stack([a[0] for a in anchors]),  # (K, d)
            "g_c": torch.stack([a[1].reshape(()) for a in anchors]),  # (K,)
            "dg_c": torch.stack([a[2].reshape(-1) for a in anchors]),  # (K, d)
            "q": torch.tensor([v.q for v in vs], dtype=like.dtype, device=like.device),
        }


def _stacked_convex_value_and_grad(st: dict[str, Any], x: Tensor) -> tuple[Tensor, Tensor]:
    """:meth:`ConvexLyapunov.value_and_grad` of K factors at once from
    :meth:`ProductLyapunov._stacked` weights: ``(B, K)`` values and ``(B, K, d)`` gradients."""
    W, b, U = st["W"], st["b"], st["U"]
    K = W[0].shape[0]
    xk = x.unsqueeze(0).expand(K, -1, -1)  # (K, B, d)
    pre = [torch.baddbmm(b[0].unsqueeze(1), xk, W[0].transpose(1, 2))]
    h = F.softplus(pre[0])
    for k in range(1, len(W)):
        skip = torch.baddbmm(b[k].unsqueeze(1), xk, W[k].transpose(1, 2))
        pre.append(torch.bmm(h, U[k - 1].transpose(1, 2)) + skip)
        h = F.softplus(pre[-1])
    g = torch.bmm(h, U[-1].transpose(1, 2)).squeeze(-1)  # (K, B)
    delta = U[-1] * torch.sigmoid(pre[-1])  # (K, B, w)
    dg = torch.bmm(delta, W[-1])
    for k in range(len(W) - 1, 0, -1):
        delta = torch.bmm(delta, U[k - 1]) * torch.sigmoid(pre[k - 1])
        dg = dg + torch.bmm(delta, W[k - 1])
    dx = x.unsqueeze(0) - st["c"].unsqueeze(1)  # (K, B, d)
    raw = g - st["g_c"].unsqueeze(1) - (dx * st["dg_c"].unsqueeze(1)).sum(-1)
    d_bregman = torch.where((raw >= 0).unsqueeze(-1), dg - st["dg_c"].unsqueeze(1), 0.0)
    q = st["q"].view(K, 1)
    V = torch.clamp(raw, min=0.0) + q * (dx * dx).sum(-1)
    grad = d_bregman + 2 * q.unsqueeze(-1) * dx
    return V.transpose(0, 1), grad.transpose(0, 1)
