"""The robots the recorder knows, by the short names used on the command line."""

from __future__ import annotations

from dataclasses import dataclass

from modattn_data.errors import ConfigError


@dataclass(frozen=True)
class RobotInfo:
    name: str  # short name, e.g. "panda"
    robosuite_name: str  # robosuite's robot class name, e.g. "Panda"
    tested: bool  # covered by the test suite and the expert-reliability table
    description: str
    gripper: str = "default"  # robosuite gripper class; "default" = the robot's own default
    arm_dof: int = 7  # arm joints (observation.state has arm_dof + 1 entries: joints + gripper)
    scene_robot: str | None = None  # robosuite robot the scene builds, when not robosuite_name itself
    unsupported: str | None = None  # why the scene refuses this robot (None: it works)


ROBOTS: dict[str, RobotInfo] = {
    r.name: r
    for r in [
        RobotInfo("panda", "Panda", True, "Franka Emika Panda, 7 joints, Panda gripper", "PandaGripper"),
        # robosuite 1.5.1's Robotiq 2F-85 stops half-closed (about 6 cm) on MuJoCo 3.8, so it cannot
        # hold the cans or the cube; the 2F-140 closes fully.
        RobotInfo("ur5e", "UR5e", True, "Universal Robots UR5e, 6 joints, Robotiq 2F-140", "Robotiq140Gripper", 6),
        RobotInfo("kinova3", "Kinova3", True, "Kinova Gen3, 7 joints, Robotiq 2F-140", "Robotiq140Gripper"),
        RobotInfo("iiwa", "IIWA", False, "KUKA LBR iiwa, 7 joints, Robotiq 2F-140 (untested)"),
        # MuJoCo 3.8 does not compile robosuite 1.5.1's Sawyer as shipped (visual meshes too thin for
        # inertia); the scene builds an equivalent model with shell inertia on those meshes.
        RobotInfo("sawyer", "Sawyer", False, "Rethink Sawyer, 7 joints, Rethink gripper (untested)",
                  scene_robot="SawyerShellInertia"),
        RobotInfo("jaco", "Jaco", False, "Kinova Jaco, 7 joints, Jaco three-finger gripper (untested)",
                  unsupported="its three-finger gripper does not hold the cans and the bottle: they tilt and slip "
                  "out while lifted (expert pick success 6 of 10 seeded episodes, benchmarks/expert_success.py)"),
    ]
}

TESTED_ROBOTS = tuple(n for n, r in ROBOTS.items() if r.tested)


def robot_info(name: str) -> RobotInfo:
    """Look a robot up by short name (case-insensitive; robosuite names are accepted too)."""
    key = name.strip().lower()
    for info in ROBOTS.values():
        if key in (info.name, info.robosuite_name.lower()):
            return info
    raise ConfigError(f"unknown robot {name!r}; valid robots: {', '.join(ROBOTS)}")


def supported_robot(name: str) -> RobotInfo:
    """`robot_info`, refusing up front a robot the scene cannot work with, with the reason."""
    info = robot_info(name)
    if info.unsupported:
        working = ", ".join(n for n, r in ROBOTS.items() if not r.unsupported)
        raise ConfigError(f"robot {info.name!r} is not supported: {info.unsupported}; robots that work: {working}")
    return info
