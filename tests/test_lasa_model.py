"""The LASA model and its recipes: the flow-mapped model starts where it is told, keeps its
attractor at the origin, bounds Theorem 1's set, and the recipes say what they mean."""

import dataclasses
import math

import pytest
import torch

from stablenode_policy.lasa_model import LASA_RECIPES, LasaModelConfig, build_lasa_model
from stablenode_policy.theorem1 import level_of_E, sublevel_radius

pytestmark = pytest.mark.usefixtures("float64")


def _randomized(model, seed=0, scale=0.3):
    torch.manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "flow" in name:
                p.normal_(0, scale)
    return model


def test_flow_model_starts_at_its_input_and_keeps_the_attractor_at_the_origin():
    model = _randomized(build_lasa_model({"flow_layers": 4, "method": "euler", "step_size": 0.1}))
    assert model.flow is not None and model.encoder.flow is model.flow  # psi^-1 shares psi
    y = 2 * torch.rand(16, 2) - 1
    z = model(y, torch.linspace(0, 1, 5))
    torch.testing.assert_close(z[:, 0], y, rtol=0, atol=1e-12)
    with torch.no_grad():
        x_star = model.latent_attractors()
        assert x_star.abs().max() > 1e-3  # the flow moved it in latent space ...
        torch.testing.assert_close(model.decode(x_star), torch.zeros(1, 2), rtol=0, atol=1e-12)
    assert not torch.allclose(z[:, -1], z[:, 0])


def test_identity_maps_give_the_quadratic_floor_radius_exactly():
    model = build_lasa_model({"q": 0.5, "alpha": 2.0, "s": 100.0})
    rho, radius = sublevel_radius(model)
    assert rho == pytest.approx(math.sqrt(1 / (100.0 * 2.0) / 0.5))
    assert radius == pytest.approx(rho, rel=1e-9)


def test_sublevel_radius_bounds_every_state_of_the_sublevel_set():
    """Dense latent samples with V <= 1/(s alpha), mapped by psi, all lie within the radius;
    the farthest comes close to it (the bound is not loose by more than the quadratic floor's
    slack over the Bregman term)."""
    config = {"flow_layers": 3, "q": 1.0, "alpha": 4.0, "s": 1e3, "icnn_hidden": (16, 16)}
    model = _randomized(build_lasa_model(config), seed=2)
    rho, radius = sublevel_radius(model)
    level = level_of_E(model.dynamics)
    with torch.no_grad():
        model.sync_attractors()
        c = model.latent_attractors()[0]
        r = rho * torch.rand(200_000).sqrt()
        theta = 2 * math.pi * torch.rand(200_000)
        x = c + r[:, None] * torch.stack([theta.cos(), theta.sin()], -1)
        inside = model.dynamics.lyapunov(x) <= level
        dist = model.decode(x[inside]).norm(dim=-1)
    assert inside.sum() > 1000
    assert dist.max() <= radius * (1 + 1e-6)
    assert dist.max() >= 0.3 * radius


def test_sublevel_radius_needs_a_planar_convex_model():
    with pytest.raises(ValueError, match="planar"):
        sublevel_radius(build_lasa_model({"dim": 3}))


@pytest.mark.parametrize("duration", [2.5, 7.0])
def test_default_recipe_states_its_rates_per_demo_duration(duration):
    recipe = LASA_RECIPES["default"]
    config = recipe.model_config(duration)
    assert config.alpha * duration == pytest.approx(recipe.alpha_per_T)
    assert 1 / (config.s * config.alpha) == pytest.approx(recipe.level)
    train = recipe.train_solver(duration)
    assert train.step_size == pytest.approx(recipe.stride * duration / (recipe.points - 1))
    assert train.method == "euler" and config.flow_layers > 0
    # reproductions (and every checkpoint) solve the ODE by dopri5, not the training step
    assert (config.method, config.step_size) == ("dopri5", None)
    # E lies within sqrt(level / q) of the latent attractor
    assert math.sqrt(recipe.level / recipe.q) <= 0.01


def test_paper_recipe_is_the_papers_lasa_setting():
    assert LASA_RECIPES["paper"].model_config(5.0) == LasaModelConfig()
    c = LasaModelConfig()
    assert (c.alpha, c.eps, c.s, c.method, c.flow_layers) == (1e-3, 1e-5, 20.0, "dopri5", 0)
    with pytest.raises(ValueError, match="duration"):
        LASA_RECIPES["default"].model_config(0.0)
    with pytest.raises(ValueError, match="flow_layers"):
        LasaModelConfig(flow_layers=-1)


def test_each_ablation_takes_back_one_change_of_the_default():
    default = LASA_RECIPES["default"].to_dict()
    changed = {
        name: {k for k, v in r.to_dict().items() if default[k] != v} - {"variant"}
        for name, r in LASA_RECIPES.items()
    }
    assert changed["no-flow"] == {"flow_layers"}
    assert changed["ahd"] == {"objective"}
    assert changed["euler"] == {"solver"}
    assert LASA_RECIPES["euler"].model_config(4.0).step_size == pytest.approx(
        LASA_RECIPES["euler"].train_solver(4.0).step_size
    )
    paper, rates = LASA_RECIPES["paper"], LASA_RECIPES["paper-rates"]
    diff = {
        f.name
        for f in dataclasses.fields(paper)
        if getattr(paper, f.name) != getattr(rates, f.name)
    }
    assert diff == {"variant", "alpha_per_T", "level", "q"}
    for recipe in LASA_RECIPES.values():
        build_lasa_model(recipe.model_config(4.0))  # every recipe builds


def test_recipe_rejects_an_unknown_solver():
    with pytest.raises(ValueError, match="method"):
        dataclasses.replace(LASA_RECIPES["default"], solver="midpoint")


def test_fixed_steps_hop_around_an_attractor_where_the_nominal_field_does_not_vanish():
    """Why the default recipe reproduces by dopri5: with f(x*) != 0 the corrected field keeps
    f's tangential part arbitrarily close to x*. The ODE still enters E (Theorem 1), and
    dopri5 follows it there; Euler with a fixed step circles x* at a distance of order
    h |f| and never gets in (here 4-6 times its radius)."""
    from stablenode_policy import ConvexLyapunov, StableDynamics, StableNODE
    from stablenode_policy.model import SolverConfig

    torch.manual_seed(0)

    class Constant(torch.nn.Module):
        def forward(self, x):
            return torch.tensor([1.0, 0.0], dtype=x.dtype).expand_as(x)

    lyap = ConvexLyapunov(2, torch.zeros(2), (16, 16), q=1.0)
    dyn = StableDynamics(Constant(), lyap, alpha=2.0, s=1.0 / (2.5e-5 * 2.0))
    x0 = torch.tensor([[0.8, 0.5], [-0.6, 0.7]])
    t = torch.linspace(0, 10.0, 11)
    radius = math.sqrt(level_of_E(dyn) / 1.0)  # V >= |x|^2
    ends = {}
    for name, solver in {
        "euler": SolverConfig(method="euler", step_size=0.05),
        "dopri5": SolverConfig(rtol=1e-6, atol=1e-8),
    }.items():
        with torch.no_grad():
            x = StableNODE(dyn, solver=solver)(x0, t)
        ends[name] = x[:, -3:].norm(dim=-1)
    assert (ends["dopri5"] <= radius).all()
    assert (ends["euler"] > 3 * radius).all()


@pytest.mark.parametrize("hidden", [(64.5,), (True, 64), (), "64", (0, 8)])
def test_config_refuses_widths_that_are_not_positive_ints(hidden):
    with pytest.raises(ValueError, match="icnn_hidden must be a non-empty sequence"):
        LasaModelConfig(icnn_hidden=hidden)
