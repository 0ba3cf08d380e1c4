"""How much of the task object's surface the cloud holds: the front camera alone against front + side fused.

Usage: python bench/camera_coverage.py [--task drill] [--episodes 5] [--points 512] [--radius 0.01]

Over scripted expert episodes (scenes 1000…), every control step: the object's surface (its geoms' meshes, posed by
the simulator) is sampled with 2,000 points, and a sample counts as seen when the processed cloud (the dataset's
processing: crop, FPS to --points) has a point within --radius of it; "all points" is the same before FPS (every
back-projected pixel in the crop box: what the cameras see). Printed: the mean share of samples seen, front-only and
fused, over all steps, and over the steps where the tool is within 10 cm of the object (where it hides it).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import trimesh
from dp3_toolkit.collect.hardware.camera_source import CameraFrame, frame_points, fused_cloud
from dp3_toolkit.collect.sim.scene3d import geom_trimesh
from dp3_toolkit.collect.sim.tasks import make_task
from dp3_toolkit.collect.sim.tasks.base import TaskConfig
from scipy.spatial import cKDTree

#: The object whose surface counts, per task (the body names in the task's scene).
OBJECTS = {"drill": ("drill",), "pour": ("bowl",), "lift": ("cube",), "hand_lift": ("can",)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="drill")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--radius", type=float, default=0.01)
    args = ap.parse_args()
    robot = {"drill": "allegro", "hand_lift": "allegro"}.get(args.task, "gripper")
    task = make_task(args.task, robot, TaskConfig(cameras=("front", "side"), num_points=args.points))
    m = task.model
    bodies = [m.body(b).id for b in OBJECTS[args.task] if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) >= 0]
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] in bodies]
    meshes = [(g, geom_trimesh(m, g)) for g in geoms]
    meshes = [(g, t) for g, t in meshes if t is not None]
    names = ("front", "fused", "front, all points", "fused, all points")
    seen: dict[str, list[float]] = {n: [] for n in names}
    near: dict[str, list[float]] = {n: [] for n in names}
    rng = np.random.default_rng(0)
    for e in range(args.episodes):
        obs, _ = task.reset(seed=1000 + e)
        expert = task.make_expert()
        expert.reset()
        for _ in range(task.max_steps):
            d = task.data
            parts = []
            for g, mesh in meshes:
                pts, _ = trimesh.sample.sample_surface(mesh, max(1, 2000 // len(meshes)), seed=int(rng.integers(1 << 30)))
                parts.append(pts @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g])
            surface = np.concatenate(parts)
            frames = [CameraFrame(obs[k], c.intrinsics, 0.0, extrinsics=c.extrinsics(d))
                      for k, c in zip(("depth", "depth_side"), task.cameras)]
            tcp = task.tcp_pose()[0]
            close = float(np.min(np.linalg.norm(surface - tcp, axis=1))) < 0.10
            raw = [frame_points(f, f.extrinsics)[0] for f in frames]
            raw = [r[task.crop.mask(r)] for r in raw]
            clouds = (("front", fused_cloud(frames[:1], task.pointcloud)), ("fused", obs["point_cloud"]),
                      ("front, all points", raw[0]), ("fused, all points", np.concatenate(raw)))
            for name, cloud in clouds:
                cloud = cloud[np.abs(cloud).sum(1) > 0]
                dist, _ = cKDTree(cloud[:, :3]).query(surface, k=1)
                share = float(np.mean(dist < args.radius))
                seen[name].append(share)
                if close:
                    near[name].append(share)
            obs, _, done, _, _ = task.step(expert.act())
            if done:
                break
    task.close()
    print(f"{args.task}: {args.episodes} expert episodes, {len(seen['front'])} steps ({len(near['front'])} with the "
          f"tool within 10 cm of the object); share of the object's surface within {args.radius * 100:g} cm of a "
          f"cloud point ({args.points} points):")
    for name in names:
        print(f"  {name:>17}: {100 * np.mean(seen[name]):.1f} % of all steps' surface, "
              f"{100 * np.mean(near[name]) if near[name] else float('nan'):.1f} % near the tool")


if __name__ == "__main__":
    main()
