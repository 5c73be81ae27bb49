"""ManiSkill3 adapter on a real StackCube scene (CPU physics, lavapipe rendering)."""

import numpy as np
import pytest

from conftest import assert_input_cameras_see, assert_views_agree, surface_heights
from qsgf.data import MultiViewDataset
from qsgf.data.collect import CollectConfig, collect
from qsgf.envs import make_env
from qsgf.envs.maniskill_adapter import missing_assets, ring_poses


@pytest.fixture(scope="module")
def stack():
    env = make_env("maniskill:StackCube", width=96, height=96, views=3)
    yield env
    env.close()


def test_observation_and_names(stack):
    obs = stack.reset(seed=0)
    assert obs.rgb.shape == (3, 96, 96, 3) and obs.depth.dtype == np.float32
    objects = {o for o, _ in stack.segmentation_table.values()}
    assert {"cubeA", "cubeB", "table-workspace"} <= objects
    parts = {p for _, p in stack.segmentation_table.values()}
    assert {"panda_leftfinger", "panda_hand"} <= parts
    assert set(np.unique(obs.segmentation)) <= set(stack.segmentation_table)


def test_table_surface_is_at_zero(stack):
    heights = surface_heights(stack.reset(seed=1), stack.segmentation_table, "table-workspace")
    for v, z in enumerate(heights):
        assert (z.abs() < 0.003).float().mean() > 0.9, f"view {v}: table not at z = 0"


def test_views_agree_on_depth():
    # Four neighbouring views of the 12-view ring, 30 degrees apart (a 3-view ring's third
    # camera looks from behind the robot and shares only 14-26 % of the front views' pixels).
    env = make_env("maniskill:StackCube", width=96, height=96, views=12, ring_subset=[11, 0, 1, 2])
    try:
        assert_views_agree(env.reset(seed=2), tolerance=0.003)
    finally:
        env.close()


def test_step_and_collect(tmp_path, stack):
    rng = np.random.default_rng(0)
    stack.reset(seed=0)
    obs, reward, terminated, truncated, info = stack.step(stack.sample_action(rng))
    assert isinstance(info["success"], bool) and obs.proprio.shape == (18,)
    r = collect(CollectConfig(env="maniskill:StackCube", out=tmp_path / "s.h5", episodes=1, steps=3, width=32, height=32), progress=False)
    with MultiViewDataset(r["path"]) as ds:
        ep = ds.episode(0)
        assert ep["rgb"].shape == (4, 2, 32, 32, 3) and ep["actions"].shape == (3, 8) and ep["states"].shape[0] == 4
        assert ds.attrs["env_id"] == "maniskill:StackCube"
        assert set(np.unique(ep["segmentation"])) <= set(ds.segmentation_table)  # the table is written with the file
        assert {"cubeA", "cubeB"} <= {o for o, _ in ds.segmentation_table.values()}


def test_missing_assets_and_unsupported_tasks():
    assert missing_assets("StackCube-v1") == []
    if missing_assets("PickSingleYCB-v1"):
        with pytest.raises(RuntimeError, match="download_asset ycb"):
            make_env("maniskill:PickSingleYCB")
    with pytest.raises(ValueError, match="only in ManiSkill2"):
        make_env("maniskill:PickSingleEGAD")
    with pytest.raises(ValueError, match="unknown ManiSkill task"):
        make_env("maniskill:Juggle")


def test_ring_poses_look_at_the_workspace():
    for v in (1, 2, 12):
        poses = ring_poses(v)
        assert len(poses) == v
        for eye, target in poses:
            assert eye[2] > target[2]


def test_motion_planning_demos_replay_to_success(tmp_path):
    # One demonstration converted to pd_ee_delta_pos and one noisy replay of it: both succeed
    # when stepped, and the replay's labels are the corrective commands, not the executed noisy ones.
    cfg = CollectConfig(
        env="maniskill:StackCube", out=tmp_path / "demos.h5", episodes=1, views=0, policy="demo", demo_replays=1, action_noise=0.1
    )
    r = collect(cfg, progress=False)
    assert r["episodes"] == 2 and r["successes_new"] == 2
    with MultiViewDataset(r["path"]) as ds:
        clean, noisy = ds.episode(0), ds.episode(1)
        assert ds.attrs["policy"] == "demo" and ds.attrs["control_mode"] == "pd_ee_delta_pos"
        assert clean["actions"].shape[1] == 4 and len(clean["actions"]) > 50  # full demos, past the task's 50-step limit
        assert clean["success"].any() and noisy["success"].any()
        assert not np.allclose(clean["actions"], noisy["actions"][: len(clean["actions"])])
        assert np.abs(noisy["actions"]).max() <= 1.0
    assert not (tmp_path / "demos.h5.partial").exists()
    with pytest.raises(ValueError, match="no motion-planning solution"):
        from qsgf.data.demos import generate_maniskill_demos

        generate_maniskill_demos("TurnFaucet", 1, tmp_path)


def test_demo_options_are_checked(tmp_path):
    out = tmp_path / "d.h5"
    with pytest.raises(ValueError, match="demo_replays needs"):
        collect(CollectConfig(env="maniskill:PickCube", out=out, policy="demo", demo_replays=2), progress=False)
    with pytest.raises(ValueError, match="control_mode must be one of"):
        collect(
            CollectConfig(env="maniskill:PickCube", out=out, policy="demo", control_mode="pd_joint_delta_pos", action_noise=0.1),
            progress=False,
        )
    with pytest.raises(ValueError, match="control_mode: demonstrations convert"):
        collect(CollectConfig(env="maniskill:PickCube", out=out, policy="demo", control_mode="pd_joint_pos"), progress=False)
    with pytest.raises(ValueError, match="workers: demonstration replays are collected in one process"):
        collect(CollectConfig(env="maniskill:PickCube", out=out, policy="demo", workers=2), progress=False)
    assert not out.exists()


def test_noisy_replay_label_returns_to_the_demonstration():
    from qsgf.data.demos import Demo, noisy_replay_label

    # The demonstration at t = 1 stands at x = 0.02 and commands +0.5 (0.05 m at 0.1 m per
    # unit): it aims at x = 0.07. From x = 0.03 the label is +0.4; from x = -0.2, +2.7 clipped to 1.
    demo = Demo(0, np.array([[0.0, 0, 0, 1], [0.5, 0, 0, -1]]), {}, np.array([[0.0, 0, 0], [0.02, 0, 0], [0.07, 0, 0]]))
    np.testing.assert_allclose(noisy_replay_label(demo, 1, np.array([0.03, 0.01, 0.0]), 0.1), [0.4, -0.1, 0.0, -1.0])
    np.testing.assert_allclose(noisy_replay_label(demo, 1, np.array([-0.2, 0.0, 0.0]), 0.1), [1.0, 0.0, 0.0, -1.0])


# Each offline task's object and the least number of its pixels in each of the encoder's two
# input views (ring positions 0 and 1 of the 12-view ring at 64x64) at the first frame:
# measured 16-549 pixels (PlugCharger's charger sits in the closed gripper, so its receptacle is
# the object looked for).
TASK_OBJECTS = {
    "StackCube": "cubeA",
    "PickCube": "cube",
    "PlugCharger": "receptacle",
    "PushCube": "cube",
    "PullCube": "cube",
    "PegInsertionSide": "peg_0",
    "LiftPegUpright": "peg",
    "PokeCube": "cube",
}


@pytest.mark.parametrize("task", sorted(TASK_OBJECTS))
def test_input_cameras_see_the_task_object(task):
    assert_input_cameras_see(f"maniskill:{task}", TASK_OBJECTS[task])


def test_demo_slots_replace_rejected_demonstrations_and_survive_a_restart(tmp_path):
    from qsgf.data.collect import _DemoSlots

    slots = _DemoSlots(tmp_path / "slots.json", available=4)
    assert [slots.demo(k) for k in (0, 1)] == [0, 1]
    slots.reject(1)  # demonstration 1 fails its replay: slot 1 takes the next unused one
    assert slots.demo(1) == 2
    again = _DemoSlots(tmp_path / "slots.json", available=4)  # a resumed collection
    assert again.demo(1) == 2 and again.demo(2) == 3  # 2 is taken, so slot 2 gets the spare 3
    with pytest.raises(RuntimeError, match="ask for fewer"):
        again.demo(3)


def test_a_task_without_a_motion_planning_solution_says_what_cannot_be_made(tmp_path):
    from qsgf.data.demos import generate_maniskill_demos

    for task in ("PickSingleYCB", "OpenCabinetDrawer", "TurnFaucet"):
        with pytest.raises(ValueError, match=rf"no motion-planning solution for {task}, so no demonstrations .*--policy random"):
            generate_maniskill_demos(task, 1, tmp_path / task)
        assert not (tmp_path / task).exists()
