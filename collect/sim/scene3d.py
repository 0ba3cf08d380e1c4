"""viser scene and panel components shared by ``dp3-collect``'s live view and ``dp3-view``.

- `MujocoView` draws a MuJoCo model's visible geoms (boxes, spheres, capsules, cylinders, ellipsoids, meshes) as
  trimesh-built meshes under one frame per body, and poses the bodies from ``xpos``/``xquat`` each frame.
- `CloudView` shows an (N, 3|6) cloud without its zero padding, coloured by height or by stored RGB.
- `add_crop_box` and `add_camera_frustum` draw the dataset's crop box and camera.
- `depth_to_rgb` turns metric depth into a colour image for a GUI panel.
"""

from __future__ import annotations

import mujoco
import numpy as np
import trimesh
import viser


_ANCHORS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float32
)  # viridis-like


def colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """uint8 (N, 3) colours for scalar values (dark purple → yellow)."""
    v = np.asarray(values, dtype=np.float32)
    lo = float(np.min(v)) if lo is None and v.size else (lo or 0.0)
    hi = float(np.max(v)) if hi is None and v.size else (hi or 1.0)
    t = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1) * (len(_ANCHORS) - 1)
    i = np.minimum(t.astype(int), len(_ANCHORS) - 2)
    f = (t - i)[..., None]
    return (_ANCHORS[i] * (1 - f) + _ANCHORS[i + 1] * f).astype(np.uint8)


def depth_to_rgb(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(H, W, 3) uint8 image of metric depth; pixels without a return are black."""
    d = np.asarray(depth, dtype=np.float32)
    valid = d > 0
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    img = colormap(d, lo if lo is not None else float(d[valid].min()), hi if hi is not None else float(d[valid].max()))
    img[~valid] = 0
    return img


def geom_trimesh(model: mujoco.MjModel, g: int) -> trimesh.Trimesh | None:
    """The geom's surface in its own frame, or None for planes and unsupported types."""
    t = int(model.geom_type[g])
    s = model.geom_size[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return trimesh.creation.box(extents=2 * s)
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=s[0])
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[12, 12])
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=24)
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(s)
        return m
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        mid = model.geom_dataid[g]
        va, vn = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        fa, fn = model.mesh_faceadr[mid], model.mesh_facenum[mid]
        return trimesh.Trimesh(model.mesh_vert[va : va + vn].copy(), model.mesh_face[fa : fa + fn].copy(),
                               process=False)
    return None


def _rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    mat = model.geom_matid[g]
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    return rgba


class MujocoView:
    """A model's bodies in a viser scene. Create once; call `update` with posed ``MjData`` (or xpos/xquat)."""

    def __init__(
        self,
        server: viser.ViserServer,
        model: mujoco.MjModel,
        root: str = "/world",
        groups: tuple[int, ...] = (0, 1, 2),
        skip_bodies: tuple[int, ...] = (),
        opacity: float | None = None,
    ) -> None:
        self.server = server
        self.model = model
        self.root = root
        self.frames: dict[int, viser.FrameHandle] = {}
        self.n_meshes = 0
        for g in range(model.ngeom):
            b = int(model.geom_bodyid[g])
            if int(model.geom_group[g]) not in groups or b in skip_bodies or model.geom_rgba[g][3] == 0:
                continue
            mesh = geom_trimesh(model, g)
            if mesh is None:
                continue
            if b not in self.frames:
                self.frames[b] = server.scene.add_frame(f"{root}/body{b}", show_axes=False)
            rgba = _rgba(model, g)
            server.scene.add_mesh_simple(
                f"{root}/body{b}/geom{g}",
                vertices=np.asarray(mesh.vertices, np.float32),
                faces=np.asarray(mesh.faces, np.uint32),
                color=tuple(int(255 * c) for c in rgba[:3]),
                opacity=opacity,
                position=tuple(model.geom_pos[g]),
                wxyz=tuple(model.geom_quat[g]),
                flat_shading=False,
            )
            self.n_meshes += 1

    def update(self, data: mujoco.MjData) -> None:
        self.set_poses(data.xpos, data.xquat)

    def set_poses(self, xpos: np.ndarray, xquat: np.ndarray) -> None:
        with self.server.atomic():
            for b, frame in self.frames.items():
                frame.position = tuple(float(v) for v in xpos[b])
                frame.wxyz = tuple(float(v) for v in xquat[b])


class CloudView:
    """One point-cloud node, updated in place."""

    def __init__(self, server: viser.ViserServer, name: str = "/cloud", point_size: float = 0.006,
                 z_range: tuple[float, float] | None = None) -> None:
        self.server = server
        self.name = name
        self.point_size = point_size
        self.z_range = z_range
        self.color_mode = "height"
        self.handle = server.scene.add_point_cloud(name, np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                                   point_size=point_size, precision="float32")
        self.count = 0

    def update(self, cloud: np.ndarray) -> int:
        """Show a cloud (padding rows of zeros are dropped); returns the number of points drawn."""
        c = np.asarray(cloud, dtype=np.float32)
        real = c[np.abs(c[:, :3]).sum(axis=1) > 0]
        if len(real) == 0:
            real = np.zeros((1, c.shape[1]), np.float32)
        if self.color_mode == "rgb" and real.shape[1] >= 6:
            colors = np.clip(real[:, 3:6], 0, 255).astype(np.uint8)
        else:
            lo, hi = self.z_range or (float(real[:, 2].min()), float(real[:, 2].max()))
            colors = colormap(real[:, 2], lo, hi)
        self.handle.points = np.ascontiguousarray(real[:, :3])
        self.handle.colors = colors
        self.handle.point_size = self.point_size
        self.count = len(real) if np.abs(real).sum() else 0
        return self.count


def frame_workcell(server: viser.ViserServer, target=(0.5, 0.0, 0.12)) -> None:
    """Point new clients' cameras at the workspace from the front-left, z up."""
    server.scene.set_up_direction("+z")
    cam = server.initial_camera
    cam.position = (target[0] + 0.9, target[1] + 0.75, target[2] + 0.6)
    cam.look_at = tuple(target)
    cam.up = (0.0, 0.0, 1.0)


def crop_box_segments(low, high) -> np.ndarray:
    """The 12 edges (12, 2, 3) of the axis-aligned box from ``low`` to ``high``."""
    lo, hi = np.asarray(low, float), np.asarray(high, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
    return np.array([[corners[a], corners[b]] for a, b in edges], dtype=np.float32)


def add_crop_box(server: viser.ViserServer, low, high, name: str = "/crop_box", color=(255, 140, 0)):
    return server.scene.add_line_segments(name, crop_box_segments(low, high), colors=color, thickness=2.0,
                                          thickness_units="screen")


def matrix_to_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(r, dtype=np.float64).reshape(-1))
    return tuple(float(v) for v in q)


def add_camera_frustum(server: viser.ViserServer, intrinsics, extrinsics, width: int, height: int,
                       name: str = "/camera", scale: float = 0.08):
    """The dataset camera (OpenCV camera-to-world extrinsics) as a wireframe frustum."""
    k, t = np.asarray(intrinsics, float), np.asarray(extrinsics, float)
    fov = 2.0 * np.arctan(0.5 * height / k[1, 1])
    return server.scene.add_camera_frustum(name, fov=float(fov), aspect=width / height, scale=scale,
                                           wxyz=matrix_to_wxyz(t[:3, :3]), position=tuple(t[:3, 3]),
                                           color=(40, 40, 40), thickness=2.0, thickness_units="screen")
