"""The tasks' Gymnasium-style API, determinism, observations, action modes, experts and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from dp3_toolkit import collect
from dp3_toolkit.collect.errors import UnknownRobotError, UnknownTaskError, WorkcellError
from dp3_toolkit.collect.sim.tasks import TASKS, default_task, list_tasks


def _rollout(task, seed):
    obs, info = task.reset(seed=seed)
    expert = task.make_expert()
    expert.reset()
    while not expert.done:
        obs, reward, term, trunc, info = task.step(expert.act())
        if term or trunc:
            break
    return obs, info


def test_registry_and_defaults():
    assert {"lift", "pour", "hand_lift", "drill"} <= set(list_tasks())
    assert set(list_tasks("gripper")) == {"lift", "pour"}
    assert set(list_tasks("allegro")) == {"hand_lift", "drill"}
    assert default_task("gripper") == "lift" and default_task("allegro") == "hand_lift"


@pytest.mark.parametrize(("name", "robot", "dim"), [("lift", "gripper", 7), ("drill", "allegro", 22)])
def test_observation_layout(name, robot, dim):
    task = collect.make_task(name, robot)
    obs, info = task.reset(seed=0)
    assert obs["point_cloud"].shape == (1024, 3) and obs["point_cloud"].dtype == np.float32
    assert obs["depth"].shape == (84, 84)
    assert obs["agent_pos"].shape == (dim,)
    n_joints = 9 if robot == "gripper" else 23
    assert obs["joint_pos"].shape == (n_joints,) and obs["joint_vel"].shape == (n_joints,)
    assert task.action_dim == dim and len(task.action_names) == dim
    assert info == {"success": False, "seed": 0, "step": 0}
    # The cloud lies inside the crop box (padding rows are exact zeros).
    pc = obs["point_cloud"]
    real = pc[np.abs(pc).sum(axis=1) > 0]
    assert len(real) > 30  # at reset only the object (and maybe the tool) is in view
    lo, hi = np.array(task.crop.low), np.array(task.crop.high)
    assert ((real >= lo - 1e-6) & (real <= hi + 1e-6)).all()
    meta = task.metadata()
    assert meta["robot"] == robot and meta["task"] == name and len(meta["action_names"]) == dim
    assert np.array(meta["camera"]["intrinsics"]).shape == (3, 3)
    assert np.array(meta["camera"]["extrinsics"]).shape == (4, 4)
    task.close()


def test_same_seed_same_episode_and_other_seed_differs():
    a = collect.make_task("lift", "gripper")
    b = collect.make_task("lift", "gripper")
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa["point_cloud"], ob["point_cloud"])
    ea, eb = a.make_expert(), b.make_expert()
    ea.reset()
    eb.reset()
    for _ in range(15):
        oa, *_ = a.step(ea.act())
        ob, *_ = b.step(eb.act())
    np.testing.assert_array_equal(oa["point_cloud"], ob["point_cloud"])
    np.testing.assert_array_equal(oa["joint_pos"], ob["joint_pos"])
    b.reset(seed=8)
    assert not np.allclose(a.data.body("cube").xpos, b.data.body("cube").xpos)


def test_reset_without_seed_continues_the_stream():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    task.reset(seed=1)
    first = task.data.body("cube").xpos.copy()
    task.reset()
    assert not np.allclose(first, task.data.body("cube").xpos)


@pytest.mark.parametrize(("name", "seeds"), [("lift", [0, 1, 2]), ("pour", [0, 1]), ("hand_lift", [0, 1]),
                                            ("drill", [0, 1])])
def test_experts_succeed(name, seeds):
    cls = TASKS[name]
    task = collect.make_task(name, cls.robots[0], collect.TaskConfig(render=False))
    for seed in seeds:
        _, info = _rollout(task, seed)
        assert info["success"], f"{name} expert failed on seed {seed}"


def test_holding_the_current_pose_keeps_the_robot_still():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    obs, _ = task.reset(seed=0)
    start = obs["agent_pos"].copy()
    for _ in range(5):
        obs, *_ = task.step(obs["agent_pos"])
    np.testing.assert_allclose(obs["agent_pos"], start, atol=2e-3)


def test_absolute_action_reaches_its_target():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    obs, _ = task.reset(seed=0)
    target = obs["agent_pos"].astype(float).copy()
    target[:3] += [0.05, -0.04, -0.1]
    target[5] += 0.3
    target[6] = 0.02
    for _ in range(6):
        obs, *_ = task.step(target)
    np.testing.assert_allclose(obs["agent_pos"][:6], target[:6], atol=3e-3)
    assert obs["agent_pos"][6] == pytest.approx(0.02, abs=3e-3)


def test_delta_actions():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False, action_mode="delta"))
    obs, _ = task.reset(seed=0)
    start = obs["agent_pos"].copy()
    step = np.zeros(7)
    step[2] = 0.02
    for _ in range(3):
        obs, *_ = task.step(step)
    assert obs["agent_pos"][2] - start[2] == pytest.approx(0.06, abs=6e-3)
    np.testing.assert_allclose(obs["agent_pos"][:2], start[:2], atol=3e-3)


def test_truncation_at_max_steps():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False, max_steps=3))
    obs, _ = task.reset(seed=0)
    flags = [task.step(obs["agent_pos"])[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_control_rate_sets_physics_substeps():
    assert collect.make_task("lift", config=collect.TaskConfig(render=False, control_hz=10)).n_substeps == 50
    assert collect.make_task("lift", config=collect.TaskConfig(render=False, control_hz=25)).n_substeps == 20


def test_rgb_point_cloud_has_six_channels():
    task = collect.make_task("lift", "gripper", collect.TaskConfig(use_rgb_cloud=True, num_points=512))
    obs, _ = task.reset(seed=0)
    assert obs["point_cloud"].shape == (512, 6)
    assert obs["point_cloud"][:, 3:].max() > 100  # 0-255 colours, DP3's convention
    task.close()


def test_bad_input_is_refused_with_a_clear_message():
    with pytest.raises(UnknownTaskError, match="unknown task 'stack'"):
        collect.make_task("stack")
    with pytest.raises(UnknownRobotError, match="unknown robot"):
        collect.make_task("lift", "kuka")
    with pytest.raises(UnknownTaskError, match="task 'drill' is for robot allegro, not 'gripper'"):
        collect.make_task("drill", "gripper")
    with pytest.raises(WorkcellError, match="control_hz"):
        collect.TaskConfig(control_hz=0)
    with pytest.raises(WorkcellError, match="action_mode"):
        collect.TaskConfig(action_mode="velocity")
    task = collect.make_task("lift", config=collect.TaskConfig(render=False))
    task.reset(seed=0)
    with pytest.raises(WorkcellError, match="must have 7 values"):
        task.step(np.zeros(3))
    with pytest.raises(WorkcellError, match="NaN"):
        task.step(np.full(7, np.nan))


def test_pour_expert_sets_the_bowl_down_away_from_where_it_picked_it_up():
    """The return leg must not revisit the way out (a two-frame policy cannot tell them apart): the bowl ends beside
    the container, far from its start, and the TCP never stands still twice at the pick-up spot."""
    task = collect.make_task("pour", "gripper", collect.TaskConfig(render=False))
    for seed in (0, 3):
        task.reset(seed=seed)
        start = task.data.body("bowl").xpos.copy()
        box = task.data.body("container").xpos.copy()
        expert = task.make_expert()
        expert.reset()
        tcp = []
        while not expert.done:
            task.step(expert.act())
            tcp.append(task.tcp_pose()[0])
        end = task.data.body("bowl").xpos
        assert task.is_success()
        assert np.linalg.norm((end - start)[:2]) > 0.05
        assert abs(end[0] - box[0]) < 0.02 and 0.12 < box[1] - end[1] < 0.2
        tcp = np.array(tcp)
        near_pickup = np.linalg.norm(tcp[:, :2] - (start[:2] + [0.0, -0.055]), axis=1) < 0.03
        first_leave = np.argmin(near_pickup[np.argmax(near_pickup):]) + np.argmax(near_pickup)
        assert not near_pickup[first_leave:].any(), "the expert came back to the pick-up spot"


def _drive(task, expert, steps: int, check=None) -> None:
    """Step ``task`` with ``expert``'s actions until it is done (at most ``steps``), checking each action."""
    for _ in range(steps):
        action = expert.act()
        if check is not None:
            check(action)
        task.step(action)
        if expert.done:
            break


def test_the_expert_takes_over_from_any_state_mid_episode():
    """`WaypointExpert.resume` continues at the phase the robot is on: from the start it begins at the first phase;
    with the cube grasped it does not let go; either way the task ends solved."""
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    task.reset(seed=4)
    expert = task.make_expert()
    assert expert.resume() == 0
    expert.reset()
    for _ in range(30):  # above, down, and the gripper closing on the cube
        task.step(expert.act())
    resumed = task.make_expert()
    k = resumed.resume()
    assert k >= 2, k  # a closed-tool phase at the grasp: the grasp is kept
    def never_opens(action):
        assert action[6] < 0.5 * (task.tool_low[0] + task.tool_high[0])

    _drive(task, resumed, 40, never_opens)
    assert task.is_success()
    task.close()


def test_an_expert_taking_over_off_its_path_measures_from_the_start_and_goes_back_to_the_approach():
    """The stand-in operator measures the TCP against the plan from where the rollout began (not from where the TCP
    is now, which made every deviation zero); `resume` from a TCP 5 cm beside the descent goes back to the approach
    pose above the cube (the descent's first waypoint) instead of cutting across to the cube at its height, then
    down, and the task ends solved; on the path it continues the descent."""
    from dp3_toolkit.collect.sim import SimRobot
    from dp3_toolkit.collect.takeover import ExpertOperator

    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    task.reset(seed=4)
    robot = SimRobot.from_task(task, seed=4)
    op = ExpertOperator(task)
    op.requests(robot.state(), 0)  # the rollout's first step: where it began
    origin = op.plan_path()[0]
    expert = task.make_expert()
    expert.reset()
    for _ in range(14 + 5):  # to the approach pose above the cube, then halfway down
        task.step(expert.act())
    pos, rot = task.tcp_pose()
    assert op.deviation() < 0.01
    assert task.make_expert().resume(start=origin) == 1  # on the path: the descent goes on
    for _ in range(8):  # 5 cm sideways, the gripper open
        task.step(task.pose_action(pos + [0.0, 0.05, 0.0], rot, task.tool_high))
    off, _ = task.tcp_pose()
    assert 0.04 < op.deviation() < 0.06, op.deviation()
    resumed = task.make_expert()
    assert resumed.resume(start=origin) == 0  # back to the approach pose first
    above = op.plan_path()[1]  # the first waypoint: above the cube
    closest = np.inf
    for _ in range(80):
        task.step(resumed.act())
        closest = min(closest, float(np.linalg.norm(task.tcp_pose()[0] - above)))
        if resumed.done:
            break
    assert closest < 0.01 and task.is_success()
    robot.close()
    task.close()


def test_the_intervention_rules_fire_in_turn_and_each_one_can_be_turned_off():
    """A TCP held 5 cm beside the plan: the default rule steps in for the distance after its patience; with the
    distance rule off it steps in once the TCP has stood still for ``stuck_steps``; with that off too only when the
    task is still unsolved at ``stall`` of the steps — an operator who steps in only where the policy fails."""
    from dp3_toolkit.collect.sim import SimRobot
    from dp3_toolkit.collect.takeover import ExpertOperator, InterventionRule

    fired = {}
    for name, rule in {"default": InterventionRule(), "stuck": InterventionRule(distance=0),
                       "stall": InterventionRule(distance=0, stuck_steps=0, stall=0.5)}.items():
        task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
        task.reset(seed=4)
        robot = SimRobot.from_task(task, seed=4)
        op = ExpertOperator(task, rule, max_steps=60)
        pos, rot = task.tcp_pose()
        for step in range(60):
            if op.requests(robot.state(), step):
                fired[name] = (step, op.reason)
                break
            task.step(task.pose_action(pos + [0.0, 0.05, 0.0], rot, task.tool_high))
        robot.close()
        task.close()
    assert fired["default"][1].endswith("off the expert's plan for 3 steps") and fired["default"][0] < 15, fired
    assert fired["stuck"][1].startswith("stuck:") and 15 <= fired["stuck"][0] < 30, fired
    assert fired["stall"] == (30, "no success after 30 of 60 steps"), fired


def test_a_snapshot_puts_the_episode_back_bit_for_bit():
    """`Task.restore(Task.snapshot())`: the same actions after it give the same physics states, exactly."""
    task = collect.make_task("drill", "allegro", collect.TaskConfig(render=False))
    task.reset(seed=3)
    expert = task.make_expert()
    expert.reset()
    for _ in range(30):  # the hand over the barrel and closing: contacts and warm starts in play
        task.step(expert.act())
    snap, steps = task.snapshot(), task.steps
    actions, states = [], []
    for _ in range(40):
        actions.append(expert.act())
        task.apply(actions[-1])
        states.append(np.concatenate([task.data.qpos, task.data.qvel, task.data.ctrl]))
    task.restore(snap)
    assert task.steps == steps
    for action, state in zip(actions, states):
        task.apply(action)
        np.testing.assert_array_equal(np.concatenate([task.data.qpos, task.data.qvel, task.data.ctrl]), state)
    task.close()


def _knock_the_cube_off(task) -> None:
    """The cube, pushed off its pedestal, lying on the table 9 cm further along +y (the scene of a failed
    correction measured in bench/RESULTS.md)."""
    import mujoco

    from dp3_toolkit.collect.sim.tasks.drill import CUBE_HALF

    pos, _ = task.body_pose("cube")
    task.set_free_body("cube", np.array([pos[0], pos[1] + 0.09, CUBE_HALF]), np.array([1.0, 0.0, 0.0, 0.0]))
    mujoco.mj_forward(task.model, task.data)
    for _ in range(3):  # settle on the table
        task.step(task.pose_action(*task.tcp_pose(), task._tool_cmd))


@pytest.mark.parametrize("knocked", [False, True])
def test_the_stand_in_gives_up_on_a_scene_its_correction_would_not_finish(knocked):
    """A policy that stalls at home: with the cube on its pedestal the stand-in's look-ahead (its correction
    played out in a snapshot) solves the drill task and it takes over; with the cube knocked onto the table its
    plan drives the drill into the table, so it gives up — leaves the rollout alone, says why, and watches no more —
    and the simulation is left exactly as it was. ``give_up=False`` steps in all the same (the old operator)."""
    from dp3_toolkit.collect.sim import SimRobot
    from dp3_toolkit.collect.takeover import ExpertOperator, InterventionRule

    task = collect.make_task("drill", "allegro", collect.TaskConfig(render=False))
    task.reset(seed=2)
    robot = SimRobot.from_task(task, seed=2)
    if knocked:
        _knock_the_cube_off(task)
    rule = InterventionRule(distance=0, stuck_steps=0, stall=0.1)
    op = ExpertOperator(task, rule, max_steps=task.max_steps)
    hold = task.pose_action(*task.tcp_pose(), task._tool_cmd)
    asked = []
    for step in range(20):
        before = (task.data.qpos.copy(), task.data.qvel.copy(), task.steps)
        asked.append(op.requests(robot.state(), step))
        assert np.array_equal(task.data.qpos, before[0]) and np.array_equal(task.data.qvel, before[1])
        assert task.steps == before[2]
        if asked[-1]:
            break
        task.step(hold)
    fired = int(0.1 * task.max_steps)
    if knocked:
        assert not any(asked) and op.gave_up and len(asked) == 20, asked
        assert op.reason.startswith("gave up (no success after") and "would not finish" in op.reason
        always = ExpertOperator(task, InterventionRule(distance=0, stuck_steps=0, stall=0.1, give_up=False),
                                max_steps=task.max_steps)
        always.requests(robot.state(), 0)
        assert always.requests(robot.state(), fired) == ["toggle"] and not always.gave_up
        op.reset()
        assert not op.gave_up and op.reason == ""  # a new rollout is watched again
    else:
        assert asked[-1] == ["toggle"] and len(asked) == fired + 1 and not op.gave_up
        assert _operator_solves(op, task, robot)  # and the correction it foresaw solves the task
    robot.close()
    task.close()


def _operator_solves(op, task, robot) -> bool:
    """Hand the operator control (bumpless) and step its actions until the task is solved or the budget ends."""
    op.begin(robot.state(), task.home_rotation)
    for _ in range(task.max_steps):
        task.step(op.command(robot.state(), robot.period))
        if task.is_success():
            return True
    return False


def test_the_stand_in_backs_off_to_the_approach_where_continuing_the_grasp_would_miss():
    """A trained policy's rollout (drill, scene 251012: its first 99 actions, recorded by dp3-deploy in
    bench/corrections.sh's stuck-only round) ends with the open hand at the barrel's height beside a drill it has
    nudged. `resume` continues the descent and grasp from there, which misses the drill; the stand-in's
    look-ahead finds that, backs off to the approach above the drill (the earlier open-hand phase), and the
    correction it then drives solves the task."""
    from pathlib import Path

    from dp3_toolkit.collect.sim import SimRobot
    from dp3_toolkit.collect.takeover import ExpertOperator, InterventionRule

    actions = np.load(Path(__file__).parent / "data" / "drill_policy_missed_grasp_seed251012.npy").astype(float)
    task = collect.make_task("drill", "allegro", collect.TaskConfig(render=False))
    robot = SimRobot.from_task(task, seed=251012)
    origin = task.tcp_pose()[0].copy()
    op = ExpertOperator(task, InterventionRule(distance=0, stuck_steps=0, stall=0.9), max_steps=task.max_steps)
    for step, action in enumerate(actions):
        assert op.requests(robot.state(), step) == []
        task.step(action)
    snap = task.snapshot()
    plain = task.make_expert()
    assert plain.resume(start=origin) == 1 and plain.retries == [1, 0]  # the descent, else the approach
    for _ in range(task.max_steps):
        task.apply(plain.act())
    assert not task.is_success()  # continuing the grasp misses
    task.restore(snap)
    assert op.requests(robot.state(), len(actions)) == ["toggle"] and not op.gave_up
    assert _operator_solves(op, task, robot) and op.phase == 0  # from the approach
    robot.close()
    task.close()


def test_the_drill_expert_taking_over_with_the_drill_in_hand_keeps_it():
    """The Allegro hand's open and grasp postures have the same mean joint position (the claw's fingers close while
    its thumb opens), so the hand's state is the nearer of the phases' postures, not the side of the range's
    midpoint. With the drill grasped and the lift begun (it runs up the descent's line), `resume` continues the lift
    with the hand closed instead of going back up to the approach pose with it open, and the task ends solved."""
    task = collect.make_task("drill", "allegro", collect.TaskConfig(render=False))
    task.reset(seed=1)
    expert = task.make_expert()
    expert.reset()
    for _ in range(16 + 10 + 8 + 2 + 3):  # above the barrel, down, the hand closing, holding, 3 steps of the lift
        task.step(expert.act())
    lo, hi = np.asarray(task.tool_low, float), np.asarray(task.tool_high, float)
    closed = np.asarray(task._tool_cmd, float).copy()
    resumed = task.make_expert()
    assert resumed.resume() >= 2  # a closed-hand phase, not the approach (0) or the descent (1) on the same line
    opened = np.asarray(expert._phases[0]()[2], float)
    def stays_closed(action):
        hand = action[-len(lo):]
        assert np.linalg.norm((hand - closed) / (hi - lo)) < np.linalg.norm((hand - opened) / (hi - lo))

    _drive(task, resumed, 80, stays_closed)
    assert task.is_success()
    task.close()


def test_an_expert_taking_over_an_empty_grasp_opens_and_grasps_again():
    """A policy that closed the gripper beside the cube (nothing in its fingers): `resume` does not lift the empty
    gripper — the closed phases' posture is what the tool shows, but the fingers reached their command, which an
    object in them prevents — it opens, grasps the cube and lifts it."""
    task = collect.make_task("lift", "gripper", collect.TaskConfig(render=False))
    task.reset(seed=4)
    cube, _ = task.body_pose("cube")
    _, rot = task.tcp_pose()
    for _ in range(20):  # to 4 cm beside the cube at its height, then shut
        task.step(task.pose_action(cube + [0.0, 0.04, 0.01], rot, task.tool_high))
    for _ in range(10):
        task.step(task.pose_action(cube + [0.0, 0.04, 0.01], rot, task.tool_low))
    assert task.agent_pos()[-1] < 0.002  # closed on nothing
    resumed = task.make_expert()
    assert resumed.resume() <= 1  # an open-gripper phase: the approach or the descent
    _drive(task, resumed, 80)
    assert task.is_success()
    task.close()
