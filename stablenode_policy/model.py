r"""StableNODE (Definition 2): input map, stable latent dynamics, output map, attractors.

.. math::
    x(t_0) = \phi_\theta(y), \qquad \dot x = \hat f(x), \qquad z(t) = \psi_\theta(x(t))

Attractors are given in output space, :math:`Z_e`, and placed in latent space as
:math:`X_e = \psi_\theta^{-1}(Z_e)` before every solve, so they stay where the user put them
while :math:`\psi_\theta` trains. Solves go through :mod:`stablenode_policy.integrators`.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Definition 2 and section "Attractors in the output space".
    Chen, Rubanova, Bettencourt and Duvenaud. Neural Ordinary Differential Equations. 2018.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .checks import check_int, check_number
from .dynamics import StableDynamics
from .flows import CouplingFlow
from .integrators import ADJOINT_SOLVERS, euler_grid, odeint

__all__ = ["PLAN_CHUNK", "StableNODE", "SolverConfig", "SOLVERS"]

#: The methods a StableNODE solves by: those of the integrators with an adjoint.
SOLVERS = ADJOINT_SOLVERS
#: Euler steps per compiled call when planning (:meth:`StableNODE.compile_planning`).
PLAN_CHUNK = 4


@dataclasses.dataclass(frozen=True, kw_only=True)
class SolverConfig:
    """How :class:`StableNODE` integrates the latent ODE.

    Attributes:
        method: ``"dopri5"`` (adaptive, default), ``"euler"`` or ``"rk4"`` (fixed step).
        rtol, atol: tolerances of the adaptive solver.
        step_size: step of the fixed-step solvers; ``None`` steps on the output times ``t``.
        adjoint: gradients by the adjoint ODE instead of autodiff through the solver.

    Example:
        >>> from stablenode_policy import SolverConfig
        >>> SolverConfig(method="euler", step_size=0.05).method
        'euler'
    """

    method: str = "dopri5"
    rtol: float = 1e-5
    atol: float = 1e-6
    step_size: float | None = None
    adjoint: bool = False

    def __post_init__(self) -> None:
        if self.method not in SOLVERS:
            raise ValueError(f"method must be one of {SOLVERS}, got {self.method!r}")
        for name in ("rtol", "atol"):
            check_number(name, getattr(self, name), 0, strict=True)
        if self.step_size is not None:
            what = "None or a positive number"
            check_number("step_size", self.step_size, 0, strict=True, what=what)
        if not isinstance(self.adjoint, bool):
            raise TypeError(f"adjoint must be a bool, got {self.adjoint!r}")


class StableNODE(nn.Module):
    r"""A StableNODE: ``model(y, t) -> z`` with ``z`` of shape ``(B, T, outputs)``.

    Arguments:
        dynamics: the stable latent field :math:`\hat f` (:class:`StableDynamics`).
        encoder: input map :math:`\phi_\theta`, ``(B, ...) -> (B, d)``; ``None`` is the identity.
        flow: output map :math:`\psi_\theta` (:class:`CouplingFlow`); ``None`` is the identity.
        attractors: :math:`Z_e` in OUTPUT space, shape ``(K, d)`` with ``K`` the number of
            attractors of the Lyapunov function; ``None`` keeps the Lyapunov's own (latent)
            attractors unchanged.
        outputs: how many of :math:`\psi_\theta(x)`'s ``d`` coordinates the model outputs
            (the first ones; default: all). The others are context: the encoder can write what
            the image shows into them (an augmented latent state, Dupont et al. 2019), and the
            path depends on it, while the trajectory loss sees only the outputs. Without
            them a bijective :math:`\psi` ties :math:`x_0` to the output's start
            :math:`z(t_0)`, so an image changes the path only by moving its start.
        solver: a :class:`SolverConfig`, or its fields as keyword arguments.

    Example:
        >>> import torch
        >>> from stablenode_policy import MLP, ConvexLyapunov, CouplingFlow, StableDynamics
        >>> from stablenode_policy import StableNODE
        >>> dyn = StableDynamics(MLP(2, 2), ConvexLyapunov(2), alpha=1.0, eps=1e-4, s=10.0)
        >>> model = StableNODE(dyn, flow=CouplingFlow(2), attractors=[[0.5, -0.3]])
        >>> model(torch.randn(16, 2), torch.linspace(0, 5, 50)).shape  # (starts, times, outputs)
        torch.Size([16, 50, 2])
    """

    def __init__(
        self,
        dynamics: StableDynamics,
        encoder: nn.Module | None = None,
        flow: CouplingFlow | None = None,
        attractors: Tensor | Sequence[Sequence[float]] | None = None,
        solver: SolverConfig | None = None,
        outputs: int | None = None,
        **solver_fields: object,
    ) -> None:
        super().__init__()
        if not isinstance(dynamics, StableDynamics):
            raise TypeError(f"dynamics must be a StableDynamics, got {type(dynamics).__name__}")
        unknown = set(solver_fields) - {f.name for f in dataclasses.fields(SolverConfig)}
        if unknown:
            raise TypeError(f"unknown solver option(s) {sorted(unknown)}")
        if solver is not None and solver_fields:
            raise TypeError("give either solver=SolverConfig(...) or its fields, not both")
        self.solver = solver or SolverConfig(**solver_fields)
        d = dynamics.dim
        if flow is not None and getattr(flow, "dim", d) != d:
            raise ValueError(f"flow dim {flow.dim} does not match the dynamics' dim {d}")
        self.dynamics, self.encoder, self.flow = dynamics, encoder, flow
        self.outputs = d if outputs is None else check_int("outputs", outputs, 1, d)
        if attractors is not None:
            z_star = torch.as_tensor(attractors, dtype=torch.get_default_dtype())
            k = dynamics.lyapunov.attractors.shape[0]
            if z_star.ndim == 1:
                z_star = z_star.unsqueeze(0)
            if z_star.shape != (k, d) or not torch.isfinite(z_star).all():
                raise ValueError(
                    f"attractors must be finite with shape ({k}, {d}) to match the Lyapunov "
                    f"function, got shape {tuple(z_star.shape)}"
                )
            self.register_buffer("z_star", z_star.clone())
        else:
            self.z_star = None
        self.nfe = 0  # function evaluations of the last solve
        self._compiled_steps = None
        self._plan_memo: list[dict] | None = None
        self._plan_key: tuple | None = None
        self.sync_attractors()

    def __getstate__(self) -> dict:
        # Compiled steps and the planning memo are per-process caches (not picklable).
        state = dict(super().__getstate__())
        state.update(_compiled_steps=None, _plan_memo=None, _plan_key=None)
        return state

    def compile_planning(self, enabled: bool = True) -> StableNODE:
        r"""Solve without autograd (planning) through ``torch.compile``'d Euler steps.

        :data:`PLAN_CHUNK` steps :math:`x_{n+1} = x_n + h \hat f(x_n)` become one compiled
        call, several times faster than eager PyTorch's op-by-op at small batches; the terms
        that depend only on the weights and attractors (:math:`\psi^{-1}(Z_e)`, the Lyapunov
        anchors) are kept from one plan to the next while the weights are unchanged. The first
        solve per batch size compiles (seconds; needs a C++ compiler). Solves agree with eager
        to float round-off, not bit for bit. Solves that backpropagate (training) stay eager
        and exact.

        Raises:
            ValueError: the solver is not ``"euler"`` without adjoint.
        """
        if enabled and (self.solver.method != "euler" or self.solver.adjoint):
            raise ValueError(
                f"compile_planning needs method='euler' without adjoint, got {self.solver}"
            )
        self._plan_memo = self._plan_key = None
        if not enabled:
            self._compiled_steps = None
        elif self._compiled_steps is None:
            dynamics = self.dynamics

            def steps(y: Tensor, dts: Tensor) -> Tensor:
                ys = []
                for k in range(dts.shape[0]):
                    y = y + dts[k] * dynamics.terms(y).f_hat
                    ys.append(y)
                return torch.stack(ys)

            self._compiled_steps = torch.compile(steps, fullgraph=True, dynamic=False)
        return self

    def _weights_key(self) -> tuple:
        """Identifies what the attractors' placement and the Lyapunov memo depend on: the
        dynamics' weights and buffers (its attractors), the flow's, and the output attractors.
        An in-place update bumps a tensor's version; a reassignment changes its identity."""
        tensors = [*self.dynamics.parameters(), *self.dynamics.buffers()]
        if self.flow is not None:
            tensors += [*self.flow.parameters(), *self.flow.buffers()]
        if self.z_star is not None:
            tensors.append(self.z_star)
        return tuple((id(x), x.data_ptr(), x._version, x.dtype, x.device) for x in tensors)

    @property
    def dim(self) -> int:
        return self.dynamics.dim

    def encode(self, y: Tensor) -> Tensor:
        r""":math:`x_0 = \phi_\theta(y)` with shape ``(B, d)``."""
        x0 = y if self.encoder is None else self.encoder(y)
        if not isinstance(x0, Tensor) or x0.ndim != 2 or x0.shape[1] != self.dim:
            shape = tuple(x0.shape) if isinstance(x0, Tensor) else type(x0).__name__
            raise ValueError(f"initial latent state must have shape (B, {self.dim}), got {shape}")
        return x0

    def decode(self, x: Tensor) -> Tensor:
        r""":math:`z = \psi_\theta(x)`, shape ``(*, d)`` to ``(*, d)``."""
        return x if self.flow is None else self.flow(x)

    def latent_attractors(self) -> Tensor:
        r""":math:`X_e = \psi_\theta^{-1}(Z_e)` with shape ``(K, d)``."""
        if self.z_star is None:
            return self.dynamics.lyapunov.attractors
        return self.z_star if self.flow is None else self.flow.inverse(self.z_star)

    def sync_attractors(self) -> None:
        """Place the Lyapunov function's attractors at :math:`\\psi^{-1}(Z_e)` (with graph)."""
        if self.z_star is not None:
            self.dynamics.lyapunov.attractors = self.latent_attractors()

    def integrate(self, x0: Tensor, t: Tensor) -> Tensor:
        """Solve from ``x0`` ``(B, d)`` at times ``t`` ``(T,)``; returns ``(B, T, d)``."""
        t = self._check_times(t, x0)
        self.dynamics.nfe = 0
        if self._compiled_steps is not None and not torch.is_grad_enabled():
            if self._weights_key() != self._plan_key:  # new weights: place the attractors
                self.sync_attractors()  # (which replaces the Lyapunov's attractor buffers)
                self._plan_memo, self._plan_key = None, self._weights_key()
            with self.dynamics.lyapunov.cached(self._plan_memo) as memo:
                x = self._euler_compiled(x0, t)
            self._plan_memo = memo
        else:
            self.sync_attractors()
            with self.dynamics.lyapunov.cached():
                cfg = self.solver
                x = odeint(
                    self.dynamics,
                    x0,
                    t,
                    cfg.method,
                    rtol=cfg.rtol,
                    atol=cfg.atol,
                    step_size=cfg.step_size,
                    adjoint_params=self._adjoint_params() if cfg.adjoint else None,
                )
        self.nfe = self.dynamics.nfe
        return x

    def _euler_compiled(self, x0: Tensor, t: Tensor) -> Tensor:
        """The ``"euler"`` integrator without autograd, :data:`PLAN_CHUNK` compiled steps per
        call, then every output at once. The first step is eager: it fills whatever the Lyapunov
        function's memo lacks (the compiled steps only read it)."""
        grid, slots = euler_grid(t, self.solver.step_size)
        dts = grid[1:] - grid[:-1]
        self.dynamics.nfe += len(dts)
        ys = [x0.unsqueeze(0), (x0 + dts[0] * self.dynamics.terms(x0).f_hat).unsqueeze(0)]
        dts = dts[1:]
        # Pad to whole chunks with steps of length 0 (which leave the state as it is).
        pad = -len(dts) % PLAN_CHUNK
        dts = torch.cat([dts, dts.new_zeros(pad)])
        for chunk in dts.split(PLAN_CHUNK) if len(dts) else ():  # one step: done already
            ys.append(self._compiled_steps(ys[-1][-1], chunk))
        Y = torch.cat(ys)[: len(grid)]  # (grid points, B, d)
        # Slots cover the outputs in order: output 0 is grid point 0, then one slot each.
        i = torch.tensor([0] + [i for _, i, _ in slots], device=x0.device)
        kind = torch.tensor([0] + [kind for _, _, kind in slots], device=x0.device).view(-1, 1, 1)
        lo, hi = Y[i], Y[i + 1]
        w = ((t - grid[i]) / (grid[i + 1] - grid[i])).view(-1, 1, 1)
        out = torch.where(kind == 0, lo, torch.where(kind == 1, hi, lo + w * (hi - lo)))
        return out.transpose(0, 1)

    def _adjoint_params(self) -> list[Tensor]:
        # The latent attractors depend on the flow's weights, which are not parameters of
        # the dynamics module: hand them to the adjoint solve explicitly.
        params = list(self.dynamics.parameters())
        if self.flow is not None and self.z_star is not None:
            params += list(self.flow.parameters())
        return params

    def forward(self, y: Tensor, t: Tensor) -> Tensor:
        r"""Generate :math:`z(t) = \psi_\theta(x(t))` with shape ``(B, T, outputs)`` from inputs
        ``y``."""
        z = self.decode(self.integrate(self.encode(y), t))
        return z if self.outputs == self.dim else z[..., : self.outputs]

    def _check_times(self, t: Tensor, x0: Tensor) -> Tensor:
        t = torch.as_tensor(t, dtype=x0.dtype, device=x0.device)
        if t.ndim != 1 or t.numel() < 2:
            raise ValueError(
                f"t must be a 1-D tensor of at least 2 times, got shape {tuple(t.shape)}"
            )
        if not torch.isfinite(t).all() or not (t[1:] > t[:-1]).all():
            raise ValueError("t must be finite and strictly increasing")
        return t
