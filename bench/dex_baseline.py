"""dex-retargeting on our Allegro hand, for a same-run comparison in `bench/retarget_speed.py`.

dex-retargeting (pip ``dex_retargeting``, pinocchio + NLopt + torch) cannot share an environment with ours cheaply,
so it runs in its own: ``python -m venv /tmp/dexv && /tmp/dexv/bin/pip install torch==2.13.0 dex_retargeting six``,
then ``python bench/retarget_speed.py --dex-python /tmp/dexv/bin/python``. Our side writes a URDF of the same
kinematics as our Allegro (with dex-urdf's link names, so dex-retargeting's own Allegro configs apply unchanged)
and the wrist-frame keypoints; this file's ``run`` command, in the dex environment, retargets them with the vector
and DexPilot configs (torch on one thread, as dex-retargeting's profiling advises) and saves the joint trajectories
and per-frame times; our side scores them with the same metrics as ours.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

FINGERS = {"ff": 0, "mf": 1, "rf": 2, "th": 3}
SEGMENTS = {"base": 0, "proximal": 1, "medial": 2, "distal": 3}
TIP_LINKS = {"ff_tip": "link_3.0_tip", "mf_tip": "link_7.0_tip", "rf_tip": "link_11.0_tip", "th_tip": "link_15.0_tip"}


def _rpy(rot: np.ndarray) -> tuple[float, float, float]:
    pitch = math.asin(max(-1.0, min(1.0, -rot[2, 0])))
    return math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0])


def _link_name(body: str) -> str:
    if body == "palm":
        return "base_link"
    f, _, seg = body.partition("_")
    if f in FINGERS and seg in SEGMENTS:
        return f"link_{FINGERS[f] * 4 + SEGMENTS[seg]}.0"
    return body


def write_urdf(model, path: Path) -> None:
    """A URDF of a hand-only MjModel (our Allegro): same joints, axes, ranges, and tip/wrist frames."""
    import mujoco

    def quat_mat(q):
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, q)
        return m.reshape(3, 3)

    palm = model.body("palm").id
    lines = ['<?xml version="1.0"?>', '<robot name="allegro_hand_right">']
    inertial = ('<inertial><mass value="0.01"/><inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>'
                "</inertial>")
    lines.append(f'<link name="base_link">{inertial}</link>')
    for b in range(model.nbody):
        if b == palm or model.body_parentid[b] == 0:
            continue
        parent = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.body_parentid[b]))
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)
        link, plink = _link_name(name), _link_name(parent)
        xyz = " ".join(f"{v:.9g}" for v in model.body_pos[b])
        rpy = " ".join(f"{v:.9g}" for v in _rpy(quat_mat(model.body_quat[b])))
        lines.append(f'<link name="{link}">{inertial}</link>')
        if model.body_jntnum[b]:
            j = int(model.body_jntadr[b])
            axis = " ".join(f"{v:.9g}" for v in model.jnt_axis[j])
            lo, hi = model.jnt_range[j]
            jname = "joint_" + link.split("_", 1)[1]
            lines.append(f'<joint name="{jname}" type="revolute"><parent link="{plink}"/><child link="{link}"/>'
                         f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>'
                         f'<limit lower="{lo:.9g}" upper="{hi:.9g}" effort="10" velocity="3.14"/></joint>')
        else:
            lines.append(f'<joint name="{link}_fixed" type="fixed"><parent link="{plink}"/><child link="{link}"/>'
                         f'<origin xyz="{xyz}" rpy="{rpy}"/></joint>')
    for s in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s)
        link = TIP_LINKS.get(name, name if name == "wrist" else None)
        if link is None:
            continue
        body = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.site_bodyid[s]))
        plink = "link_" + {"ff": "3", "mf": "7", "rf": "11", "th": "15"}[name[:2]] + ".0" if link != "wrist" \
            else _link_name(body)
        xyz = " ".join(f"{v:.9g}" for v in model.site_pos[s])
        lines.append(f'<link name="{link}">{inertial}</link>')
        lines.append(f'<joint name="{link}_fixed" type="fixed"><parent link="{plink}"/><child link="{link}"/>'
                     f'<origin xyz="{xyz}" rpy="0 0 0"/></joint>')
    lines.append("</robot>")
    path.write_text("\n".join(lines))


def joint_order(names: list[str]) -> list[int]:
    """Indices that reorder dex joint names (joint_k.0) into our order ffj0..thj3 (k = finger·4 + segment)."""
    return [names.index(f"joint_{k}.0") for k in range(16)]


def run(urdf: Path, keypoints: Path, out: Path) -> None:
    import time

    import torch
    from dex_retargeting.retargeting_config import RetargetingConfig
    import dex_retargeting

    torch.set_num_threads(1)
    cfg_dir = Path(dex_retargeting.__file__).parent / "configs" / "teleop"
    kp = np.load(keypoints)["keypoints"]
    tracked = np.load(keypoints)["tracked"]
    result = {}
    for kind, file, lp in (("vector", "allegro_hand_right.yml", None), ("vector_raw", "allegro_hand_right.yml", -1.0),
                           ("dexpilot", "allegro_hand_right_dexpilot.yml", None),
                           ("dexpilot_raw", "allegro_hand_right_dexpilot.yml", -1.0)):
        override = {"urdf_path": str(urdf)}
        if lp is not None:
            override["low_pass_alpha"] = lp  # outside [0, 1]: no filter
        cfg = RetargetingConfig.load_from_file(cfg_dir / file, override=override)
        r = cfg.build()
        idx = r.optimizer.target_link_human_indices
        qs, cpu, wall = [], 0.0, 0.0
        q = None
        for k in range(len(kp)):
            if not tracked[k]:
                qs.append(q if q is not None else np.zeros(16))
                continue
            ref = kp[k][idx[1]] - kp[k][idx[0]] if idx.ndim == 2 else kp[k][idx]
            t0, c0 = time.perf_counter(), time.process_time()
            q = r.retarget(ref)
            wall += time.perf_counter() - t0
            cpu += time.process_time() - c0
            qs.append(q)
        order = joint_order(list(r.joint_names))
        result[f"{kind}_q"] = np.array(qs)[:, order]
        result[f"{kind}_wall"] = wall / max(1, int(tracked.sum()))
        result[f"{kind}_cpu"] = cpu / max(1, int(tracked.sum()))
    np.savez(out, **result)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("cmd", choices=("run",))
    ap.add_argument("--urdf", type=Path, required=True)
    ap.add_argument("--keypoints", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    run(a.urdf, a.keypoints, a.out)
    sys.exit(0)
