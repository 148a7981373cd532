"""The reactive experts: recovery from perturbations, goals that depend on state (not time), states
with no sound action, and the robots robosuite names (built without cameras, panda unless said)."""

from __future__ import annotations

import numpy as np
import pytest

from modattn_data.errors import ConfigError
from modattn_data.sim.episode import SETTLE_STEPS, reset_episode
from modattn_data.sim.experts import YAW_LEAD, action_yaw_range, make_expert, rotation_to_rpy, rpy_to_rotation
from modattn_data.sim.robots import ROBOTS, robot_info
from modattn_data.sim.scene import make_env
from modattn_data.sim.tasks import TaskMonitor

STEP_CAP = 400


@pytest.fixture(scope="module")
def env():
    e = make_env("panda", cameras=())
    yield e
    e.close()


def _start(env, task: str, target: str, seed: int):
    """The recorder's episode start: seeded layout, settle, then the expert and the task monitor."""
    reset_episode(env, seed)
    hold = make_expert(task, env, target).hold_action()
    for _ in range(SETTLE_STEPS):
        env.step(hold)
    expert = make_expert(task, env, target, np.random.default_rng(seed))
    return expert, TaskMonitor(task, target).start(env)


def _run(env, expert, monitor, until=None, goals: list | None = None) -> None:
    """Step the expert until done (or until `until(expert)` holds); its goals go to `goals`."""
    for _ in range(STEP_CAP):
        if expert.done() or (until is not None and until(expert)):
            return
        goal = expert.goal()
        if goals is not None:
            goals.append(goal)
        env.step(expert.to_controller(goal))
        monitor.update(env)


def _ee(env) -> np.ndarray:
    env.sim.forward()
    return env.world_to_base(env.grip_site_pos_world())


def _free_direction(expert, point_xy: np.ndarray, distance: float) -> np.ndarray:
    """The horizontal unit direction (of 16) whose point at `distance` has the most clearance."""
    best, best_c = None, -np.inf
    for a in np.linspace(-np.pi, np.pi, 16, endpoint=False):
        d = np.array([np.cos(a), np.sin(a)])
        p = point_xy + d * distance
        c = expert.clearance(p[None]) - 0.3 * max(0.0, np.linalg.norm(p) - 0.65)  # stay within reach
        if c > best_c:
            best, best_c = d, c
    return best


def test_recovers_when_the_arm_is_pushed_off_its_path(env):
    """Mid-approach, a displaced goal drives the arm 5 cm sideways for 8 steps; the expert then
    brings it back over the target and still picks it."""
    expert, monitor = _start(env, "pick", "coke", seed=11)
    _run(env, expert, monitor, until=lambda e: e.phase in ("lower", "descend"))
    assert expert.phase in ("lower", "descend")
    before = _ee(env)
    d = _free_direction(expert, before[:2], 0.05)
    push = np.concatenate([before + np.array([d[0], d[1], 0.0]) * 0.05, expert.goal()[3:6], [-1.0]])
    for _ in range(8):
        env.step(expert.to_controller(push))
        monitor.update(env)
    assert np.linalg.norm(_ee(env)[:2] - before[:2]) > 0.035
    n_phases = len(expert.plan.info["phases"])
    _run(env, expert, monitor)
    assert not expert.failed
    assert monitor.success, monitor.last
    # It went back to aligning over the target before going down again.
    later = [p for _, p in expert.plan.info["phases"][n_phases:]]
    assert {"align", "lower", "above"} & set(later) and "lift" in later


def test_push_recovers_when_the_arm_is_lifted_off_the_push_line(env):
    """While pushing, the arm is driven 5 cm up and back off the line for 8 steps; the expert comes
    back behind the target at push height and completes the push."""
    expert, monitor = _start(env, "push", "coke", seed=6)
    _run(env, expert, monitor, until=lambda e: e.phase == "push" and monitor.last["moved"] > 0.01)
    assert expert.phase == "push"
    before = _ee(env)
    d = np.array([*expert.direction, 0.0])
    off = before - 0.03 * d + np.array([0.0, 0.0, 0.04])
    push = np.concatenate([off, expert.goal()[3:6], [1.0]])
    for _ in range(8):
        env.step(expert.to_controller(push))
        monitor.update(env)
    assert np.linalg.norm(_ee(env) - before) > 0.035
    _run(env, expert, monitor)
    assert not expert.failed, (expert.failure, monitor.last, expert.plan.info)
    assert monitor.success, monitor.last
    assert [p for _, p in expert.plan.info["phases"]].count("push") >= 2


@pytest.mark.parametrize("task,target,seed", [("pick", "cube", 3), ("putdown", "pepsi", 5)])
def test_recovers_when_the_target_moves_after_the_approach(env, task, target, seed):
    """When the gripper is over the target, the target is moved 5 cm (its free joint set in the
    simulator): the expert re-targets it where it now is, and the task still succeeds."""
    expert, monitor = _start(env, task, target, seed)
    _run(env, expert, monitor, until=lambda e: e.phase == "descend")
    assert expert.phase == "descend"
    obj = env.objects[target]
    qpos = np.array(env.sim.data.get_joint_qpos(obj.joints[0]))
    d = _free_direction(expert, expert.object_pos(target)[:2], 0.05)
    d_world = env.base_pose[:3, :3] @ np.array([d[0], d[1], 0.0])
    qpos[:3] += 0.05 * d_world
    env.sim.data.set_joint_qpos(obj.joints[0], qpos)
    env.sim.data.set_joint_qvel(obj.joints[0], np.zeros(6))
    env.sim.forward()
    moved_to = expert.object_pos(target)[:2].copy()
    _run(env, expert, monitor, until=lambda e: e.phase == "lift")
    # Grasped where it was moved to (it did not slide back under the old grasp point).
    assert expert.phase == "lift"
    assert np.linalg.norm(expert.object_pos(target)[:2] - moved_to) < 0.015
    _run(env, expert, monitor)
    assert not expert.failed
    assert monitor.success, monitor.last


def _picks_without_rising(env, expert, monitor, start_z: float) -> None:
    """From here the expert grasps without going back up (no ``rise`` or ``lower`` phase, the grip
    site never above `start_z` + 5 mm), then lifts the target: the pick succeeds."""
    n_phases, top_z = len(expert.plan.info["phases"]), start_z
    while not expert.done() and expert.phase not in ("lift", "hold"):
        env.step(expert.to_controller(expert.goal()))
        monitor.update(env)
        top_z = max(top_z, _ee(env)[2])
    later = [p for _, p in expert.plan.info["phases"][n_phases:]]
    assert "rise" not in later and "lower" not in later, later
    assert top_z < start_z + 0.005
    _run(env, expert, monitor)
    assert not expert.failed
    assert monitor.success, monitor.last


def test_off_centre_low_goes_on_to_the_grasp_point(env):
    """A grip site brought down 3 cm off the target's axis across the closing axis (the target still
    between the open pads), as a policy leaves it: the expert corrects on the way down (``centre``)
    instead of rising back to the pre-grasp point, and picks the target."""
    expert, monitor = _start(env, "pick", "cube", seed=3)
    _run(env, expert, monitor, until=lambda e: e.phase == "descend")
    s = expert.read_state()
    side = np.array([-np.sin(s.ee_yaw), np.cos(s.ee_yaw)])
    side = side if expert.clearance((s.obj[:2] + 0.05 * side)[None]) > expert.clearance((s.obj[:2] - 0.05 * side)[None]) else -side
    low = np.array([*(s.obj[:2] + 0.03 * side), expert.grasp_z(s) + 0.02])
    for _ in range(40):  # drive it there, gripper open
        env.step(expert.to_controller(np.concatenate([low, expert.goal()[3:6], [-1.0]])))
        monitor.update(env)
    s = expert.read_state()
    assert abs(float((s.obj[:2] - s.ee[:2]) @ side)) > 0.025 and not s.touched
    assert expert.pads_clear(s, expert.best_grasp_yaw(expert.finger_reach, s))
    assert expert.decide(s)[0] == "centre"
    _picks_without_rising(env, expert, monitor, s.ee[2])


def test_a_pad_over_the_edge_slides_off_it_in_place(env):
    """Brought down 2.5 cm off the target's axis along the closing axis (the nearer pad over the
    target's edge): the expert slides onto the axis at that height (``shift``), then goes down, never
    rising, and picks the target."""
    expert, monitor = _start(env, "pick", "cube", seed=3)
    _run(env, expert, monitor, until=lambda e: e.phase == "descend")
    s = expert.read_state()
    axis = np.array([np.cos(s.ee_yaw), np.sin(s.ee_yaw)])
    axis = axis if expert.clearance((s.obj[:2] + 0.06 * axis)[None]) > expert.clearance((s.obj[:2] - 0.06 * axis)[None]) else -axis
    low = np.array([*(s.obj[:2] + 0.025 * axis), expert.grasp_z(s) + 0.03])
    for _ in range(40):
        env.step(expert.to_controller(np.concatenate([low, expert.goal()[3:6], [-1.0]])))
        monitor.update(env)
    s = expert.read_state()
    assert expert.pad_room(s, s.ee_yaw) < 0, "the nearer pad should be over the target's edge"
    assert expert.decide(s)[0] == "shift"
    _picks_without_rising(env, expert, monitor, s.ee[2])


def test_grasp_yaw_is_the_nearest_safe_one(env):
    """A can (any yaw grasps it) with room around it: the grasp yaw is the one the fingers already
    have, whatever it is (modulo the half turn the fingers are symmetric under)."""
    expert, _ = _start(env, "pick", "pepsi", seed=4)
    s = expert.read_state()
    for turn in (0.0, 0.25, -0.5):
        s.ee_yaw = expert.home_yaw + turn
        cands = expert.grasp_yaw_candidates(s.obj_yaw)
        nearest = min(abs(np.angle(np.exp(2j * (s.ee_yaw - c)))) / 2 for c in cands)
        yaw = expert.best_grasp_yaw(expert.finger_reach, s)
        assert abs(np.angle(np.exp(2j * (yaw - s.ee_yaw)))) / 2 <= nearest + 1e-6


@pytest.mark.parametrize("target,seed", [("milk", 2), ("bread", 9)])
def test_putdown_always_turns_counter_clockwise(env, target, seed):
    """The sense of the put-down's turn does not depend on the start pose (which a policy no longer
    sees once the target is lifted): counter-clockwise, a quarter turn, and the task succeeds. The
    goals' yaw stays in the arm's `action_yaw_range` and never jumps, where the milk's turn (seed 2)
    takes the fingers through the Euler yaw's +-pi."""
    expert, monitor = _start(env, "putdown", target, seed)
    lo, hi = expert.turnable
    start = expert.start_obj_yaw
    goals: list = []
    _run(env, expert, monitor, goals=goals)
    assert not expert.failed and monitor.success, (expert.failure, monitor.last)
    turned = float(np.angle(np.exp(1j * (expert.object_yaw(target) - start))))
    assert 0.9 < turned < 2.2, turned  # counter-clockwise, about a quarter turn
    assert lo <= expert.near_home(expert.plan.info["grasp_yaw"]) <= hi
    yaw = np.array([g[5] for g in goals])
    low, high = action_yaw_range(env)
    assert low <= yaw.min() and yaw.max() < high
    assert np.abs(np.diff(yaw)).max() <= 2 * YAW_LEAD + 1e-3  # continuous: no 2pi jump
    if target == "milk":
        assert yaw.max() > np.pi  # the turn that an Euler yaw in (-pi, pi] would have wrapped


def test_rpy_yaw_in_the_given_range():
    """`rotation_to_rpy` gives the same rotation with its yaw in [yaw_low, yaw_low + 2pi)."""
    for yaw in (-3.0, -0.5, 1.0, 3.1, 4.0, 4.6):
        rpy = rotation_to_rpy(rpy_to_rotation(np.array([np.pi, 0.0, yaw])), yaw_low=-np.pi / 2)
        assert -np.pi / 2 <= rpy[2] < 1.5 * np.pi
        np.testing.assert_allclose(rpy_to_rotation(rpy), rpy_to_rotation(np.array([np.pi, 0.0, yaw])), atol=1e-9)
        assert abs(np.angle(np.exp(1j * (rpy[2] - yaw)))) < 1e-9


def test_goal_depends_on_state_not_time(env):
    """The same simulator state gives the same goal: asked twice, asked again after the episode
    went on and the state was restored, and asked of a fresh expert."""
    expert, _ = _start(env, "pick", "milk", seed=2)
    for _ in range(12):
        env.step(expert.to_controller(expert.goal()))
    saved = env.sim.get_state().flatten()
    g1 = expert.goal()
    g2 = expert.goal()
    np.testing.assert_array_equal(g1, g2)
    for _ in range(25):
        env.step(expert.to_controller(expert.goal()))
    g_later = expert.goal()
    assert np.linalg.norm(g_later[:3] - g1[:3]) > 0.01  # the state (and so the goal) did change
    env.sim.set_state_from_flattened(saved)
    env.sim.forward()
    np.testing.assert_allclose(expert.goal(), g1, atol=1e-6)
    fresh = make_expert("pick", env, "milk")
    np.testing.assert_allclose(fresh.goal(), g1, atol=1e-6)
    # Goals move at bounded speed: never more than the lead from the grip site.
    assert np.linalg.norm(g1[:3] - _ee(env)) < 0.06


def test_a_state_with_no_sound_action_is_reported(env):
    """The target knocked off the table: the expert says so, is done, and holds the arm."""
    expert, _ = _start(env, "pick", "bread", seed=4)
    for _ in range(5):
        env.step(expert.to_controller(expert.goal()))
    assert not expert.failed and not expert.done()
    obj = env.objects["bread"]
    qpos = np.array(env.sim.data.get_joint_qpos(obj.joints[0]))
    qpos[:3] = [0.0, 0.9, 0.3]  # beside the table, below its top
    env.sim.data.set_joint_qpos(obj.joints[0], qpos)
    env.sim.forward()
    goal = expert.goal()
    assert expert.failed and "off the table" in expert.failure
    assert expert.done()
    assert expert.plan.info["failure"] == expert.failure
    np.testing.assert_allclose(goal[:3], _ee(env), atol=1e-6)
    assert goal[6] == -1.0


@pytest.mark.parametrize("robot", ["iiwa", "jaco", "sawyer"])
def test_robosuite_arms_by_name_build_and_pick(robot):
    """robosuite's other arms build by name (sawyer included) and their expert picks a cube."""
    info = robot_info(robot)
    if info.unsupported:
        with pytest.raises(ConfigError, match="panda"):
            make_env(robot, cameras=())
        return
    e = make_env(robot, cameras=())
    try:
        expert, monitor = _start(e, "pick", "cube", seed=3)
        _run(e, expert, monitor)
        assert monitor.success, (robot, monitor.last, expert.plan.info)
    finally:
        e.close()


def test_unknown_robot_is_a_config_error():
    with pytest.raises(ConfigError, match="valid robots"):
        robot_info("r2d2")
    assert set(ROBOTS) >= {"panda", "ur5e", "kinova3", "iiwa", "jaco", "sawyer"}
