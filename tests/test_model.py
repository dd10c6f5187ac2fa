import math

import pytest
import torch

from stablenode_policy import (
    MLP,
    ConvEncoder,
    ConvexLyapunov,
    CouplingFlow,
    ProductLyapunov,
    SolverConfig,
    StableDynamics,
    StableNODE,
    trajectory_loss,
)

pytestmark = pytest.mark.usefixtures("float64")


def _perturb(module, scale=0.1, seed=0):
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn_like(p))
    return module


class _MinusX(torch.nn.Module):
    def forward(self, x):
        return -x


@pytest.mark.parametrize(
    "solver",
    [
        dict(method="dopri5"),
        dict(method="rk4", step_size=0.01),
        dict(method="euler", step_size=1e-3),
    ],
)
def test_matches_closed_form_solution(solver):
    # With f = -x and a convex V minimal at 0, grad V . x >= V, so L = grad V . f + alpha V
    # <= (alpha - 1) V <= 0: u vanishes and x(t) = x0 exp(-t) exactly.
    torch.manual_seed(0)
    dyn = StableDynamics(_MinusX(), ConvexLyapunov(3, torch.zeros(3)), alpha=0.5, eps=1e-4, s=10.0)
    model = StableNODE(dyn, rtol=1e-9, atol=1e-11, **{k: v for k, v in solver.items()})
    x0 = torch.randn(16, 3)
    t = torch.linspace(0, 2, 21)
    with torch.no_grad():
        assert torch.all(dyn.terms(x0).L <= 0)
        x = model(x0, t)
    exact = x0[:, None] * torch.exp(-t)[None, :, None]
    tol = {"dopri5": 1e-8, "rk4": 1e-9, "euler": 2e-3}[solver["method"]]
    assert x.shape == (16, 21, 3)
    assert (x - exact).abs().max() < tol


def _image_model(adjoint=False):
    torch.manual_seed(1)
    d = 6
    centers = torch.randn(5, d)
    V = ProductLyapunov([ConvexLyapunov(d, c, hidden=(16, 16)) for c in centers])
    dyn = StableDynamics(MLP(d, d, (16, 16)), V, alpha=1.0, eps=1e-4, s=10.0)
    flow = _perturb(CouplingFlow(d, 3, hidden=(16,)), seed=2)
    return StableNODE(
        dyn, ConvEncoder(d), flow, attractors=centers, rtol=1e-8, atol=1e-10, adjoint=adjoint
    )


def test_gradients_reach_every_parameter_through_dopri5():
    model = _image_model()
    y = torch.rand(2, 3, 84, 84)
    z = model(y, torch.linspace(0, 1, 8))
    loss = trajectory_loss(z, torch.randn(2, 10, 6), k=15.0)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, f"no gradient reaches {name}"


def test_adjoint_and_direct_gradients_agree():
    y = torch.rand(2, 3, 84, 84)
    target = torch.randn(2, 10, 6)
    grads = []
    for adjoint in (False, True):
        model = _image_model(adjoint)
        trajectory_loss(model(y, torch.linspace(0, 1, 6)), target, k=15.0).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()})
    for name in grads[0]:
        assert torch.allclose(grads[0][name], grads[1][name], rtol=1e-5, atol=1e-9), name


def test_attractors_are_set_in_output_space():
    model = _image_model()
    x_star = model.latent_attractors()
    assert torch.allclose(model.flow(x_star), model.z_star, atol=1e-10)
    assert torch.equal(model.dynamics.lyapunov.attractors, x_star)
    assert torch.all(model.dynamics.lyapunov(x_star).abs() < 1e-12)
    # Change the flow's weights: the next solve moves the latent attractors with it.
    _perturb(model.flow, seed=5)
    model.integrate(torch.randn(1, 6), torch.linspace(0, 0.1, 2))
    assert torch.allclose(model.flow(model.dynamics.lyapunov.attractors), model.z_star, atol=1e-10)


def test_context_coordinates_shape_the_path_but_are_not_output():
    torch.manual_seed(4)
    d, out = 5, 3
    dyn = StableDynamics(MLP(d, d, (16,)), ConvexLyapunov(d, hidden=(8,)), 1.0, 1e-4, 10.0)
    flow = _perturb(CouplingFlow(d, 2, hidden=(8,)), seed=6)
    model = StableNODE(dyn, flow=flow, attractors=torch.zeros(1, d), outputs=out)
    x0, t = torch.randn(4, d), torch.linspace(0, 1, 6)
    with torch.no_grad():
        z = model(x0, t)
        full = model.decode(model.integrate(x0, t))
        # Two starts with the same output start but different context: different paths.
        other = model.flow.inverse(torch.cat([full[:1, 0, :out], full[:1, 0, out:] + 1], -1))
        z_other = model(other, t)
    assert z.shape == (4, 6, out)
    torch.testing.assert_close(z, full[..., :out])
    torch.testing.assert_close(z_other[0, 0], z[0, 0])
    assert (z_other[0, -1] - z[0, -1]).abs().max() > 1e-3
    for bad in (0, d + 1):
        with pytest.raises(ValueError, match="outputs"):
            StableNODE(dyn, flow=flow, outputs=bad)


@pytest.mark.parametrize("s", [100.0, 1e4])
def test_output_trajectories_converge_into_E_around_the_output_attractor(s):
    torch.manual_seed(3)
    z_star = torch.tensor([[0.5, -0.3]])
    dyn = StableDynamics(MLP(2, 2), ConvexLyapunov(2), alpha=1.0, eps=1e-4, s=s)
    model = StableNODE(dyn, flow=_perturb(CouplingFlow(2), 0.2), attractors=z_star)
    with torch.no_grad():
        z = model(4 * torch.randn(50, 2), torch.linspace(0, 40, 5))
        V_end = dyn.lyapunov(model.flow.inverse(z[:, -1]))
    # Theorem 1: the limit lies in E = {V <= 1/(s alpha)}, which shrinks onto z* as s grows.
    assert torch.all(V_end <= 1 / (s * dyn.alpha) * (1 + 1e-4))
    radius = {100.0: 0.3, 1e4: 0.03}[s]
    assert (z[:, -1] - z_star).norm(dim=-1).max() < radius


def test_bad_solver_options():
    dyn = StableDynamics(MLP(2, 2), ConvexLyapunov(2))
    with pytest.raises(ValueError, match="method"):
        StableNODE(dyn, method="heun")
    with pytest.raises(TypeError, match="unknown solver option"):
        StableNODE(dyn, rtool=1e-3)
    with pytest.raises(ValueError, match="rtol"):
        SolverConfig(rtol=0)
    with pytest.raises(ValueError, match="attractors"):
        StableNODE(dyn, attractors=torch.zeros(2, 2))
    with pytest.raises(ValueError, match="flow dim"):
        StableNODE(dyn, flow=CouplingFlow(3))
    model = StableNODE(dyn)
    with pytest.raises(ValueError, match="strictly increasing"):
        model(torch.zeros(1, 2), torch.tensor([0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        model(torch.zeros(1, 3), torch.linspace(0, 1, 3))


def test_trained_model_can_be_deep_copied_and_state_dict_round_trips():
    import copy

    model = _image_model()
    z = model(torch.rand(1, 3, 84, 84), torch.linspace(0, 0.5, 3))
    z.sum().backward()
    clone = copy.deepcopy(model)
    fresh = _image_model()
    fresh.load_state_dict(model.state_dict())
    y, t = torch.rand(2, 3, 84, 84), torch.linspace(0, 0.5, 4)
    with torch.no_grad():
        assert torch.allclose(clone(y, t), model(y, t)) and torch.allclose(fresh(y, t), model(y, t))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("step_size", [None, 1 / 24, 0.07])
def test_euler_loop_is_torchdiffeqs_euler_to_the_bit(dtype, step_size):
    # The model's own fixed-step loop replaces torchdiffeq's for "euler": the same grid, steps
    # and linear interpolation, so the same solution and the same gradients, bit for bit.
    import torchdiffeq

    model = _image_model().to(dtype)
    model.solver = SolverConfig(method="euler", step_size=step_size)
    y = torch.rand(3, 3, 84, 84, dtype=dtype)
    # Output times on the grid (as training uses them) and between its points (as planning).
    for t in (torch.linspace(0, 1, 25, dtype=dtype), torch.arange(30, dtype=dtype) / 17):
        x0 = model.encode(y)
        mine = model.integrate(x0, t)
        grads_mine = torch.autograd.grad(mine.square().sum(), list(model.parameters()))
        options = {} if step_size is None else {"step_size": step_size}
        x0 = model.encode(y)
        with model.dynamics.lyapunov.cached():
            model.sync_attractors()
            ref = torchdiffeq.odeint(model.dynamics, x0, t, method="euler", options=options)
        grads_ref = torch.autograd.grad(ref.square().sum(), list(model.parameters()))
        assert torch.equal(mine, ref.transpose(0, 1))
        assert all(torch.equal(a, b) for a, b in zip(grads_mine, grads_ref, strict=True))
        assert model.nfe == (len(t) - 1 if step_size is None else math.ceil(t[-1] / step_size))


@pytest.mark.parametrize("t_end", [1 / 24, 0.01, 0.5])
def test_compiled_planning_on_a_two_point_time_grid(t_end):
    """Output times [0, t_end]: one step, less than one step, and many steps between two
    outputs; the compiled plan is the eager one."""
    model = _image_model()
    model.solver = SolverConfig(method="euler", step_size=1 / 24)
    y = torch.rand(2, 3, 84, 84)
    t = torch.tensor([0.0, t_end])
    with torch.no_grad():
        eager = model(y, t)
        model.compile_planning()
        compiled = model(y, t)
    model.compile_planning(False)
    assert compiled.shape == eager.shape == (2, 2, 6)
    torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(eager[:, 1], eager[:, 0])


def test_compiled_planning_solves_as_the_eager_loop_and_leaves_training_exact():
    # Planning (no autograd) through compiled Euler steps: the same solution up to float
    # round-off, on and off the grid, at two batch sizes; the memo kept between plans follows
    # the weights; a solve that backpropagates still takes the exact eager loop. Other solvers
    # are refused.
    from stablenode_policy.model import PLAN_CHUNK

    model = _image_model()
    model.solver = SolverConfig(method="euler", step_size=1 / 24)
    y = torch.rand(3, 3, 84, 84)
    times = (torch.linspace(0, 1, 25), torch.arange(30, dtype=torch.float32) / 17)
    with torch.no_grad():
        eager = [model(y[:n], t) for n in (1, 3) for t in times]
    model.compile_planning()
    steps, calls = model._compiled_steps, []
    model._compiled_steps = lambda x, dts: calls.append(len(dts)) or steps(x, dts)
    with torch.no_grad():
        compiled = [model(y[:n], t) for n in (1, 3) for t in times]
    for a, b in zip(compiled, eager, strict=True):
        assert a.shape == b.shape
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    n_steps = (24, math.ceil(times[1][-1] * 24))
    assert model.nfe == n_steps[1]
    assert calls == 2 * [PLAN_CHUNK] * sum(math.ceil((n - 1) / PLAN_CHUNK) for n in n_steps)
    # Weights changed in place (as by an optimizer): the next plan follows them.
    with torch.no_grad():
        for p in model.flow.parameters():
            p.mul_(1.1)
        moved = model(y, times[1])
    model.compile_planning(False)
    with torch.no_grad():
        torch.testing.assert_close(moved, model(y, times[1]), rtol=1e-5, atol=1e-5)
    # Latent attractors set by hand (no output attractors to place them): followed as well.
    free = StableNODE(model.dynamics, model.encoder, model.flow, solver=model.solver)
    with torch.no_grad():
        free.compile_planning()
        free(y, times[1])
        free.dynamics.lyapunov.attractors = free.dynamics.lyapunov.attractors + 0.3
        shifted = free(y, times[1])
        free.compile_planning(False)
        torch.testing.assert_close(shifted, free(y, times[1]), rtol=1e-5, atol=1e-5)
    model.compile_planning()
    z = model(y, times[1])
    model.compile_planning(False)
    ref = model(y, times[1])
    assert torch.equal(z, ref) and z.requires_grad
    model.solver = SolverConfig(method="dopri5")
    with pytest.raises(ValueError, match="euler"):
        model.compile_planning()
