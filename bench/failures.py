"""Why rollouts fail: a failure taxonomy from rollouts recorded by `dp3-eval --record`.

Run: python bench/failures.py ROLLOUTS.zarr [MORE.zarr ...] [--all]

Each recorded rollout is replayed in its task from the recorded scene seed with the recorded actions (MuJoCo is
deterministic: the replayed robot state is checked against the recorded one), which gives back what the recording
does not hold — where the objects were. Each failed episode is then put in one category:

- ``missed grasp`` — the object never rose 1 cm; the line gives where the tool was, relative to the object (for the
  Allegro tasks: relative to the palm position where the scripted expert closes the hand in that scene), when
  it closed (its largest closing step within 10 cm of the object, or how near it came if it never closed there),
  and how open it stayed (a gripper stopped wide of the cube's width means a yaw error);
- ``dropped`` — the object rose at least 3 cm, then fell back below 1 cm;
- ``weak grasp`` — the object rose 1 cm or more but never to the goal height (it was dragged, tilted or squeezed
  up, not held), with its highest and final rise;
- task-specific: drill ``held, tip missed the cube`` (closest tip–cube distance), pour ``poured k of 8`` /
  ``bowl not set down upright``.

The per-category counts go in bench/RESULTS.md; the same episodes can be looked at in `dp3-view ROLLOUTS.zarr`.
"""

from __future__ import annotations

import argparse
import collections
import sys

import numpy as np

from dp3_toolkit import collect
from dp3_toolkit.dataset.store import open_dataset

OBJECT = {"lift": "cube", "hand_lift": "can", "drill": "drill", "pour": "bowl"}


def replay(task, seed: int, ep: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Re-run the episode; per step the object position, the TCP position and task extras."""
    obs, _ = task.reset(seed=seed)
    name = OBJECT[task.name]
    out = collections.defaultdict(list)
    expert = task.make_expert()  # the Allegro experts say where they close the hand in this scene
    grasp = expert.grasp_position() if hasattr(expert, "grasp_position") else None
    drift = 0.0
    for t, action in enumerate(ep["action"]):
        drift = max(drift, float(np.abs(obs["agent_pos"] - ep["state"][t]).max()))
        out["object"].append(task.body_pose(name)[0])
        out["tcp"].append(task.tcp_pose()[0])
        if task.name == "drill":
            out["tip_to_cube"].append(np.linalg.norm(task.data.site("drill_tip").xpos - task.data.body("cube").xpos))
        obs, *_ = task.step(action)
    out["object"].append(task.body_pose(name)[0])
    res = {k: np.asarray(v) for k, v in out.items()}
    res["drift"] = drift
    if grasp is not None:
        res["grasp"] = grasp
    if task.name == "pour":
        res["balls_in"] = task.balls_in_container()
        res["upright"] = task.bowl_upright_on_table()
    return res


def classify(task, ep: dict[str, np.ndarray], r: dict[str, np.ndarray]) -> str:
    z = r["object"][:, 2] - r["object"][0, 2]
    tool = ep["state"][:, 6:]
    if task.name == "drill":
        if z.max() > 0.01 and z[-1] > 0.01:
            return f"held, tip missed the cube (closest {100 * (r['tip_to_cube'].min() - 0.025):.1f} cm)"
    if task.name == "pour" and z.max() > 0.01:
        if r["balls_in"] < 7:
            return f"poured {r['balls_in']} of 8"
        return "bowl not set down upright" if not r["upright"] else "bowl set down too late"
    if z.max() < 0.01:
        closing = np.diff(ep["action"][:, 6:].sum(1) if task.robot.kind == "gripper" else -ep["action"][:, 7:9].sum(1))
        # the largest closing step within 10 cm of the object (a gripper also narrows from fully open to its
        # pre-grasp opening at the start, far above the object); if none came that close, where it came nearest
        n = len(closing)
        # the Allegro hand's TCP is well above the object's origin when it grasps: measure from the palm position
        # where the scripted expert closes it in this scene instead
        if "grasp" in r:
            ref, what, label = np.broadcast_to(r["grasp"], r["object"].shape), "the expert's grasp point", \
                "palm − the expert's grasp point"
        else:
            ref, what, label = r["object"], "the object", "tool − object"
        near = np.linalg.norm(r["tcp"][1:n + 1] - ref[1:n + 1], axis=1) < 0.10
        near &= closing < -1e-4
        extra = f", opening {100 * tool[-1, 0]:.1f} cm at the end" if task.robot.kind == "gripper" else ""
        if not near.any():
            d = r["tcp"][: n + 1] - ref[: n + 1]
            rel = 100 * d[int(np.argmin(np.linalg.norm(d, axis=1)))]
            return (f"missed grasp (never closed within 10 cm of {what}; nearest {rel[0]:+.1f}, {rel[1]:+.1f}, "
                    f"{rel[2]:+.1f} cm{extra})")
        k = int(np.argmin(np.where(near, closing, np.inf))) + 1
        rel = 100 * (r["tcp"][k] - ref[k])
        return f"missed grasp ({label} at closing {rel[0]:+.1f}, {rel[1]:+.1f}, {rel[2]:+.1f} cm{extra})"
    if z.max() >= 0.03 and z[-1] < 0.01:
        return "dropped"
    return f"weak grasp (rose {100 * z.max():.1f} cm, {100 * z[-1]:.1f} cm at the end)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rollouts", nargs="+")
    ap.add_argument("--all", action="store_true", help="also list successful episodes")
    args = ap.parse_args()
    for path in args.rollouts:
        ds = open_dataset(path)
        task = collect.make_task(ds.attrs["task"], ds.attrs["robot"], collect.TaskConfig(render=False))
        counts: collections.Counter = collections.Counter()
        print(f"{path}: {ds.attrs['task']} ({ds.attrs['robot']}), {ds.n_episodes} rollouts, checkpoint "
              f"{ds.attrs.get('checkpoint')}")
        for i in range(ds.n_episodes):
            info = ds.episode_info(i)
            ep = ds.episode(i, ["action", "state"])
            r = replay(task, int(info.seed), ep)
            if r["drift"] > 1e-4:
                print(f"  seed {info.seed}: the replay drifted {r['drift']:.1e} from the recording", file=sys.stderr)
            if info.success:
                counts["success"] += 1
                if args.all:
                    print(f"  seed {info.seed}: success in {len(ep['action'])} steps")
                continue
            what = classify(task, ep, r)
            counts[what.split(" (")[0]] += 1
            print(f"  seed {info.seed}: {what}")
        task.close()
        print("  " + ", ".join(f"{k}: {v}" for k, v in counts.most_common()))


if __name__ == "__main__":
    main()
