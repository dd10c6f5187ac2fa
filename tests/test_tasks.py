"""robomimic's Can and Square: the envs' contract (Gymnasium's checker, seeding, success as
robosuite's), the scripted demonstrators on the real simulator, and their demos read back by
this package's reader and by robomimic's own SequenceDataset."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from stablenode_policy.cli import main as cli_main
from stablenode_policy.envs.tasks import TASKS, TaskConfig, TaskEnv

TASK_NAMES = tuple(TASKS)
ROOT = Path(__file__).resolve().parents[1]


def test_registered_ids_use_each_tasks_horizon():
    from stablenode_policy.registration import ENV_IDS

    assert ENV_IDS["StableNODE/PickPlaceCan-v0"][1] == TASKS["can"].horizon
    assert ENV_IDS["StableNODE/NutAssemblySquare-v0"][1] == TASKS["square"].horizon
    assert TaskConfig("can").horizon == TASKS["can"].horizon


def test_every_command_offers_the_same_tasks():
    from stablenode_policy.lift.recipes import TASK_RECIPES
    from stablenode_policy.options import TASK_NAMES as OFFERED

    assert OFFERED == ("lift", *TASKS) and tuple(TASK_RECIPES) == OFFERED
    for command in (["collect"], ["evaluate"], ["train"], ["baseline", "curve"]):
        assert cli_main([*command, "--task", "pick"]) == 2  # argparse: not one of the choices


def test_a_bad_task_config_is_refused_with_its_name():
    with pytest.raises(ValueError, match="task must be one of"):
        TaskConfig("lift")
    with pytest.raises(ValueError, match="later_frames"):
        TaskConfig("can", later_frames="sometimes")
    with pytest.raises(TypeError, match="unknown TaskConfig option"):
        TaskConfig("can").replace(horizn=3)


def test_yaw_of_reads_the_heading_about_the_vertical():
    from stablenode_policy.lift.rotations import yaw_of

    half = 0.7
    assert yaw_of([0.0, 0.0, math.sin(half / 2), math.cos(half / 2)]) == pytest.approx(half)


def test_square_demonstrator_grasps_along_the_handle_and_places_it_to_the_side():
    """Round the whole circle of nut headings: the grasp heading lies along the handle inside
    the hand's reach, the carry turns the nut to a peg orientation with the handle to the side,
    the hand ends at PLACED_YAW, and the choices change at exactly two headings, half a turn
    apart."""
    from stablenode_policy.datasets.task_experts import (
        GRASP_YAW,
        PLACED_YAW,
        YAW_WINDOW,
        grasp_turn,
        placing_turn,
    )
    from stablenode_policy.lift.rotations import wrap as _wrap

    switches, previous = [], None
    for heading in np.linspace(-math.pi, math.pi, 3601)[:-1]:
        for start in (-0.05, 0.0, 0.05):  # the hand's heading at reset, world frame
            grasp = grasp_turn(heading - start)
            assert YAW_WINDOW[0] + 0.4 <= grasp <= 2.6  # where the hand was measured to grasp
            assert abs(_wrap(start + grasp - heading, math.pi)) < 1e-9  # along the handle
            turn = placing_turn(heading, grasp)
            assert abs(turn) <= math.pi - GRASP_YAW + 0.05 + 1e-9
            placed = _wrap(heading + turn, 2 * math.pi)
            assert min(abs(placed - math.pi / 2), abs(placed + math.pi / 2)) < 1e-9
            assert grasp + turn == pytest.approx(PLACED_YAW - start, abs=1e-9)
        choice = (grasp_turn(heading), placing_turn(heading, grasp_turn(heading)))
        if (
            previous is not None
            and max(abs(a - b) for a, b in zip(choice, previous, strict=True)) > 0.5
        ):
            switches.append(round(math.degrees(heading)))
        previous = choice
    edge = math.degrees(GRASP_YAW - math.pi / 2)
    assert switches == [round(edge), round(edge + 180)]


@pytest.fixture(scope="module", params=TASK_NAMES)
def task_env(request):
    import gymnasium

    env_id = {"can": "StableNODE/PickPlaceCan-v0", "square": "StableNODE/NutAssemblySquare-v0"}
    env = gymnasium.make(env_id[request.param]).unwrapped
    assert isinstance(env, TaskEnv) and env.config.task == request.param
    yield env
    env.close()


@pytest.mark.sim
def test_passes_gymnasium_env_checker(task_env):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # world coordinates
        check_env(task_env)


@pytest.mark.sim
def test_a_seeded_reset_places_the_object_again_and_seeds_differ(task_env):
    first = task_env.reset(seed=11)[0]
    again = task_env.reset(seed=11)[0]
    other = task_env.reset(seed=12)[0]
    np.testing.assert_array_equal(first["object_pos"], again["object_pos"])
    np.testing.assert_array_equal(first["agentview_image"], again["agentview_image"])
    assert not np.allclose(first["object_pos"][:2], other["object_pos"][:2])
    assert first["agentview_image"].shape == (84, 84, 3)
    assert first["object_quat"].shape == (4,)


@pytest.mark.sim
def test_the_placement_region_is_where_robosuite_puts_the_objects_centre(task_env):
    from stablenode_policy.envs.scene import seed_episode_rng
    from stablenode_policy.envs.tasks import placement_region

    low, high = placement_region(task_env.sim_env)
    key = f"{TASKS[task_env.config.task].object}_pos"
    placed = []
    for seed in range(60):  # robosuite's own resets, without rendering a frame
        seed_episode_rng(task_env.sim_env, np.random.default_rng(seed))
        placed.append(task_env.sim_env.reset()[key][:2])
    placed = np.array(placed)
    assert (placed >= low - 1e-9).all() and (placed <= high + 1e-9).all()
    # and it is no larger: the centres reach within 1 cm of each side (Can's is robosuite's
    # range less the can's radius, 2.5 cm, for the bin's walls)
    assert (placed.min(axis=0) - low < 0.01).all() and (high - placed.max(axis=0) < 0.01).all()


@pytest.mark.sim
def test_an_object_let_go_at_its_goal_is_told_from_one_dropped_on_the_way(task_env):
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.eval.success.trials import NUT_AT_PEG, _at_goal

    obs, _ = task_env.reset(seed=3)
    assert not _at_goal(task_env, obs["object_pos"])  # where it starts is not its goal
    if task_env.config.task == "square":
        goal = scene_facts("square", task_env.sim_env, obs)["peg"]
        assert _at_goal(task_env, goal + [NUT_AT_PEG - 0.002, 0, 0])  # against the peg
        assert not _at_goal(task_env, goal + [0, NUT_AT_PEG + 0.002, 0])  # beside it
    else:  # the can's own part of bin 2, and the part beside it: both over the goal bin
        goal = scene_facts("can", task_env.sim_env, obs)["target"]
        centre = np.asarray(task_env.sim_env.bin2_pos)
        assert _at_goal(task_env, goal) and _at_goal(task_env, 2 * centre - goal)
        assert not _at_goal(task_env, centre + [0, task_env.sim_env.bin_size[1], 0])


@pytest.mark.sim
def test_standing_still_never_succeeds(task_env):
    task_env.reset(seed=0)
    for _ in range(20):
        _, reward, terminated, _, info = task_env.step(np.zeros(7))
    assert (reward, terminated, info["is_success"]) == (0.0, False, False)


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_the_demonstrator_succeeds_in_the_env_as_robosuite_judges(task):
    """Seeded episodes of the scripted expert, run through the Gymnasium env (its own
    success flag is robosuite's check); the object ends where the task wants it."""
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.datasets.task_experts import EXPERTS, PhaseExpert

    env = TaskEnv(task=task)
    try:
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            expert = PhaseExpert()
            expert.reset(
                EXPERTS[task](np.random.default_rng(seed)), scene_facts(task, env.sim_env, obs)
            )
            for _ in range(env.config.horizon):
                obs, reward, terminated, truncated, _ = env.step(expert(obs))
                if terminated or truncated:
                    break
            assert terminated and reward == 1.0, f"{task} seed {seed}: phase {expert.phase}"
            if task == "can":  # in bin 2, its quadrant
                assert obs["object_pos"][1] > 0.28
            else:  # around the peg
                peg = env.sim_env.sim.data.body_xpos[env.sim_env.peg1_body_id]
                assert np.linalg.norm(obs["object_pos"][:2] - peg[:2]) < 0.03
    finally:
        env.close()


@pytest.mark.sim
def test_square_demonstrator_grasps_farther_out_along_the_handle_when_asked(tmp_path, capsys):
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.datasets.task_experts import EXPERTS, PhaseExpert, square_grasp

    site, centre = np.array([0.1, 0.254, 0.83]), np.array([0.1, 0.2, 0.8])
    np.testing.assert_allclose(square_grasp(site, centre, 0.0075), [0.1, 0.2615, 0.83])
    env = TaskEnv(task="square")

    def grasped_at(outward_m):
        """Where the hand closes on seed 1's handle: along it (outward +) and across it, m."""
        obs, _ = env.reset(seed=1)
        facts = scene_facts("square", env.sim_env, obs)
        handle, centre = facts["handle"](obs)[:2], np.array(obs["object_pos"][:2])
        u = (handle - centre) / np.linalg.norm(handle - centre)
        expert = PhaseExpert()
        expert.reset(EXPERTS["square"](np.random.default_rng(1), grasp_outward=outward_m), facts)
        hand = None
        for _ in range(env.config.horizon):
            obs, reward, terminated, truncated, _ = env.step(expert(obs))
            if expert.phase == "close" and hand is None:
                hand = np.array(obs["robot0_eef_pos"][:2]) - handle
            if terminated or truncated:
                break
        assert terminated and reward == 1.0, f"phase {expert.phase}"
        return np.array([hand @ u, hand @ (-u[1], u[0])])

    try:
        moved = grasped_at(0.0075) - grasped_at(0.0)
    finally:
        env.close()
    np.testing.assert_allclose(moved, [0.0075, 0.0], atol=0.0015)
    # the option is Square's, within the handle's free length
    out = ["--out", str(tmp_path / "x.hdf5"), "--no-progress"]
    assert cli_main(["collect", "--task", "can", "--grasp-outward", "5", *out]) == 2
    assert "--grasp-outward: Square's option, not can's" in capsys.readouterr().err
    assert cli_main(["collect", "--task", "square", "--grasp-outward", "30", *out]) == 2
    err = capsys.readouterr().err
    assert "--grasp-outward must be in [-10, 25] mm" in err and "got 30" in err
    assert not (tmp_path / "x.hdf5").exists()


def _collect_one(once, task, *extra):
    """One demo of the task, collected once per test run (the files are only read)."""

    def collect(folder):
        argv = ["collect", "--task", task, "--demos", "1", *extra]
        assert cli_main([*argv, "--out", str(folder / f"{task}.hdf5"), "--no-progress"]) == 0

    return once(f"{task}_demo", collect) / f"{task}.hdf5"


@pytest.fixture(scope="module")
def can_file(once):
    return _collect_one(once, "can", "--wrist-camera")


@pytest.fixture(scope="module")
def square_file(once):
    return _collect_one(once, "square")


@pytest.mark.sim
@pytest.mark.slow
def test_collected_can_demos_read_back_by_both_readers(can_file):
    from stablenode_policy.baselines.bc_rnn import robomimic_modules
    from stablenode_policy.datasets import load_demos

    demos = load_demos(can_file)
    assert len(demos) == 1 and demos.env_args["env_name"] == "PickPlaceCan"
    assert demos.env_args["stablenode"]["task"] == "can"
    with h5py.File(can_file, "r") as f:
        obs = f["data/demo_0/obs"]
        assert obs["object"].shape[1] == 14  # robosuite's object-state, robomimic's "object"
        # its first row is the reset scene's, the can seen from the hand (in the hand's frame)
        # included: as far from the hand as the can's and the hand's positions say
        first = obs["object"][0]
        reach = np.linalg.norm(first[7:10] - obs["robot0_eef_pos"][0])
        assert np.linalg.norm(first[:3]) == pytest.approx(reach, abs=2e-3) and reach > 0.05
        np.testing.assert_array_equal(demos.first_frames[0], obs["agentview_image"][0])
        # the demo ends in success, held: robosuite's check on its last recorded state
        assert f["data/demo_0/rewards"][-1] == 1.0
    rm = robomimic_modules()
    from robomimic.utils.dataset import SequenceDataset

    keys = ("robot0_eef_pos", "object", "agentview_image", "robot0_eye_in_hand_image")
    rm["ObsUtils"].initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": list(keys[:2]), "rgb": list(keys[2:])}}
    )
    dataset = SequenceDataset(
        hdf5_path=str(can_file),
        obs_keys=keys,
        dataset_keys=("actions",),
        seq_length=10,
        hdf5_cache_mode="low_dim",
    )
    item = dataset[5]
    assert item["actions"].shape == (10, 7)
    assert item["obs"]["object"].shape == (10, 14)


def test_lift_options_are_refused_for_another_task(tmp_path):
    argv = ["collect", "--task", "square", "--rect", "0.05", "0.05"]
    assert cli_main([*argv, "--out", str(tmp_path / "s.hdf5")]) == 2


def test_a_failed_task_trial_is_classified_by_the_objects_heights_the_grasp_and_its_end():
    from stablenode_policy.eval.success.trials import _task_failure

    def failure(heights, held=False, at_goal=False):
        return _task_failure(heights, held=held, at_goal=at_goal)

    assert failure([0.83, 0.835, 0.84, 0.83]) == "missed grasp"
    assert failure([0.83, 0.835, 0.84, 0.84], held=True) == "missed grasp"  # not lifted
    assert failure([0.83, 0.835, 0.84, 0.84], at_goal=True) == "missed grasp"
    assert failure([0.83, 0.95, 1.0, 0.99], held=True) == "not released"
    assert failure([0.83, 0.95, 1.0, 0.85]) == "dropped"  # let go on the way
    assert failure([0.83, 0.95, 1.0, 0.85], at_goal=True) == "misplaced"
    # released on top of the peg, off the table: misplaced, not held
    assert failure([0.83, 0.95, 1.0, 0.93], at_goal=True) == "misplaced"
    # Square's nut starts 6 cm up and lands at 0.83 m: a lift to 0.88 m is a lift from the
    # table, and a nut that fell back to it was dropped, not missed
    assert failure([0.89, 0.8281, 0.83, 0.835]) == "missed grasp"
    assert failure([0.89, 0.8281, 0.83, 0.88, 0.83]) == "dropped"


def test_square_plans_are_measured_against_the_handle_where_the_nut_has_landed():
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.eval.success.plan_errors import task_errors

    (record,) = task_errors("checkpoints/square200_image.pt", "square", trials=1, seed=3)
    env = TaskEnv(task="square")
    try:
        obs, _ = env.reset(seed=3)
        handle = scene_facts("square", env.sim_env, obs)["handle"]
        dropped_from = handle(obs).copy()
        for _ in range(10):  # half a second of control steps, as a rollout's first ones
            obs, *_ = env.step(np.zeros(7))
        landed = handle(obs)
    finally:
        env.close()
    # robosuite drops the nut 6 cm; the demonstrator (grasp_outward 0 here) reads the live site
    assert dropped_from[2] - landed[2] > 0.05
    np.testing.assert_allclose(record["cube"], landed, atol=1e-3)


@pytest.mark.sim
def test_the_grasp_test_sees_the_nut_in_the_closed_hand_only():
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.datasets.task_experts import EXPERTS, PhaseExpert
    from stablenode_policy.eval.success.trials import _held

    env = TaskEnv(task="square")
    try:
        obs, _ = env.reset(seed=1)
        expert = PhaseExpert()
        facts = scene_facts("square", env.sim_env, obs)
        expert.reset(EXPERTS["square"](np.random.default_rng(1)), facts)
        assert not _held(env)
        seen = []
        for _ in range(env.config.horizon):
            obs, *_ = env.step(expert(obs))
            seen.append((expert.phase, _held(env)))
            if expert.phase not in ("turn", "approach", "descend", "close", "lift"):
                break  # carrying it: the phases after the lift
    finally:
        env.close()
    phases = [phase for phase, _ in seen]
    assert "lift" in phases, phases
    assert all(held for phase, held in seen if phase == "lift")  # lifted in the closed hand
    assert not any(held for phase, held in seen[:5])  # the open hand above it


@pytest.mark.sim
@pytest.mark.slow
def test_evaluate_runs_a_tasks_expert_and_blind_policy_and_resumes(tmp_path, capsys):
    from stablenode_policy.eval.success.evaluate import load_records

    out = tmp_path / "square"
    argv = ["evaluate", "--task", "square", "--trials", "1", "--workers", "1", "--out", str(out)]
    assert cli_main([*argv, "--no-progress"]) == 0
    expert = load_records(out / "expert" / "trials.jsonl")
    blind = load_records(out / "blind" / "trials.jsonl")
    assert [r["success"] for r in expert] == [True]
    assert [r["object"] for r in expert] == [r["object"] for r in blind]  # the same trials
    assert all(not r["success"] and r["failure"] for r in blind)  # it never sees the nut
    # each record says where the nut ended: the expert's around its peg
    peg = np.array([0.23, 0.1])  # robosuite's pegs_arena.xml
    assert np.linalg.norm(np.array(expert[0]["object_end"][:2]) - peg) < 0.03
    assert all(len(r["object_end"]) == 3 for r in blind)
    assert "blind's failures" in (out / "summary.md").read_text()
    # where the hand was when it closed: the expert on the handle site (it aims there, on
    # the handle's height), the blind hand where the placement region's centre put it
    grasp = expert[0]["grasp"]
    hand, site = np.array(grasp["hand"]), np.array(grasp["target"])
    assert np.linalg.norm(hand[:2] - site[:2]) < 0.003 and abs(hand[2] - site[2]) < 0.01
    assert np.linalg.norm(site[:2] - np.array(grasp["object"][:2])) == pytest.approx(
        0.054, abs=1e-3
    )
    assert 0 < grasp["step"] < expert[0]["steps"]
    blind_grasp = blind[0]["grasp"]
    assert np.linalg.norm(np.subtract(blind_grasp["hand"], blind_grasp["target"])[:2]) > 0.01
    stamp = (out / "expert" / "trials.jsonl").stat().st_mtime_ns
    assert cli_main([*argv, "--no-progress"]) == 0  # resumed: nothing left to run
    assert (out / "expert" / "trials.jsonl").stat().st_mtime_ns == stamp
    # a Lift checkpoint does not run on Square: refused, with a message
    lift = "checkpoints/lift120_image.pt"
    assert cli_main([*argv, "--policy", "checkpoint", "--checkpoint", lift]) == 2
    assert "not --task square's NutAssemblySquare" in capsys.readouterr().err


TINY = ["--hidden", "16", "16", "--icnn-hidden", "8", "--flow-hidden", "16",
        "--channels", "8", "8", "8", "8", "--batch-size", "1", "--no-progress"]  # fmt: skip


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_a_tiny_task_model_trains_plans_to_its_goal_and_runs_a_trial(
    task, can_file, square_file, tmp_path, capsys
):
    import torch

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.datasets import load_demos, load_headings
    from stablenode_policy.encoders import images_to_tensor
    from stablenode_policy.eval.success.evaluate import load_records
    from stablenode_policy.lift.model import restore_lift_model

    data = {"can": can_file, "square": square_file}[task]
    out = tmp_path / "model"
    argv = ["train", "--task", task, "--dataset", str(data), "--out", str(out), *TINY]
    # two synthetic demos, the object moved (the recipes make 1000)
    assert cli_main([*argv, "--steps", "3", "--augment", "2"]) == 0
    capsys.readouterr()
    assert cli_main([*argv, "--steps", "3", "--augment", "2", "--resume"]) == 0  # finished
    assert "already trained for 3 steps" in capsys.readouterr().out
    ckpt = load_checkpoint(out / "model.pt", kind="lift")
    assert ckpt["dataset"]["augment"] == 2 and ckpt["dataset"]["demos"] == 1
    model, config, norm = restore_lift_model(ckpt)
    demo = load_demos(data)
    # one attractor: where the demo ends, the gripper as there (Can: released; Square: the
    # nut still held, around the peg); the hand held level
    (goal,) = config.goals
    np.testing.assert_allclose(goal[:3], demo.eef_pos[0][-1], atol=1e-4)
    assert goal[3] == {"can": -1.0, "square": 1.0}[task]
    assert config.level and config.gripper == "learned"
    assert ckpt["dataset"]["task"] == task and ckpt["model_config"]["context_dims"] == 4
    # Square's model has the heading channel, its goal the demo's last heading
    assert config.yaw == (task == "square") and config.dim == 7 + config.yaw
    if task == "square":
        (heading,) = load_headings(data, demo.names)
        assert goal[4] == pytest.approx(heading[-1], abs=1e-4) and abs(heading[-1]) > 0.1
    # a long plan from the demo's frame ends in Theorem 1's set E = {V <= 1 / (s alpha)}
    # around it, a few centimetres across for this untrained field
    with torch.no_grad():
        x = model.integrate(model.encode(images_to_tensor(demo.first_frames[:1])),
                            torch.linspace(0, 60, 7))  # fmt: skip
        V_end = float(model.dynamics.lyapunov(x[:, -1]))
        end = norm.positions(model.decode(x)[0, -1, : config.dim].double().numpy())
    assert V_end <= 1 / (config.s * config.alpha) * (1 + 1e-4)
    assert np.linalg.norm(end - np.array(goal[:3])) < 0.1
    # Theorem 1's certificate holds for it (any weights): verify passes, the heading included
    small = ["--samples", "40", "--grid", "2", "--no-progress", "--out", str(tmp_path / "v")]
    assert cli_main(["verify", "--checkpoint", str(out / "model.pt"), *small]) == 0
    # its fit to its own demo: the closing point against the demo's grasp (and the heading)
    from stablenode_policy.eval.success import plan_errors

    capsys.readouterr()
    assert plan_errors.main(["--checkpoint", str(out / "model.pt"), "--dataset", str(data)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("1 plans: lateral error") and "against the demo's grasp" in printed
    assert ("heading at the closing point" in printed) == (task == "square")
    # and on the task's own scenes, against where the demonstrator grasps there
    errors = tmp_path / "errors.jsonl"
    scenes = ["--checkpoint", str(out / "model.pt"), "--task", task, "--trials", "2"]
    assert plan_errors.main([*scenes, "--seed", "7", "--out", str(errors)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("2 plans: lateral error") and "the demonstrator's grasp" in printed
    records = [json.loads(line) for line in errors.read_text().splitlines()]
    assert [r["seed"] for r in records] == [7, 8]
    assert all(("heading_deg" in r) == (task == "square") for r in records)
    # Square's closing points split along the handle and across it
    assert all(("along_mm" in r) == (task == "square") for r in records)
    for r in records if task == "square" else ():
        assert math.hypot(r["along_mm"], r["across_mm"]) == pytest.approx(r["lateral_mm"], abs=0.02)
    assert all(0 <= r.get("heading_deg", 0) <= 90 for r in records)  # modulo half a turn
    other = {"can": "square", "square": "can"}[task]
    with pytest.raises(ValueError, match="not --task"):
        plan_errors.main(["--checkpoint", str(out / "model.pt"), "--task", other])
    # evaluate runs it on the task's trials (one here), and refuses another task's recipe
    trials = tmp_path / "eval"
    run = ["evaluate", "--task", task, "--policy", "checkpoint", "--checkpoint",
           str(out / "model.pt"), "--trials", "1", "--workers", "1"]  # fmt: skip
    run += ["--horizon", "60", "--out", str(trials)]
    assert cli_main([*run, "--no-progress"]) == 0
    (record,) = load_records(trials / "checkpoint" / "trials.jsonl")
    assert record["steps"] > 0 and record["error"] is None and len(record["planned"]) > 1
    assert cli_main([*argv, "--recipe", "image", "--force"]) == 2
    assert f"--recipe image trains lift, not --task {task}" in capsys.readouterr().err
    assert cli_main([*argv, "--augment-rect", "0.05", "0.05", "--force"]) == 2
    assert f"--augment-rect: Lift's options, not --task {task}'s" in capsys.readouterr().err


@pytest.mark.sim
@pytest.mark.slow
def test_a_square_model_trains_on_later_frames_and_replans_from_live_ones(square_file, tmp_path):
    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.datasets import load_demos, load_headings
    from stablenode_policy.datasets.training_data import task_training_data
    from stablenode_policy.eval.success.evaluate import load_records
    from stablenode_policy.lift.targets import replan_starts

    demo = load_demos(square_file)
    (heading,) = load_headings(square_file, demo.names)
    data = task_training_data(square_file, "square", replan_every=10)
    starts = replan_starts(demo.gripper[0], 10)[1:]  # the first frame's pair is the demo itself
    assert len(starts) >= 3 and data.whole == 1 and len(data.frames) == 1 + len(starts)
    with h5py.File(square_file, "r") as f:
        stored = f["data/demo_0/obs/agentview_image"]
        for j, k in enumerate(starts, 1):  # each pair: the frame at k and the rest from k
            np.testing.assert_array_equal(data.frames[j], stored[k])
            np.testing.assert_array_equal(data.eef_pos[j], demo.eef_pos[0][k:])
            # the heading still from the demo's first step: the orientation the policy holds
            np.testing.assert_array_equal(data.yaw[j], heading[k:])
            T = len(demo.eef_pos[0])
            assert data.shares[j] == pytest.approx((T - 1 - k) / (T - 1))
    assert max(demo.gripper[0][: starts[-1] + 1]) < 0  # all before the grasp closes
    out = tmp_path / "model"
    argv = ["train", "--task", "square", "--dataset", str(square_file), "--out", str(out)]
    assert cli_main([*argv, *TINY, "--steps", "2", "--augment", "2", "--replan-every", "10"]) == 0
    ckpt = load_checkpoint(out / "model.pt", kind="lift")  # two synthetic demos, then the pairs
    assert ckpt["dataset"]["replan_every"] == 10 and ckpt["dataset"]["pairs"] == 3 + len(starts)
    # evaluate re-plans it from live frames, rendered every 5 steps
    trials = tmp_path / "eval"
    run = ["evaluate", "--task", "square", "--policy", "checkpoint", "--checkpoint",
           str(out / "model.pt"), "--trials", "1", "--workers", "1", "--horizon", "30"]  # fmt: skip
    assert cli_main([*run, "--replan", "5", "--out", str(trials), "--no-progress"]) == 0
    settings = json.loads((trials / "checkpoint" / "run.json").read_text())
    assert settings["task_config"]["later_frames"] == "live"
    assert settings["task_config"]["frame_every"] == 5 and settings["replan"] == 5
    (record,) = load_records(trials / "checkpoint" / "trials.jsonl")
    assert record["error"] is None and record["plans"] >= 1 + record["replans"]
    # an untrained model's plans wander: some re-plan must have been made after the first
    assert record["plans"] > 1


@pytest.mark.sim
@pytest.mark.slow
def test_robomimics_bc_rnn_trains_on_can_demos_and_runs_on_can_trials(can_file, tmp_path, capsys):
    from stablenode_policy.baselines.bc_rnn import train_bc_rnn
    from stablenode_policy.eval.success.evaluate import load_records

    run = tmp_path / "bc"
    train_bc_rnn(can_file, run, "image", steps=2, log_steps=2, save_minutes=1e-9)
    (checkpoint,) = sorted(run.glob("models/*.pth"))[-1:]
    # its curve beside the shipped Can checkpoint's, on the same (shortened) Can trials: each
    # point is `stablenode evaluate --task can --checkpoint FILE.pth`'s records
    curve = ["baseline", "curve", "--task", "can", "--run", str(run), "--trials", "1"]
    curve += ["--stablenode", str(ROOT / "checkpoints" / "can200_image.pt"), "--horizon", "8"]
    assert cli_main([*curve, "--out", str(tmp_path / "curve")]) == 0
    made = json.loads((tmp_path / "curve" / "curve.json").read_text())
    assert made["task"] == "can" and len(made["stablenode"]) == 1
    (point,) = made["peers"]["bc"]["points"]
    assert point["trials"] == 1 and point["errors"] == 0 and point["cpu_s"] > 0
    assert "median steps to success" in (tmp_path / "curve" / "curve.md").read_text()
    assert (tmp_path / "curve" / "curve.png").stat().st_size > 0
    out = tmp_path / "curve" / "bc" / checkpoint.stem
    spec = json.loads((out / "checkpoint" / "run.json").read_text())
    assert spec["agent"] == "robomimic" and spec["task_config"]["task"] == "can"
    (record,) = load_records(out / "checkpoint" / "trials.jsonl")
    assert record["error"] is None and record["steps"] == 8 and record["policy_ms"] > 0
    path = np.array(record["executed"])  # closed loop: the hand moves as the agent acts
    assert path.shape == (9, 3) and np.abs(path[-1] - path[0]).max() > 1e-4
    # a Can agent is refused on Square's trials, and StableNODE's options are refused by name
    argv = ["evaluate", "--task", "can", "--checkpoint", str(checkpoint), "--policy", "checkpoint"]
    argv += ["--trials", "1", "--workers", "1", "--horizon", "8", "--no-progress"]
    assert cli_main([*argv, "--task", "square", "--out", str(tmp_path / "sq")]) == 2
    assert "not --task square's" in capsys.readouterr().err
    assert cli_main([*argv, "--replan", "5", "--out", str(tmp_path / "r")]) == 2
    assert "closed-loop agent" in capsys.readouterr().err
    assert cli_main([*curve, "--task", "square", "--out", str(tmp_path / "c2")]) == 2


@pytest.mark.sim
@pytest.mark.slow
def test_a_synthetic_demo_moves_the_object_in_its_frame_and_bends_the_path_to_it(can_file):
    from stablenode_policy.datasets import load_demos
    from stablenode_policy.datasets.augment_tasks import task_augment
    from stablenode_policy.lift.targets import approach_end, bend_weights

    demo = load_demos(can_file)
    pos, grip = demo.eef_pos[0], demo.gripper[0]
    with h5py.File(can_file, "r") as f:
        state = f["data/demo_0/states"][0]
        can = f["data/demo_0/obs/object"][1, 7:10]  # robosuite's Can_pos
    w = bend_weights(pos, grip)
    grasp = approach_end(grip, pos[:, 2])
    # the start and the placement are the demo's own; the grasp moves with the object
    assert w[0] == 0 and w[grasp] == 1 and w[-1] == 0 and np.all((w >= 0) & (w <= 1))
    made = task_augment("can", [state], [pos], [grip], 3, seed=0)
    assert made["frames"].shape == (3, 84, 84, 3) and list(made["source"]) == [0, 0, 0]
    for path, xy, frame in zip(made["eef_pos"], made["objects"], made["frames"], strict=True):
        np.testing.assert_allclose(path[grasp, :2] - xy, pos[grasp, :2] - can[:2], atol=2e-3)
        np.testing.assert_allclose(path[[0, -1]], pos[[0, -1]])
        np.testing.assert_allclose(path[:, 2], pos[:, 2])  # heights, the descent: unchanged
        # the can is drawn elsewhere: the frames differ where it was and where it is now
        assert np.abs(frame.astype(int) - demo.first_frames[0]).sum(axis=-1).max() > 100
    assert np.ptp(made["objects"], axis=0).min() > 0.01  # drawn over the placement region


@pytest.mark.sim
@pytest.mark.slow
def test_a_synthetic_square_demo_turns_the_nut_and_the_grasp_and_heading_with_it(square_file):
    from stablenode_policy.datasets import load_demos, load_headings
    from stablenode_policy.datasets.augment_tasks import TURN, task_augment
    from stablenode_policy.envs.tasks import TaskConfig, make_task_env
    from stablenode_policy.lift.targets import approach_end, bend_weights

    demo = load_demos(square_file)
    pos, grip = demo.eef_pos[0], demo.gripper[0]
    (heading,) = load_headings(square_file, demo.names)
    with h5py.File(square_file, "r") as f:
        state = f["data/demo_0/states"][0]
    made = task_augment("square", [state], [pos], [grip], 6, seed=0, yaw=[heading])
    grasp, w = approach_end(grip, pos[:, 2]), bend_weights(pos, grip)
    turns = made["turns"]
    assert np.all(np.abs(turns) <= TURN) and np.count_nonzero(turns) >= 4
    sim_env = make_task_env(TaskConfig("square"))
    sim_env.reset()
    sim_env.sim.set_state_from_flattened(state)
    sim_env.sim.forward()
    centre = np.array(sim_env.sim.data.get_joint_qpos("SquareNut_joint0")[:2])
    sim_env.close()
    arm = pos[grasp, :2] - centre  # the grasp point from the nut's centre in the demo
    for path, yaw, xy, turn, frame in zip(
        made["eef_pos"], made["yaw"], made["objects"], turns, made["frames"], strict=True
    ):
        # the grasp point turned with the nut about its centre, now at xy; the heading bent
        # by the same turn, from none at the start to none where the carry arrives
        c, s = np.cos(turn), np.sin(turn)
        np.testing.assert_allclose(path[grasp, :2], xy + [[c, -s], [s, c]] @ arm, atol=1e-9)
        np.testing.assert_allclose(yaw, heading + w * turn)
        np.testing.assert_allclose(path[[0, -1]], pos[[0, -1]])
        np.testing.assert_allclose(yaw[[0, -1]], heading[[0, -1]])
        assert np.abs(frame.astype(int) - demo.first_frames[0]).sum(axis=-1).max() > 100


def test_a_square_summary_counts_success_by_the_nuts_heading(tmp_path):
    """Trial records with a heading each: the bins count them where their heading lies (the
    bin edges included, -180 and +180 the same heading), the table and figure are written."""
    import json

    from stablenode_policy.eval.success.report import heading_bins, summarize

    degrees = [-180, -179, -150.5, -1, 0, 29.9, 30, 90, 179.9, 180]
    success = [1, 0, 1, 1, 0, 1, 1, 0, 1, 1]
    records = [
        {"trial": i, "seed": i, "object": [0, 0, 0.9], "object_yaw": math.radians(a)}
        | {"success": bool(s), "steps": 100, "failure": None if s else "missed grasp"}
        for i, (a, s) in enumerate(zip(degrees, success, strict=True))
    ]
    bins = heading_bins(records)
    assert len(bins) == 12 and sum(n for _, n in bins) == len(records)
    assert bins[0] == [3, 4]  # -180, -179, -150.5 and +180
    assert bins[5] == [1, 1] and bins[6] == [1, 2] and bins[7] == [1, 1] and bins[9] == [0, 1]
    (tmp_path / "checkpoint").mkdir()
    lines = "".join(json.dumps(r) + "\n" for r in records)
    (tmp_path / "checkpoint" / "trials.jsonl").write_text(lines)
    rows = summarize(tmp_path, ["checkpoint"], len(records), by_heading=True)
    assert rows["checkpoint"]["by_heading"] == bins
    assert "| checkpoint | 3/4 | 0/0 |" in (tmp_path / "summary.md").read_text()
    assert (tmp_path / "success_by_heading.png").stat().st_size > 0
    assert "by_heading" not in summarize(tmp_path, ["checkpoint"], len(records))["checkpoint"]
