"""robosuite adapter on a real Lift scene: metric depth and camera poses agree across views,
and small collections write, describe and resume datasets."""

import signal
import subprocess
import sys
import time
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from conftest import assert_views_agree, surface_heights
from qsgf.data import MultiViewDataset
from qsgf.envs import make_env


@pytest.fixture(scope="module")
def lift():
    env = make_env("robosuite:Lift", width=96, height=96)
    yield env
    env.close()


def test_observation_layout(lift):
    obs = lift.reset(seed=1)
    assert obs.rgb.shape == (2, 96, 96, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.dtype == np.float32 and obs.segmentation.dtype == np.int32
    assert set(np.unique(obs.segmentation)) <= set(lift.segmentation_table)
    objects = {lift.segmentation_table[i][0] for i in np.unique(obs.segmentation)}
    assert {"cube", "table"} <= objects
    # Gripper fingers and arm links are separate parts.
    parts = {p for _, p in lift.segmentation_table.values()}
    assert any("finger" in p for p in parts) and any("link" in p for p in parts)
    with pytest.raises(ValueError, match="action must have shape"):
        lift.step(np.zeros(3))


def test_every_process_builds_the_same_scene_and_episode():
    """robosuite draws Lift's cube size when it builds the model: two processes must build the
    same cube and, from the same reset seed and actions, step through the same states."""
    script = (
        "import numpy as np\n"
        "from qsgf.envs import make_env\n"
        "env = make_env('robosuite:Lift', views=0)\n"
        "m = env._env.sim.model\n"
        "sizes = [m.geom_size[g].tolist() for g in range(m.ngeom) if m.geom_id2name(g) == 'cube_g0']\n"
        "obs = env.reset(seed=11)\n"
        "for a in np.random.default_rng(0).uniform(-1, 1, (20, env.action_dim)):\n"
        "    obs, *_ = env.step(a)\n"
        "print(repr((sizes, obs.extras['object'].tolist(), obs.proprio.tolist())))\n"
    )
    runs = [subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    first, second = (r.stdout.strip().splitlines()[-1] for r in runs)
    assert first == second


def test_can_object_state_holds_the_can_in_the_gripper_frame_from_the_first_step():
    """robomimic's Can `object` = [can in the eef frame (pos, quat), can pos, can quat]: the
    relative position must equal R_eef^T (p_can - p_eef) from the absolute poses, at reset (where
    robosuite's own reset observation has zeros) and after every step."""
    from scipy.spatial.transform import Rotation

    env = make_env("robosuite:Can", views=0)
    try:
        obs = env.reset(seed=3)
        for t in range(4):
            obj, eef_pos, eef_quat = obs.extras["object"], obs.proprio[0:3], obs.proprio[3:7]
            expected = Rotation.from_quat(eef_quat).inv().apply(obj[7:10] - eef_pos)
            np.testing.assert_allclose(obj[0:3], expected, atol=1e-6, err_msg=f"step {t}")
            obs, *_ = env.step(np.r_[0.6, -0.4, 0.5, np.zeros(env.action_dim - 3)])
    finally:
        env.close()


def test_table_top_unprojects_to_its_height(lift):
    for v, z in enumerate(surface_heights(lift.reset(seed=2), lift.segmentation_table, "table")):
        # Lift's table top is at z = 0.8 m; the legs are below it.
        near_top = ((z - 0.8).abs() < 0.004).float().mean().item()
        assert near_top > 0.5, f"view {v}: only {near_top:.0%} of table pixels at 0.8 m"


def test_views_agree_on_depth(lift):
    assert_views_agree(lift.reset(seed=3), tolerance=0.002)


def test_a_seed_reproduces_the_episode_start(lift):
    """Object placement and the arm's initial joint noise come from robosuite's own generator."""
    first, other, again = lift.reset(seed=5), lift.reset(seed=6), lift.reset(seed=5)
    np.testing.assert_array_equal(first.proprio, again.proprio)
    np.testing.assert_array_equal(first.rgb, again.rgb)
    assert not np.array_equal(first.proprio, other.proprio)


def run_cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "qsgf.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_collect_info_and_resume_after_kill(tmp_path):
    out = tmp_path / "lift.h5"
    args = ["collect", "--env", "robosuite:Lift", "--episodes", "3", "--steps", "4", "--size", "32", "--out", str(out), "--quiet"]
    proc = run_cli(*args)
    partial = tmp_path / "lift.h5.partial"
    deadline = time.time() + 120
    while time.time() < deadline and not list(partial.glob("ep_*.npz")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = sorted(p.name for p in partial.glob("ep_*.npz"))
    assert kept and not out.exists()
    proc = run_cli(*args)
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, text
    assert f"{len(kept)} kept from an interrupted run" in text
    with MultiViewDataset(out) as ds:
        assert len(ds) == 3
        ep = ds.episode(2)
        assert ep["rgb"].shape == (5, 2, 32, 32, 3) and ep["actions"].shape == (4, 7) and ep["states"].shape[0] == 5
    info = run_cli("dataset", "info", str(out), "--png")
    text, _ = info.communicate(timeout=120)
    assert info.returncode == 0 and "3 episodes, 12 steps" in text, text
    assert (tmp_path / "lift.png").exists()
    again = run_cli(*args)
    text, _ = again.communicate(timeout=120)
    assert again.returncode == 2 and "--overwrite" in text


def test_unknown_envs_are_named():
    with pytest.raises(ValueError, match="unknown env id"):
        make_env("bullet:Lift")
    with pytest.raises(ValueError, match="unknown robosuite task 'Stack'"):
        make_env("robosuite:Stack")


def test_scripted_lift_demonstrations_succeed(tmp_path):
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.scripted import make_policy

    r = collect(
        CollectConfig(env="robosuite:Lift", out=tmp_path / "demo.h5", episodes=2, steps=80, width=32, height=32, policy="scripted"),
        progress=False,
    )
    assert r["successes_new"] == 2
    with MultiViewDataset(r["path"]) as ds:
        for i in range(2):
            ep = ds.episode(i)
            assert ep["success"][-1] and not ep["success"][:-1].any() and len(ep["actions"]) < 60
    with pytest.raises(ValueError, match="no scripted policy for maniskill:StackCube"):
        make_policy(SimpleNamespace(env_id="maniskill:StackCube"))


def test_lift_demonstrations_never_rest_before_success(tmp_path):
    """A resting point of the demonstrator (gripper still, fingers still) is a resting point of
    any policy fitted to it: in a noise-free Lift demonstration no two steps in a row leave the
    gripper still (translation command < 0.1) with its fingers still (their gap not shrinking;
    one such step is the demonstrator seeing that the fingers have stopped)."""
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.scripted import CanPolicy, LiftPolicy, noisy_dims

    r = collect(
        CollectConfig(env="robosuite:Lift", out=tmp_path / "demo.h5", episodes=3, steps=80, views=0, policy="scripted"), progress=False
    )
    with MultiViewDataset(r["path"]) as ds:
        for i in range(3):
            ep = ds.episode(i)
            gap = ep["proprio"][:, 7] - ep["proprio"][:, 8]
            moving = np.linalg.norm(ep["actions"][:, :3], axis=1) >= 0.1
            closing = gap[:-1] - gap[1:] > 2e-4
            rest = ~(moving | closing)
            assert not (rest[1:] & rest[:-1]).any(), f"episode {i}: rests at steps {np.flatnonzero(rest)}"
    assert noisy_dims(LiftPolicy(), 7) == [0, 1, 2, 3, 4, 5]  # it corrects its rotation: noise may perturb it
    assert noisy_dims(CanPolicy([0.0, 0.0, 0.0]), 7) == [0, 1, 2]


@pytest.mark.parametrize(
    "task, steps, object_key, beside, commands",
    [("Lift", 120, "cube_pos", 0.015, 4), ("Can", 300, "Can_pos", 0.04, 5)],  # commands: closed, open, closed (and Can's release)
)
def test_recoveries_miss_the_first_grasp_and_then_succeed(tmp_path, task, steps, object_key, beside, commands):
    """With recoveries = 1 every episode first closes the fingers on nothing beside the object
    (Lift's cube, Can's can: 45-60 mm from its centre, where the image policies miss), opens
    them while rising, and then grasps and succeeds: the gripper command goes closed, open,
    closed, and at the first closing the fingers shut (gap < 2 cm) with the object beside them."""
    from qsgf.data.collect import CollectConfig, collect

    config = CollectConfig(
        env=f"robosuite:{task}", out=tmp_path / "rec.h5", episodes=3, steps=steps, views=0, policy="scripted", recoveries=1.0
    )
    r = collect(config, progress=False)
    assert r["successes_new"] == 3
    with MultiViewDataset(r["path"]) as ds:
        assert ds.attrs["recoveries"] == 1.0
        names = [name for name, _ in ds.attrs["object_layout"]]
        start = sum(length for name, length in ds.attrs["object_layout"][: names.index(object_key)])
        for i in range(3):
            ep = ds.episode(i)
            grip = ep["actions"][:, 6]
            changes = np.flatnonzero(np.diff(grip) != 0)
            assert grip[0] == -1 and len(changes) == commands - 1, f"episode {i}: gripper commands change at {changes}"
            reopened = changes[1] + 1  # the first step commanding open again
            gap = ep["proprio"][:, 7] - ep["proprio"][:, 8]
            assert gap[reopened] < 0.02, f"episode {i}: the first grasp held something (gap {gap[reopened]:.3f})"
            eef, obj = ep["proprio"][:, :3], ep["object"][:, start : start + 3]  # robot0_eef_pos, the object's position
            assert np.linalg.norm((eef - obj)[changes[0] + 1, :2]) > beside  # closed beside the object
            assert ep["success"][-1] and not ep["success"][:-1].any()
    with pytest.raises(ValueError, match="recoveries must be a fraction"):
        collect(CollectConfig(env="robosuite:Lift", out=tmp_path / "x.h5", policy="scripted", recoveries=1.5), progress=False)
    with pytest.raises(ValueError, match="recoveries needs policy 'scripted'"):
        collect(CollectConfig(env="robosuite:Lift", out=tmp_path / "x.h5", policy="random", recoveries=0.5), progress=False)
    with pytest.raises(ValueError, match="does not recover"):
        collect(CollectConfig(env="robosuite:Square", out=tmp_path / "x.h5", views=0, policy="scripted", recoveries=0.5), progress=False)
    assert not (tmp_path / "x.h5").exists()


def test_collection_in_workers_writes_the_episodes_of_one_process(tmp_path):
    """`workers = 2` rolls the episodes in two processes, each with its own simulator, and the
    file holds what one process writes: every array of every episode equal, in order (noisy
    scripted episodes with recoveries, which draw from their seeds, and camera images). A
    worker's failure is raised in one line naming it, and its finished episodes stay for the
    resumed run."""
    from qsgf.data.collect import CollectConfig, collect

    one = CollectConfig(
        env="robosuite:Lift", out=tmp_path / "one.h5", episodes=3, steps=120, width=24, height=24, policy="scripted",
        action_noise=0.1, recoveries=0.5, seed=3,
    )  # fmt: skip
    serial = collect(one, progress=False)
    parallel = collect(replace(one, out=tmp_path / "two.h5", workers=2), progress=False)
    assert parallel["episodes"] == 3 and parallel["successes_new"] == serial["successes_new"] == 3
    with MultiViewDataset(serial["path"]) as a, MultiViewDataset(parallel["path"]) as b:
        assert a.attrs == b.attrs and len(a) == len(b) == 3
        for i in range(3):
            ea, eb = a.episode(i), b.episode(i)
            assert sorted(ea) == sorted(eb)
            for k in ea:
                np.testing.assert_array_equal(ea[k], eb[k], err_msg=f"episode {i}: {k}")
        assert a.episode(0)["rgb"].std() > 10  # images, not blanks
    # 5 steps cannot lift the cube: the first worker to fail names the demonstrator's error.
    failing = replace(one, out=tmp_path / "fail.h5", steps=5, max_attempts=1, workers=2)
    with pytest.raises(RuntimeError, match="a worker failed: RuntimeError: the scripted robosuite:Lift demonstrator failed 1 attempts"):
        collect(failing, progress=False)
    assert not (tmp_path / "fail.h5").exists()
    with pytest.raises(ValueError, match="workers must be >= 1"):
        collect(replace(one, out=tmp_path / "x.h5", workers=0), progress=False)
    assert not (tmp_path / "x.h5").exists()


def test_a_script_without_a_main_guard_is_told_why_its_workers_stop(tmp_path):
    """Each worker imports the calling script again (multiprocessing's spawn): a script without
    `if __name__ == "__main__":` gets a one-line error saying so, instead of an exit code."""
    script = tmp_path / "no_guard.py"
    script.write_text(
        "from qsgf.data.collect import CollectConfig, collect\n"
        f"collect(CollectConfig(env='robosuite:Lift', out={str(tmp_path / 'x.h5')!r}, episodes=2, steps=3, views=0, workers=2), progress=False)\n"
    )
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("RuntimeError: collect: a worker failed: RuntimeError: workers: a worker process stopped")
    assert 'a script that runs workers > 1 must keep its top level under `if __name__ == "__main__":`' in last
    assert not (tmp_path / "x.h5").exists()


def test_scripted_can_demonstration_succeeds(tmp_path):
    from qsgf.data.collect import CollectConfig, collect

    r = collect(
        CollectConfig(env="robosuite:Can", out=tmp_path / "can.h5", episodes=1, steps=250, width=24, height=24, policy="scripted"),
        progress=False,
    )
    assert r["successes_new"] == 1


def test_short_pretraining_episodes_keep_their_first_attempt(tmp_path):
    """`successes_only = False`: each episode is the first attempt as it ran for `steps` steps,
    though 30 steps are too few for the Can demonstrator to succeed (with the default, collecting
    them fails after max_attempts); the episodes start from the seeds a successful collection
    would use, and the file says how it was made. Only the scripted policy takes it."""
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.dataset import MultiViewDataset

    short = CollectConfig(env="robosuite:Can", out=tmp_path / "short.h5", episodes=2, steps=30, views=0, policy="scripted", max_attempts=1)
    with pytest.raises(RuntimeError, match="failed 1 attempts in a row"):
        collect(short, progress=False)
    r = collect(replace(short, out=tmp_path / "kept.h5", successes_only=False), progress=False)
    assert r["successes_new"] == 0
    full = collect(replace(short, out=tmp_path / "full.h5", steps=250), progress=False)
    assert full["successes_new"] == 2
    with MultiViewDataset(tmp_path / "kept.h5") as kept, MultiViewDataset(tmp_path / "full.h5") as done:
        assert bool(kept.attrs["successes_only"]) is False and "successes_only" not in done.attrs
        for i in range(2):
            a, b = kept.episode(i), done.episode(i)
            assert len(a["object"]) == 31 and not a["success"].any()  # the reset and 30 steps
            np.testing.assert_allclose(a["object"][0], b["object"][0])  # the same placement
    with pytest.raises(ValueError, match=r"successes_only \(--failures\): keeping failed attempts is the scripted policy"):
        collect(replace(short, out=tmp_path / "x.h5", policy="random", successes_only=False), progress=False)
    assert not (tmp_path / "x.h5").exists()


def test_scripted_square_demonstration_puts_the_nut_on_its_peg(tmp_path):
    from qsgf.data.collect import CollectConfig, collect

    r = collect(
        CollectConfig(env="robosuite:Square", out=tmp_path / "square.h5", episodes=1, steps=300, width=24, height=24, policy="scripted"),
        progress=False,
    )
    assert r["successes_new"] == 1
    with MultiViewDataset(r["path"]) as ds:
        ep = ds.episode(0)
    # robosuite's own check (nut around the peg, near the table, gripper away) ends the episode.
    assert ep["success"][-1] and not ep["success"][:-1].any() and len(ep["actions"]) < 250


def test_ring_views_agree_and_see_the_table():
    env = make_env("robosuite:Lift", width=64, height=64, views=4)
    try:
        obs = env.reset(seed=4)
        assert obs.rgb.shape == (4, 64, 64, 3)
        for z in surface_heights(obs, env.segmentation_table, "table"):
            assert len(z) > 100 and ((z - 0.8).abs() < 0.004).float().mean() > 0.5
        assert_views_agree(obs, tolerance=0.003, min_visible=0.2)
    finally:
        env.close()


def test_robomimic_round_trip_rerenders_the_same_images(tmp_path):
    """export -> import of a qsgf dataset keeps every transition (the state after the last
    action and qsgf's own flags ride in the demo's `qsgf` group, which robomimic's readers
    ignore) and re-renders the same images."""
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.robomimic_export import export_robomimic, import_robomimic

    src = collect(CollectConfig(env="robosuite:Lift", out=tmp_path / "lift.h5", episodes=2, steps=4, width=32, height=32), progress=False)[
        "path"
    ]
    rm = export_robomimic(src, tmp_path / "lift_robomimic.hdf5")
    back = import_robomimic(rm, tmp_path / "back.h5", width=32, height=32, progress=False)
    with MultiViewDataset(src) as a, MultiViewDataset(back) as b:
        assert len(a) == len(b) == 2 and a.steps() == b.steps()
        for i in range(len(a)):
            ea, eb = a.episode(i), b.episode(i)
            for key in ("actions", "rewards", "terminated", "truncated", "success", "states", "reset_seed", "proprio", "object"):
                np.testing.assert_array_equal(eb[key], ea[key], err_msg=key)
            # The flattened state (time, qpos, qvel) omits the controller's mocap targets, so a
            # pixel at an edge may differ; everything else must match.
            assert (eb["segmentation"] != ea["segmentation"]).mean() < 0.001
            assert np.median(np.abs(eb["depth"] - ea["depth"])) == 0
            assert np.abs(eb["rgb"].astype(int) - ea["rgb"].astype(int)).mean() < 0.5


def test_a_robomimic_export_rebuilds_its_env_and_replays_its_states_to_its_observations(tmp_path):
    """robosuite.make(env_name, **env_kwargs) of an export's env_args (what robomimic's EnvUtils
    calls) builds the env the data came from: each stored state, set and forwarded, gives the
    file's observations (eef pose, gripper, object state); the cameras' settings are recorded."""
    import json

    import h5py
    import robosuite

    from qsgf.data.collect import CollectConfig, collect
    from qsgf.data.robomimic_export import export_robomimic

    src = collect(
        CollectConfig(env="robosuite:Lift", out=tmp_path / "lift.h5", episodes=1, steps=30, width=16, height=16, policy="scripted", seed=3),
        progress=False,
    )["path"]
    rm = export_robomimic(src, tmp_path / "lift_robomimic.hdf5")
    with h5py.File(rm) as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        demo = f["data/demo_0"]
        states, obs = (
            demo["states"][()],
            {k: demo[f"obs/{k}"][()] for k in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")},
        )
    assert env_args["qsgf_cameras"]["names"] == ["agentview", "frontview"] and np.array(env_args["qsgf_cameras"]["K"]).shape == (2, 3, 3)
    env = robosuite.make(env_args["env_name"], **env_args["env_kwargs"])
    try:
        env.reset()
        for t in range(0, len(states), 7):
            env.sim.set_state_from_flattened(states[t])
            env.sim.forward()
            now = env._get_observations(force_update=True)
            for key, stored in obs.items():
                np.testing.assert_allclose(now["object-state" if key == "object" else key], stored[t], atol=1e-5, err_msg=f"{key} at {t}")
    finally:
        env.close()


@pytest.mark.parametrize("task,views", [("Lift", None), ("Can", 6)])
def test_two_pass_camera_equals_mujoco_renderer(task, views):
    """The adapter's two render passes give exactly mujoco.Renderer's three images (colour,
    depth, geom ids), on the named cameras and on a ring, with the gripper's camera, that
    sees Can's transparent bins, whose depth the lit pass does not hold."""
    import mujoco

    env = make_env(f"robosuite:{task}", width=48, height=40, views=views, **({"wrist": True} if views else {}))
    try:
        obs = env.reset(seed=2)
        sim = env._env.sim
        model, data = sim.model._model, sim.data._data
        with mujoco.Renderer(model, 40, 48) as r:
            for v, (cam, _) in enumerate(env._cameras):
                r.update_scene(data, camera=cam, scene_option=env._scene_option)
                rgb = r.render()
                r.enable_depth_rendering()
                depth = r.render()
                r.disable_depth_rendering()
                r.enable_segmentation_rendering()
                ids = r.render()
                r.disable_segmentation_rendering()
                seg = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0] + 1, 0)
                np.testing.assert_array_equal(obs.rgb[v], rgb)
                np.testing.assert_array_equal(obs.depth[v], depth)
                np.testing.assert_array_equal(obs.segmentation[v], seg)
                assert len(np.unique(seg)) > 3
    finally:
        env.close()


def test_the_gripper_camera_follows_the_hand_and_agrees_with_the_ring():
    """Ring position `views` is robot0_eye_in_hand: its pose moves with the end effector (read
    from the simulator each step), its depth agrees with the ring's cameras on the scene's
    surfaces, and a ring_subset naming it renders the full rig's column of it."""
    from qsgf.envs.base import WRIST_CAMERA

    rig = make_env("robosuite:Lift", width=48, height=48, views=4, wrist=True)
    pair = make_env("robosuite:Lift", width=48, height=48, views=4, ring_subset=[1, 4])
    try:
        assert rig.camera_names == ["ring0", "ring1", "ring2", "ring3", WRIST_CAMERA] and pair.camera_names == ["ring1", WRIST_CAMERA]
        start, alone = rig.reset(seed=7), pair.reset(seed=7)
        np.testing.assert_array_equal(alone.rgb, start.rgb[[1, 4]])
        np.testing.assert_array_equal(alone.cam2world, start.cam2world[[1, 4]])
        assert_views_agree(start, tolerance=0.003, min_visible=0.2)
        eef = rig.privileged_state()["robot0_eef_pos"]
        assert np.linalg.norm(start.cam2world[4, :3, 3] - eef) < 0.15  # on the hand, not on the ring
        assert start.cam2world[4, 2, 2] < -0.9  # looking down, along the gripper
        for _ in range(8):
            moved, *_ = rig.step(np.array([0.0, 0.6, -0.3, 0.0, 0.0, 0.0, -1.0]))
        shift = moved.cam2world[4, :3, 3] - start.cam2world[4, :3, 3]
        eef_shift = rig.privileged_state()["robot0_eef_pos"] - eef
        assert np.linalg.norm(eef_shift) > 0.02 and np.linalg.norm(shift - eef_shift) < 0.005
        np.testing.assert_allclose(moved.cam2world[:4], start.cam2world[:4])  # the ring stays where it was
        assert_views_agree(moved, tolerance=0.003, min_visible=0.2)
    finally:
        rig.close()
        pair.close()


@pytest.mark.parametrize(
    "options, message",
    [
        ({"views": 4, "ring_subset": [0, 5]}, r"ring_subset must index the 4 ring views \(positions 0..3 and 4"),
        ({"views": 4, "wrist": True, "ring_subset": [0, 1]}, r"wrist: the gripper's camera is ring position 4; add it"),
        ({"wrist": True}, r"wrist: the gripper's camera is rendered after a camera ring"),
        ({"views": 4, "wrist": "false"}, r"wrist: True or False \(the gripper's camera after the ring's\), got 'false'"),
    ],
)
def test_the_gripper_camera_is_asked_for_as_a_ring_position(options, message):
    with pytest.raises(ValueError, match=message):
        make_env("robosuite:Lift", width=32, height=32, **options)


def test_an_encoder_with_the_gripper_camera_pretrains_and_observes_the_env(tmp_path):
    """collect --wrist -> pretraining with data.wrist -> an encoder taking ring positions 0, 1
    and the gripper's camera (4 of a ring of 4), whose env renders exactly those and whose z is
    the encoding of the RL data's own columns of that step."""
    import qsgf
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.train import pretrain

    small = {
        "env": "robosuite:Lift",
        "width": 32,
        "height": 32,
        "views": 4,
        "steps": 3,
        "policy": "scripted",
        "successes_only": False,
        "mesh_detail": 0.1,
    }
    ring = collect(CollectConfig(out=tmp_path / "ring.h5", episodes=2, wrist=True, **small), progress=False)["path"]
    seen = collect(CollectConfig(out=tmp_path / "rl.h5", episodes=1, seed=1, ring_subset=(0, 1, 4), **small), progress=False)["path"]
    with MultiViewDataset(ring) as ds, MultiViewDataset(seen) as rl:
        assert ds.attrs["cameras"][-1] == rl.attrs["cameras"][-1] == "wrist" and ds.full_ring() == (4, True)
        assert rl.ring_columns([0, 1, 4], 4) == [0, 1, 2]
        first = rl.episode(0)
        reset_seed, step = int(first["reset_seed"]), {k: first[k][0] for k in ("rgb", "depth", "K", "cam2world")}

    def config(out, wrist):
        cfg = PretrainConfig(
            data=DataSection(dataset=str(ring), holdout_episodes=0, wrist=wrist),
            train=TrainSection(out=str(out), batch_size=2, max_steps=1, lr=1e-3, threads=1),
        )
        cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
        cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
        return cfg

    pretrain(config(tmp_path / "run", wrist=True), progress=False)
    enc = qsgf.load_encoder(tmp_path / "run" / "model.pt")
    assert enc.ring_views == 4 and enc.input_views == [0, 1, 4]
    env = qsgf.LatentObservation(qsgf.MultiViewEnv.for_encoder("robosuite:Lift", enc, size=32, mesh_detail=0.1), enc)
    try:
        obs, _ = env.reset(seed=reset_seed)
        np.testing.assert_allclose(obs[:16], enc.encode(step["rgb"], step["depth"], step["K"], step["cam2world"]).numpy(), atol=1e-5)
    finally:
        env.close()
    # The paper's setting from the same views: the ring's cameras only.
    pretrain(config(tmp_path / "global", wrist=False), progress=False)
    assert qsgf.load_encoder(tmp_path / "global" / "model.pt").input_views == [0, 1]
    without = collect(CollectConfig(out=tmp_path / "plain.h5", episodes=1, **small), progress=False)["path"]
    cfg = config(tmp_path / "refused", wrist=True)
    cfg.data.dataset = str(without)
    with pytest.raises(
        ValueError, match=r"data.wrist: .* not a ring of 4 and the gripper's camera after it \(collect with --views 4 --wrist\)"
    ):
        pretrain(cfg, progress=False)
    assert not (tmp_path / "refused").exists()
