"""The nominal field :math:`f_\\theta`: a plain feed-forward network (paper: "a feedforward
network" for LASA, "nominal MLP" for the picking task)."""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from .checks import check_int, check_widths

__all__ = ["MLP"]

_ACTIVATIONS = {"tanh": nn.Tanh, "softplus": nn.Softplus, "silu": nn.SiLU, "elu": nn.ELU}


class MLP(nn.Module):
    """Feed-forward network ``(*, n_in) -> (*, n_out)`` with smooth activations.

    Smooth activations keep :math:`f_\\theta`, and so the ODE right-hand side, smooth, which
    adaptive solvers need to take long steps.

    Arguments:
        n_in: input width.
        n_out: output width.
        hidden: hidden layer widths.
        activation: one of ``"tanh"``, ``"softplus"``, ``"silu"``, ``"elu"``.
    """

    def __init__(
        self, n_in: int, n_out: int, hidden: Sequence[int] = (64, 64), activation: str = "tanh"
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        widths = (
            check_int("n_in", n_in, 1),
            *check_widths("hidden", hidden, allow_empty=True),
            check_int("n_out", n_out, 1),
        )
        layers: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-2], widths[1:-1], strict=True):
            layers += [nn.Linear(w_in, w_out), _ACTIVATIONS[activation]()]
        layers.append(nn.Linear(widths[-2], widths[-1]))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)
