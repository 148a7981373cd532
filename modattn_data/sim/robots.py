"""The robots the recorder knows, by the short names used on the command line."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RobotInfo:
    name: str  # short name, e.g. "panda"
    robosuite_name: str  # robosuite's robot class name, e.g. "Panda"
    tested: bool  # covered by the test suite and the expert-reliability table
    description: str
    gripper: str = "default"  # robosuite gripper class; "default" = the robot's own default
    arm_dof: int = 7  # arm joints (observation.state has arm_dof + 1 entries: joints + gripper)


ROBOTS: dict[str, RobotInfo] = {
    r.name: r
    for r in [
        RobotInfo("panda", "Panda", True, "Franka Emika Panda, 7 joints, Panda gripper", "PandaGripper"),
        # robosuite 1.5.1's Robotiq 2F-85 stops half-closed (about 6 cm) on MuJoCo 3.8, so it cannot
        # hold the cans or the cube; the 2F-140 closes fully.
        RobotInfo("ur5e", "UR5e", True, "Universal Robots UR5e, 6 joints, Robotiq 2F-140", "Robotiq140Gripper", 6),
        RobotInfo("kinova3", "Kinova3", True, "Kinova Gen3, 7 joints, Robotiq 2F-140", "Robotiq140Gripper"),
        RobotInfo("iiwa", "IIWA", False, "KUKA LBR iiwa, 7 joints, Robotiq 2F-140 (untested)"),
        RobotInfo("sawyer", "Sawyer", False, "Rethink Sawyer, 7 joints, Rethink gripper (untested)"),
        RobotInfo("jaco", "Jaco", False, "Kinova Jaco, 7 joints, Jaco three-finger gripper (untested)"),
    ]
}

TESTED_ROBOTS = tuple(n for n, r in ROBOTS.items() if r.tested)


def robot_info(name: str) -> RobotInfo:
    """Look a robot up by short name (case-insensitive; robosuite names are accepted too)."""
    key = name.strip().lower()
    for info in ROBOTS.values():
        if key in (info.name, info.robosuite_name.lower()):
            return info
    raise ValueError(f"unknown robot {name!r}; valid robots: {', '.join(ROBOTS)}")
