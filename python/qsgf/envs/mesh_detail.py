"""A level of detail for rendering robosuite scenes: a twin of the simulator's MuJoCo model whose
visual-only meshes (the robot's and gripper's: about 167k faces on Lift, ~90 % of a 64² render
pass) are simplified, rendered from its own MjData with the simulator's joint state copied in.
The physics never sees it: collision meshes, masses and contacts stay the simulator's own.

A mesh is simplified from the compiled model's vertices, taken back to the mesh file's frame
(v = R(mesh_quat) v_compiled + mesh_pos, so that the recompiled geom lands where it stood),
welded where the file split it at normal or texture seams (decimated unwelded, each mesh is a
set of open patches and loses most of its volume), then decimated by quadric edge collapse
(`fast-simplification`) to `detail` of its faces, never below MIN_FACES. The twin is compiled by `mujoco.MjSpec` from
the simulator's own XML, so every geom keeps its id: segmentation is unchanged.
"""

from __future__ import annotations

import numpy as np

# No mesh is cut below this many faces: a small part loses its shape first (Lift's link6 cover
# at a tenth of its 746 faces lost 3 cm of its width) and saves nothing a pass would see.
MIN_FACES = 400


def visual_meshes(model) -> list[int]:
    """Ids of the meshes that only non-colliding geoms use (robosuite's group-1 visuals)."""
    import mujoco

    mesh = mujoco.mjtGeom.mjGEOM_MESH
    visual, colliding = set(), set()
    for g in range(model.ngeom):
        if model.geom_type[g] == mesh:
            (visual if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0 else colliding).add(int(model.geom_dataid[g]))
    return sorted(visual - colliding)


def welded(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One vertex per position (a file's copies at normal and texture seams merged), faces
    remapped, and faces that collapse to a line or point dropped."""
    unique, inverse = np.unique(vertices, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return unique, faces[keep]


def simplified(vertices: np.ndarray, faces: np.ndarray, detail: float) -> tuple[np.ndarray, np.ndarray]:
    """The mesh welded and decimated to about `detail` (0 < detail <= 1) of its faces, and to no
    fewer than MIN_FACES."""
    import fast_simplification

    vertices, faces = welded(vertices, faces)
    target = max(detail * len(faces), MIN_FACES)
    if target >= len(faces):
        return vertices, faces
    points, triangles = fast_simplification.simplify(
        vertices.astype(np.float32), faces.astype(np.int32), target_reduction=1.0 - target / len(faces)
    )
    return np.asarray(points, np.float64), np.asarray(triangles, np.int64)


def render_twin(model, xml: str, detail: float):
    """The twin of compiled `model` (built from `xml`, its MJCF) with its visual-only meshes at
    `detail` of their faces."""
    import mujoco

    if not 0.0 < detail <= 1.0:
        raise ValueError(f"mesh_detail must be in (0, 1], got {detail}")
    spec = mujoco.MjSpec.from_string(xml)
    for d in visual_meshes(model):
        start, count = model.mesh_vertadr[d], model.mesh_vertnum[d]
        fstart, fcount = model.mesh_faceadr[d], model.mesh_facenum[d]
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.mesh_quat[d])
        local = model.mesh_vert[start : start + count].astype(np.float64) @ rotation.reshape(3, 3).T + model.mesh_pos[d]
        vertices, faces = simplified(local, model.mesh_face[fstart : fstart + fcount].astype(np.int64), detail)
        mesh = spec.meshes[d]
        mesh.file, mesh.scale = "", [1.0, 1.0, 1.0]
        mesh.uservert, mesh.userface = vertices.ravel().tolist(), faces.ravel().tolist()
        mesh.usernormal, mesh.usertexcoord = [], []
        # A thin decimated part can have too little volume for MuJoCo's inertia; the twin never
        # simulates, so its inertia may come from the surface.
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    twin = spec.compile()
    for field in ("mat_reflectance",):
        getattr(twin, field)[:] = getattr(model, field)
    twin.vis.quality.offsamples = model.vis.quality.offsamples
    twin.vis.global_.offwidth, twin.vis.global_.offheight = model.vis.global_.offwidth, model.vis.global_.offheight
    return twin


class RenderTwin:
    """`render_twin` with its own MjData; `sync(data)` poses it as the simulator's `data`."""

    def __init__(self, model, xml: str, detail: float):
        import mujoco

        self.model = render_twin(model, xml, detail)
        self.data = mujoco.MjData(self.model)

    def sync(self, data):
        """The twin's data at `data`'s joint and mocap state (kinematics only)."""
        import mujoco

        self.data.qpos[:] = data.qpos
        self.data.mocap_pos[:] = data.mocap_pos
        self.data.mocap_quat[:] = data.mocap_quat
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        return self.data
