"""A level of detail for robosuite's renders (qsgf.envs.mesh_detail): the twin that renders
simplified robot meshes stands where the simulator's model stands, geom for geom; its images
agree with full detail to a few levels of 255; the physics is the simulator's own, bit for
bit; and the datasets it renders say so, for the evaluation to render the same."""

import numpy as np
import pytest

from qsgf.envs.mesh_detail import welded

robosuite = pytest.importorskip("robosuite")


def test_welding_merges_a_seams_copies_and_drops_collapsed_faces():
    # A unit square as a file stores it split at a seam: 6 vertices, 2 triangles, 2 copies.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5], [0, 3, 1]])  # the last collapses once welded
    vertices, faces = welded(v, f)
    assert len(vertices) == 4 and len(faces) == 2
    np.testing.assert_array_equal(vertices[faces].reshape(-1, 3), v[f[:2]].reshape(-1, 3))


@pytest.fixture(scope="module")
def lift_pair():
    from qsgf.envs import make_env

    full = make_env("robosuite:Lift", views=12, ring_subset=[0, 1], width=64, height=64)
    lod = make_env("robosuite:Lift", views=12, ring_subset=[0, 1], width=64, height=64, mesh_detail=0.1)
    yield full, lod
    full.close()
    lod.close()


def test_the_twin_stands_where_the_simulator_does_with_a_fraction_of_the_robots_faces(lift_pair):
    import mujoco

    from qsgf.envs.mesh_detail import visual_meshes

    full, lod = lift_pair
    lod.reset(seed=3)
    sim_model, sim_data = lod._env.sim.model._model, lod._env.sim.data._data
    twin = lod._twin
    data = twin.sync(sim_data)
    mujoco.mj_kinematics(sim_model, sim_data)
    assert twin.model.ngeom == sim_model.ngeom
    visual = visual_meshes(sim_model)
    simplified = np.isin(sim_model.geom_dataid, visual) & (sim_model.geom_type == mujoco.mjtGeom.mjGEOM_MESH)
    # Every other geom stands where the simulator's does (to the XML's printed precision).
    np.testing.assert_allclose(data.geom_xpos[~simplified], sim_data.geom_xpos[~simplified], atol=1e-6)
    np.testing.assert_allclose(data.geom_xmat[~simplified], sim_data.geom_xmat[~simplified], atol=1e-6)

    def world_box(model, frames, g):
        """The world-space bounding box of geom g's mesh (its frame moves with a new centroid)."""
        d = model.geom_dataid[g]
        a, n = model.mesh_vertadr[d], model.mesh_vertnum[d]
        points = model.mesh_vert[a : a + n] @ frames.geom_xmat[g].reshape(3, 3).T + frames.geom_xpos[g]
        return np.concatenate([points.min(0), points.max(0)])

    for g in np.flatnonzero(simplified):
        box = world_box(sim_model, sim_data, g)
        size = (box[3:] - box[:3]).max()
        gap = np.abs(box - world_box(twin.model, data, g)).max()
        assert gap < max(0.02 * size, 1e-3), (g, gap, size)  # the same space, to 2 % of its size or 1 mm
    before, after = sim_model.mesh_facenum[visual].sum(), twin.model.mesh_facenum[visual].sum()
    assert after < 0.2 * before, (before, after)  # 0.1 of the large meshes, small ones kept at MIN_FACES
    others = [d for d in range(sim_model.nmesh) if d not in visual]  # what collides is untouched
    np.testing.assert_array_equal(twin.model.mesh_facenum[others], sim_model.mesh_facenum[others])


def test_the_images_agree_and_the_physics_is_the_simulators_own(lift_pair):
    full, lod = lift_pair
    rng = np.random.default_rng(0)
    a, b = full.reset(seed=5), lod.reset(seed=5)
    for _ in range(8):
        action = rng.uniform(-1, 1, full.action_dim)
        a, *_ = full.step(action)
        b, *_ = lod.step(action)
    np.testing.assert_array_equal(full.sim_state(), lod.sim_state())  # the same physics, to the bit
    np.testing.assert_array_equal(a.proprio, b.proprio)
    assert np.abs(a.rgb.astype(float) - b.rgb.astype(float)).mean() < 3.0
    assert (a.segmentation == b.segmentation).mean() > 0.985
    assert np.median(np.abs(a.depth - b.depth)) < 1e-4


def test_a_dataset_records_its_detail_and_the_evaluation_renders_with_it(tmp_path):
    from qsgf.data import MultiViewDataset
    from qsgf.data.collect import CollectConfig, collect
    from qsgf.rl.config import dataset_mesh_detail

    out = tmp_path / "lift.h5"
    collect(
        CollectConfig(
            env="robosuite:Lift", out=out, episodes=1, steps=2, views=12, ring_subset=(0, 1), width=32, height=32, mesh_detail=0.1
        ),
        progress=False,
    )
    with MultiViewDataset(out) as ds:
        assert ds.attrs["mesh_detail"] == 0.1
    assert dataset_mesh_detail(out) == 0.1
    for detail, message in ((0.0, r"mesh_detail must be a share of the faces in \(0, 1\]"), (float("nan"), "mesh_detail must be")):
        with pytest.raises(ValueError, match=message):
            collect(CollectConfig(env="robosuite:Lift", out=tmp_path / "x.h5", views=0, mesh_detail=detail), progress=False)
    with pytest.raises(ValueError, match="mesh_detail: simplified robot meshes are robosuite's"):
        collect(CollectConfig(env="maniskill:PickCube", out=tmp_path / "y.h5", mesh_detail=0.5), progress=False)
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "y.h5").exists()
