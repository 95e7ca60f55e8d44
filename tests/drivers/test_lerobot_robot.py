"""The stand-in LeRobot robot (drivers/sim/lerobot_robot.py) plays its episode's disturbance:
driven only through LeRobot's robot surface (``get_observation`` / ``send_action``), a C4 box
falls into the right arm's way at its scripted time, in the real MuJoCo world and its images."""

from __future__ import annotations

import numpy as np

from drivers.sim.episode import EpisodeConfig
from drivers.sim.lerobot_robot import SimLeRobot

C4 = EpisodeConfig(
    task="both", scenario="C4", variant="box", target_arm="right", seed=4, seconds=4.0
)


def _hold(robot: SimLeRobot) -> dict[str, float]:
    """The action that keeps every joint where it is now."""
    return robot.layout.raw_state(robot.joint_positions())


def test_a_c4_obstacle_appears_through_the_robot_surface_at_its_scripted_time():
    with SimLeRobot(C4) as robot:
        assert not robot.cell.scenario_ready  # planned before the first action moves the world
        hold = _hold(robot)
        robot.send_action(hold)
        plan = robot.cell.scenario.plan
        assert robot.cell.scenario_ready and plan.obstacles == ["obstacle"]
        t_on = float(plan.t_onset)
        assert 1.0 <= t_on <= 3.0
        present_at = None
        before = None
        while robot.cell.time < t_on + 0.5:
            truth = robot.cell.truth({})
            if truth.arms["right"].event_present and present_at is None:
                present_at, box = robot.cell.time, truth.arms["right"].obstacle_box
            if present_at is None and robot.cell.time > t_on - 0.1:
                before = robot.get_observation()["top"]
            robot.send_action(hold)
        assert present_at is not None, "the obstacle never appeared"
        assert t_on <= present_at <= t_on + 2 / 30  # the frame its drop is scheduled for
        after = robot.get_observation()["top"]
    assert before is not None and after.shape == before.shape == (480, 640, 3)
    diff = np.abs(after.astype(np.int16) - before.astype(np.int16)).max(axis=2)
    x0, y0, x1, y1 = (int(round(v)) for v in box)
    inside = np.zeros(diff.shape, bool)
    inside[max(y0, 0) : y1, max(x0, 0) : x1] = True
    # the box shows in the top image where the world's truth says it is; the held arms and the
    # rest of the table stay as they were
    assert (diff[inside] > 30).mean() > 0.2
    assert (diff[~inside] > 30).mean() < 0.01


def test_a_new_connect_plans_the_same_disturbance_again():
    robot = SimLeRobot(C4)
    onsets = []
    for _ in range(2):
        robot.connect()
        assert not robot.cell.scenario_ready
        robot.send_action(_hold(robot))
        onsets.append(float(robot.cell.scenario.plan.t_onset))
    robot.disconnect()
    assert onsets[0] == onsets[1]


def test_a_clean_episode_has_no_disturbance():
    with SimLeRobot(EpisodeConfig(task="both", scenario="C1", seed=4, seconds=2.0)) as robot:
        hold = _hold(robot)
        for _ in range(5):
            robot.send_action(hold)
        truth = robot.cell.truth({})
        assert robot.cell.scenario.plan.obstacles == []
        assert not any(a.event_present for a in truth.arms.values())
