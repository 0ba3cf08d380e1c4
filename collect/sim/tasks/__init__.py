"""The task registry: built-in tasks by name, and each robot's default task."""

from __future__ import annotations

from dp3_toolkit.collect.errors import UnknownTaskError
from dp3_toolkit.collect.sim.robots import Robot, get_robot
from dp3_toolkit.collect.sim.tasks.base import Expert, Task, TaskConfig, WaypointExpert
from dp3_toolkit.collect.sim.tasks.drill import Drill
from dp3_toolkit.collect.sim.tasks.hand_lift import HandLift
from dp3_toolkit.collect.sim.tasks.lift import Lift
from dp3_toolkit.collect.sim.tasks.pour import Pour

TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (Lift, Pour, HandLift, Drill)}
DEFAULT_TASK: dict[str, str] = {"gripper": "lift", "allegro": "hand_lift"}


def list_tasks(robot: str | None = None) -> list[str]:
    """Task names, optionally only those the given robot can do."""
    if robot is None:
        return sorted(TASKS)
    r = get_robot(robot)
    return sorted(n for n, c in TASKS.items() if r.name in c.robots or r.kind in c.robots)


def default_task(robot: str) -> str:
    r = get_robot(robot)
    return DEFAULT_TASK.get(r.name) or DEFAULT_TASK.get(r.kind) or list_tasks(robot)[0]


def make_task(name: str, robot: str | Robot | None = None, config: TaskConfig | None = None) -> Task:
    """Build the task ``name`` for ``robot`` (default: the task's first robot)."""
    try:
        cls = TASKS[name]
    except KeyError:
        raise UnknownTaskError(f"unknown task {name!r}; choose one of: {', '.join(sorted(TASKS))}") from None
    return cls(robot if robot is not None else cls.robots[0], config)


__all__ = ["Expert", "Task", "TaskConfig", "WaypointExpert", "default_task", "list_tasks", "make_task"]
