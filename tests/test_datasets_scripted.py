"""The messy demonstrator regime: each kind of mess changes the scripted plan as documented,
the operator mixture draws them at its stated rates, plain styles are untouched, and on the
real simulator a demo with every kind of mess at once still lifts the cube."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from stablenode_policy.cli import main as cli_main
from stablenode_policy.datasets.scripted import (
    MESS,
    OPERATORS,
    DemoStyle,
    ScriptedLiftExpert,
    plan_lift,
    sample_operator,
)

START, CUBE = np.array([-0.1, 0.0, 1.0]), np.array([0.01, -0.01, 0.83])
PLAIN = DemoStyle(approach_steps=20, hover_pause=3, descend_steps=8, close_steps=6)


def closes(gripper):
    """Indices where the gripper channel turns closed."""
    return np.flatnonzero((gripper[1:] > 0) & (gripper[:-1] < 0)) + 1


def still(waypoints):
    return int((np.linalg.norm(np.diff(waypoints, axis=0), axis=1) < 1e-12).sum())


def test_each_kind_of_mess_changes_the_plan_as_documented():
    plain, plain_grip = plan_lift(START, CUBE, PLAIN)
    assert PLAIN.mess == ()

    slow, _ = plan_lift(START, CUBE, PLAIN.__class__(**{**PLAIN.__dict__, "slowdown": 2.5}))
    moves = 20 + 8 + PLAIN.lift_steps  # the moves stretch, the holds do not
    assert len(slow) - len(plain) == round(2.5 * 20) + round(2.5 * 8) + round(2.5 * 15) - moves

    style = DemoStyle(**{**PLAIN.__dict__, "hesitations": (5, 7)})
    hesitant, _ = plan_lift(START, CUBE, style)
    assert len(hesitant) == len(plain) + 12 and still(hesitant) == still(plain) + 12
    assert style.mess == ("hesitations",)

    style = DemoStyle(**{**PLAIN.__dict__, "side_offset": 0.06})
    side, _ = plan_lift(START, CUBE, style)
    hover = CUBE + [0, 0, PLAIN.hover_height]
    # the approach ends 6 cm beside the hover point, square to the approach, then slides in
    beside = side[20]
    assert np.linalg.norm(beside - hover) == pytest.approx(0.06)
    assert np.dot(beside - hover, hover - START) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(side[30], hover, atol=1e-12)

    style = DemoStyle(**{**PLAIN.__dict__, "back_off": 0.05})
    backed, _ = plan_lift(START, CUBE, style)
    after_pause = 1 + 20 + 3  # out and back in 8 + 8 steps, then the descent
    away = np.linalg.norm(backed[after_pause : after_pause + 16] - hover, axis=1)
    assert away.max() == pytest.approx(0.05) and away[-1] == pytest.approx(0.0, abs=1e-12)
    assert backed[after_pause + 7, 2] > hover[2] + 0.03  # up, and back towards the start
    assert len(backed) == len(plain) + 16

    style = DemoStyle(**{**PLAIN.__dict__, "early_close": 0.04})
    regrasp, grip = plan_lift(START, CUBE, style)
    first, second = closes(grip)
    np.testing.assert_allclose(regrasp[first], CUBE + [0, 0, 0.04], atol=1e-12)
    np.testing.assert_allclose(regrasp[second], CUBE, atol=1e-12)
    assert np.all(grip[first : first + PLAIN.close_steps] == 1) and grip[second - 1] == -1
    assert len(closes(plain_grip)) == 1 and style.mess == ("regrasp",)


def test_operators_draw_their_mess_at_their_rates():
    rng = np.random.default_rng(0)
    rates, lengths = {}, {}
    for operator in OPERATORS:
        styles = [sample_operator(rng, operator) for _ in range(400)]
        rates[operator] = {k: np.mean([k in s.mess for s in styles]) for k in MESS}
        lengths[operator] = np.median([len(plan_lift(START, CUBE, s)[0]) for s in styles])
        for kind in MESS[1:]:  # drawn at the profile's rate (400 draws: within 0.08)
            assert rates[operator][kind] == pytest.approx(OPERATORS[operator][kind], abs=0.08)
    assert lengths["better"] < lengths["okay"] < lengths["worse"]
    assert 2 <= lengths["worse"] / lengths["better"] <= 3.5  # "three times as long"
    with pytest.raises(ValueError, match="operator must be one of"):
        sample_operator(rng, "expert")
    with pytest.raises(ValueError, match="hesitations"):
        DemoStyle(hesitations=(0,))
    with pytest.raises(ValueError, match="slowdown"):
        DemoStyle(slowdown=0.0)


@pytest.mark.sim
def test_a_demo_with_every_kind_of_mess_still_lifts_the_cube():
    from stablenode_policy.envs import LiftEnv

    style = DemoStyle(
        slowdown=2.5, hesitations=(6, 4), side_offset=-0.07, back_off=0.05, early_close=0.04
    )
    env = LiftEnv(horizon=500)
    try:
        obs, _ = env.reset(seed=3)
        expert = ScriptedLiftExpert()
        expert.reset(obs["cube_pos"], style)
        grips = []
        for _ in range(500):
            action = expert(obs)
            grips.append(action[6])
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        assert terminated and info["is_success"]
        assert len(closes(np.array(grips))) == 2  # closed on nothing, opened, closed on the cube
        assert len(grips) > 150
    finally:
        env.close()


@pytest.mark.sim
def test_collect_with_operators_records_each_demos_operator_and_style(tmp_path, capsys):
    out = tmp_path / "mh.hdf5"
    # okay and better: the slowest (worse) demos would make this test twice as long
    argv = ["collect", "--demos", "2", "--operators", "okay,better", "--out", str(out)]
    assert cli_main([*argv, "--no-progress"]) == 0
    with h5py.File(out, "r") as f:
        operators = [f[f"data/demo_{i}"].attrs["stablenode_operator"] for i in range(2)]
        style = DemoStyle(**json.loads(f["data/demo_0"].attrs["stablenode_style"]))
        env_args = json.loads(f["data"].attrs["env_args"])
    assert operators == ["okay", "better"]  # taken in turn by the attempts
    assert env_args["stablenode"]["operators"] == ["okay", "better"]
    assert env_args["stablenode"]["lift_config"]["horizon"] == 500
    assert style.slowdown >= 1.0
    assert cli_main(["collect", "--operators", "expert", "--out", str(tmp_path / "x.hdf5")]) == 2
    assert "operators must be some of better, okay, worse" in capsys.readouterr().err
