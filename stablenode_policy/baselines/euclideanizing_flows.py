r"""Euclideanizing Flows (Rana et al. 2020): a learned diffeomorphism to a linear stable system.

A diffeomorphism :math:`\psi: x \mapsto y` (a :class:`~stablenode_policy.flows.CouplingFlow`
whose conditioners are random-Fourier-feature networks, as in the original) maps positions to a
latent space where the motion is the linear system :math:`\dot y = -k\,(y - y^*)`,
:math:`y^* = \psi(x^*)`. Pulled back to positions,

.. math::
    \dot x = J_\psi(x)^{-1} \big(-k\,(\psi(x) - \psi(x^*))\big),

which is exactly zero at :math:`x^*`, and every solution is
:math:`x(t) = \psi^{-1}\big(y^* + e^{-k t}(\psi(x_0) - y^*)\big) \to x^*`: globally
asymptotically stable for any weights, since :math:`\psi` is a global diffeomorphism.
:math:`k = e^{\log k} > 0` is a learned scalar rate (initially 1); it only rescales time.

Training regresses :math:`\dot x` onto demonstrated velocities with the original's smooth L1
loss. The velocities come from finite differences, which EF needs but StableNODE and DSD do not:
:func:`finite_difference_velocities` resamples each demo, smooths it with a Gaussian kernel and
takes central differences. Rollouts integrate :math:`\dot x` with a fixed-step classical
Runge-Kutta method (``"rk4-classic"`` of :mod:`stablenode_policy.integrators`); the
closed-form solution above is :meth:`EuclideanizingFlow.exact`.

References:
    Rana, Li, Wierzbicki, Dhaliwal, Meier, Ratliff and Boots. Euclideanizing Flows:
    Diffeomorphic Reduction for Learning Stable Dynamical Systems. L4DC 2020.
    Rahimi and Recht. Random Features for Large-Scale Kernel Machines. NeurIPS 2007.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm.auto import tqdm

from ..checks import check_int, check_number
from ..flows import CouplingFlow
from ..integrators import odeint

__all__ = [
    "EF_LOSSES",
    "EuclideanizingFlow",
    "RandomFourierFeatures",
    "finite_difference_velocities",
    "fit_ef",
    "rff_conditioner",
]


EF_LOSSES = ("smooth_l1", "mse")


class RandomFourierFeatures(nn.Module):
    r"""Conditioner ``(B, n_in) -> (B, n_out)``: a linear layer on fixed random Fourier features.

    .. math::
        h(x) = A\,[\cos(W x + b), \sin(W x + b)] + c,
        \qquad W_{ij} \sim \mathcal N(0, 1/\ell^2),\ b_i \sim U[0, 2\pi)

    ``W`` and ``b`` are buffers (not trained); ``A`` and ``c`` start at zero, so a new coupling
    layer is the identity. The features are bounded, so :math:`s_k, t_k` are too.

    Arguments:
        n_in, n_out: input and output widths.
        n_features: number of frequencies (the features are twice as many).
        lengthscale: :math:`\ell > 0`, the kernel's length scale.
    """

    def __init__(self, n_in: int, n_out: int, n_features: int = 100, lengthscale: float = 0.45):
        super().__init__()
        check_int("n_features", n_features, 1)
        check_number("lengthscale", lengthscale, 0, strict=True)
        self.register_buffer("W", torch.randn(n_features, n_in) / lengthscale)
        self.register_buffer("b", 2 * math.pi * torch.rand(n_features))
        self.linear = nn.Linear(2 * n_features, n_out)
        nn.init.zeros_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    def forward(self, x: Tensor) -> Tensor:
        # Products and sums instead of matmuls: a GEMM's rounding can depend on the batch size,
        # and EF's field is exactly zero at the attractor only if psi(x) of a batch row equals
        # psi(x*) computed alone, bit for bit.
        h = (x.unsqueeze(-2) * self.W.to(x.dtype)).sum(-1) + self.b.to(x.dtype)
        feats = torch.cat([torch.cos(h), torch.sin(h)], dim=-1)
        return (feats.unsqueeze(-2) * self.linear.weight).sum(-1) + self.linear.bias


def rff_conditioner(
    n_features: int = 100, lengthscale: float = 0.45
) -> Callable[[int, int], nn.Module]:
    """Factory of :class:`RandomFourierFeatures` conditioners for ``CouplingFlow(conditioner=)``."""
    return lambda n_in, n_out: RandomFourierFeatures(n_in, n_out, n_features, lengthscale)


class EuclideanizingFlow(nn.Module):
    r"""The EF vector field :math:`\dot x = J_\psi(x)^{-1}(-k(\psi(x) - \psi(x^*)))`.

    Callable as ``ef(x)`` with ``x`` of shape ``(B, d)``, returning :math:`\dot x`, ``(B, d)``.
    With autograd enabled the result carries a graph to the weights (for training), not to
    ``x``.

    Arguments:
        dim: dimension :math:`d \ge 2`.
        attractor: :math:`x^*`, shape ``(d,)``; the origin by default.
        n_layers: coupling layers of :math:`\psi` (10 in the original).
        n_features: random frequencies per conditioner.
        lengthscale: the conditioners' length scale.
    """

    def __init__(
        self,
        dim: int = 2,
        attractor: Tensor | Sequence[float] | None = None,
        n_layers: int = 10,
        n_features: int = 100,
        lengthscale: float = 0.45,
    ) -> None:
        super().__init__()
        self.psi = CouplingFlow(dim, n_layers, conditioner=rff_conditioner(n_features, lengthscale))
        x_star = torch.zeros(dim) if attractor is None else torch.as_tensor(attractor)
        x_star = x_star.to(torch.get_default_dtype())
        if x_star.shape != (dim,) or not torch.isfinite(x_star).all():
            raise ValueError(f"attractor must be finite with shape ({dim},), got {x_star!r}")
        self.register_buffer("x_star", x_star.clone())
        self.log_rate = nn.Parameter(torch.zeros(()))

    @property
    def dim(self) -> int:
        return self.psi.dim

    def latent(self, x: Tensor) -> Tensor:
        r""":math:`y - y^* = \psi(x) - \psi(x^*)`, shape ``(B, d)``; exactly 0 at :math:`x^*`."""
        return self.psi(x) - self.psi(self.x_star.to(x).unsqueeze(0))

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[1] != self.dim:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(
                f"EuclideanizingFlow expects x with shape (B, {self.dim}), got {shape}"
            )
        keep_graph = torch.is_grad_enabled()
        B, d = x.shape
        with torch.enable_grad():
            # J_psi by one reverse pass: d copies of the batch, copy i back-propagates output i.
            x_ = x.detach().repeat(d, 1).requires_grad_(True)  # (d B, d)
            y_rep = self.latent(x_).view(d, B, d)
            picked = torch.diagonal(y_rep, dim1=0, dim2=2).sum()  # sum_i,b y_rep[i, b, i]
            (J,) = torch.autograd.grad(picked, x_, create_graph=keep_graph)
        J = J.view(d, B, d).transpose(0, 1)  # (B, d, d), J[b, i, j] = dy_i / dx_j
        y = y_rep[0]
        if not keep_graph:
            y, J = y.detach(), J.detach()
        y_dot = -torch.exp(self.log_rate) * y
        return torch.linalg.solve(J, y_dot.unsqueeze(-1)).squeeze(-1)

    def exact(self, x0: Tensor, t: Tensor) -> Tensor:
        r"""Closed-form solution :math:`\psi^{-1}(y^* + e^{-kt}(\psi(x_0) - y^*))`:
        ``(B, d)`` and ``(T,)`` to ``(B, T, d)``."""
        y_star = self.psi(self.x_star.to(x0).unsqueeze(0))
        y0 = self.psi(x0) - y_star
        decay = torch.exp(-torch.exp(self.log_rate) * (t.to(x0) - t[0].to(x0)))
        return self.psi.inverse(y_star.unsqueeze(1) + decay[None, :, None] * y0.unsqueeze(1))

    def rollout(self, x0: Tensor, t: Tensor, substeps: int = 1) -> Tensor:
        """Integrate from ``x0`` ``(B, d)`` by classical RK4 with ``substeps`` steps between
        consecutive times ``t`` ``(T,)``; returns ``(B, T, d)``."""
        return odeint(lambda _, x: self(x), x0, t, "rk4-classic", substeps=substeps)


def finite_difference_velocities(
    positions: np.ndarray, times: np.ndarray, n: int = 200, smooth_sigma: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    r"""Resample, smooth and differentiate demos: EF's training pairs :math:`(x, \dot x)`.

    Each demo is resampled by linear interpolation to ``n`` samples uniformly spaced in time,
    smoothed with a Gaussian kernel of ``smooth_sigma`` samples (edges padded with the end
    values, and the end points kept exactly, so the last sample stays at the attractor), and
    differentiated with central differences (``np.gradient``).

    Arguments:
        positions: demos, ``(K, T, d)``.
        times: their sample times, ``(K, T)``, increasing per demo.
        n: samples per demo after resampling, ``>= 3``.
        smooth_sigma: kernel width in samples; 0 disables smoothing.

    Returns:
        ``(x, x_dot)``, each ``(K, n, d)``.
    """
    positions = np.asarray(positions, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if positions.ndim != 3 or times.shape != positions.shape[:2]:
        raise ValueError(
            f"positions must be (K, T, d) and times (K, T), got {positions.shape}, {times.shape}"
        )
    check_int("n", n, 3)
    if not smooth_sigma >= 0:
        raise ValueError(f"smooth_sigma must be >= 0, got {smooth_sigma!r}")
    xs, vs = [], []
    for p, tk in zip(positions, times, strict=True):
        tn = np.linspace(tk[0], tk[-1], n)
        x = np.stack([np.interp(tn, tk, p[:, c]) for c in range(p.shape[1])], axis=-1)
        if smooth_sigma > 0:
            r = int(math.ceil(3 * smooth_sigma))
            w = np.exp(-0.5 * (np.arange(-r, r + 1) / smooth_sigma) ** 2)
            w /= w.sum()
            padded = np.concatenate([np.repeat(x[:1], r, 0), x, np.repeat(x[-1:], r, 0)])
            xsm = np.stack([np.convolve(padded[:, c], w, mode="valid") for c in range(x.shape[1])])
            xsm = xsm.T
            xsm[0], xsm[-1] = x[0], x[-1]
            x = xsm
        xs.append(x)
        vs.append(np.gradient(x, tn, axis=0))
    return np.stack(xs), np.stack(vs)


def fit_ef(
    model: EuclideanizingFlow,
    x: Tensor,
    x_dot: Tensor,
    steps: int = 1000,
    lr: float = 1e-3,
    weight_decay: float = 1e-6,
    batch_size: int | None = None,
    seed: int = 0,
    grad_clip: float | None = 10.0,
    progress: bool = True,
    loss: str = "smooth_l1",
    keep_best_every: int | None = 25,
) -> list[float]:
    r"""Regress :math:`\dot x` of ``model`` onto demonstrated velocities.

    Arguments:
        model: the flow to train (in place).
        x: positions ``(N, d)``; ``x_dot``: their velocities ``(N, d)``.
        steps: Adam steps; lr, weight_decay: its settings.
        batch_size: points per step; ``None`` uses all of them.
        seed: seed of the batch sampler.
        grad_clip: clip the global gradient norm to this value; ``None`` disables. A near
            singular :math:`J_\psi` makes single steps huge, so clipping keeps Adam stable.
        progress: show a progress bar.
        loss: ``"smooth_l1"`` (the original's ``nn.SmoothL1Loss``: quadratic below an error
            of 1, linear above, averaged over coordinates) or ``"mse"`` (squared error summed
            over coordinates). Where training makes :math:`J_\psi` nearly singular, a few
            points get velocities orders of magnitude off; their squared error then owns the
            gradient and training diverges (Snake: loss from 0.04 to 3e8 within 25 steps
            under ``"mse"``), while the linear tail of the smooth L1 loss bounds each point's
            pull.
        keep_best_every: every this many steps (and after the last) the loss over all
            points is taken, and the model ends with the weights that had the lowest, as the
            original's training loop returns its best model. Adam at this learning rate can
            still jump late in training (Worm: loss from 0.002 to 1e5 at step ~490 of 600);
            ``None`` keeps the last weights. With it, a step that breaks down (a loss that is
            not finite, or a :math:`J_\psi` that is singular in float32 at a batch point,
            where a scale :math:`e^{s_k}` under- or overflowed) also ends training with a
            warning that names the step, and the model keeps the best of the weights checked
            so far and the initial ones; without it, such a step raises.

    Returns:
        The loss of every step.
    """
    if x.ndim != 2 or x.shape != x_dot.shape or x.shape[1] != model.dim:
        raise ValueError(
            f"x and x_dot must both be (N, {model.dim}), got {tuple(x.shape)}, {tuple(x_dot.shape)}"
        )
    check_int("steps", steps, 0)
    if loss not in EF_LOSSES:
        raise ValueError(f"loss must be one of {EF_LOSSES}, got {loss!r}")
    n = x.shape[0]
    batch = n if batch_size is None else min(batch_size, n)
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(seed)
    losses: list[float] = []
    if keep_best_every is not None:
        check_int("keep_best_every", keep_best_every, 1, what="None or an int >= 1")

    def full_loss() -> float:
        with torch.no_grad():  # the field takes J_psi by autograd itself, without a graph
            try:
                pred = torch.cat([model(x[i : i + 4096]) for i in range(0, n, 4096)])
            except torch.linalg.LinAlgError:
                return math.inf
        if loss == "mse":
            return float(((pred - x_dot) ** 2).sum(-1).mean())
        return float(F.smooth_l1_loss(pred, x_dot))

    best: tuple[float, dict] | None = None

    def consider() -> None:
        nonlocal best
        value = full_loss()
        if math.isfinite(value) and (best is None or value < best[0]):
            best = (value, copy.deepcopy(model.state_dict()))

    initial = None if keep_best_every is None else copy.deepcopy(model.state_dict())
    model.train()
    bar = tqdm(range(steps), desc="train ef", disable=not progress, dynamic_ncols=True)
    for step in bar:
        if keep_best_every is not None and step % keep_best_every == 0 and step > 0:
            consider()
        idx = torch.randperm(n, generator=gen)[:batch] if batch < n else slice(None)
        try:
            pred = model(x[idx])
        except torch.linalg.LinAlgError as err:
            broke = f"J_psi is singular at a batch point ({err})"
        else:
            if loss == "mse":
                objective = ((pred - x_dot[idx]) ** 2).sum(-1).mean()
            else:
                objective = F.smooth_l1_loss(pred, x_dot[idx])
            value = objective.item()
            broke = None if math.isfinite(value) else f"the loss became {value}"
        if broke is not None:
            if keep_best_every is None:
                raise FloatingPointError(f"EF training broke down at step {step}: {broke}")
            warnings.warn(
                f"EF training stopped at step {step} of {steps}: {broke}; the model keeps its "
                f"best weights so far",
                RuntimeWarning,
                stacklevel=2,
            )
            model.load_state_dict(initial)  # a candidate too: the last ones broke down
            consider()
            break
        opt.zero_grad(set_to_none=True)
        objective.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
        opt.step()
        losses.append(objective.item())
        bar.set_postfix(loss=f"{losses[-1]:.4f}")
    if keep_best_every is not None and steps > 0:
        consider()
        model.load_state_dict(initial if best is None else best[1])
    model.eval()
    return losses
