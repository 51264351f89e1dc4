import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import sb3_road.envs
from sb3_road.envs import ENV_IDS, adroit_env_id, maze_env_id
from sb3_road.envs.scores import kitchen_score, normalized_score, reference_normalized_score, success_rate, task_kind
from sb3_road.envs.wrappers import GoalReachingWrapper, KitchenSuccessWrapper

DATA_DIR = "../shared/data/hand_dapg"


def _data_dir():
    from sb3_road.datasets.cli import default_data_dir

    path = default_data_dir()
    if path is None:
        pytest.skip(f"hand_dapg data not found at {DATA_DIR}")
    return path


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_env_reset_step(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert info["is_success"] is False
    assert env.spec.max_episode_steps is not None
    raw_space = env.unwrapped.observation_space
    assert env.observation_space.shape == (gym.spaces.flatdim(raw_space),)
    env.action_space.seed(0)
    for _ in range(3):
        obs, reward, _, _, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs)
        assert "is_success" in info
        if "kitchen" not in env_id:
            # sparse goal tasks: reward is the success flag
            assert reward == float(info["is_success"])
    env.close()


def test_env_ids_documented():
    assert maze_env_id("point", "medium") == "sb3_road/PointMaze-Medium-Eval-v0"
    assert maze_env_id("ant", "large") == "sb3_road/AntMaze-Large-Eval-v0"
    assert adroit_env_id("pen") == "sb3_road/pen-binary-v0"
    assert {"sb3_road/kitchen-v0", "sb3_road/kitchen-mixed-v0", "sb3_road/hammer-binary-v0"} <= set(ENV_IDS)
    # re-registering on a second import is harmless
    assert sb3_road.envs._register_all() == ENV_IDS


def test_import_is_light():
    code = (
        "import sys, sb3_road.envs; "
        "assert 'gymnasium_robotics' not in sys.modules, 'gymnasium_robotics imported'; "
        "assert 'minari' not in sys.modules, 'minari imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_sb3_road_does_not_import_envs():
    code = "import sys, sb3_road; assert 'sb3_road.envs' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_maze_eval_fixed_start_goal(maze):
    from sb3_road.envs.maze import EVAL_CELLS

    env = gym.make(maze_env_id("point", maze))
    unwrapped = env.unwrapped
    start_cell, goal_cell = EVAL_CELLS[maze]
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        raw = gym.spaces.unflatten(unwrapped.observation_space, obs)
        assert tuple(unwrapped.maze.cell_xy_to_rowcol(raw["desired_goal"])) == goal_cell
        assert tuple(unwrapped.maze.cell_xy_to_rowcol(raw["achieved_goal"])) == start_cell
        # flattened exactly like FlattenObservation over the Dict space (keys sorted)
        np.testing.assert_array_equal(obs, gym.spaces.flatten(unwrapped.observation_space, raw))
        np.testing.assert_array_equal(obs[:2], raw["achieved_goal"])


def test_antmaze_reaches_goal():
    env = gym.make(maze_env_id("ant", "umaze"))
    env.reset(seed=0)
    ant = env.unwrapped
    qpos = ant.ant_env.data.qpos.copy()
    qvel = np.zeros_like(ant.ant_env.data.qvel)
    qpos[:2] = ant.goal
    ant.ant_env.set_state(qpos, qvel)
    _, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert info["is_success"] and reward == 1.0 and terminated and not truncated


class _DenseFlipEnv(gym.Env):
    """Dense reward of the wrong sign, success from step 3 on and never terminated by itself."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, dtype=np.float32), -100.0 * self.t, False, False, {"success": self.t >= 3}


def test_binary_reward_and_termination():
    env = GoalReachingWrapper(_DenseFlipEnv())
    _, info = env.reset()
    assert info["is_success"] is False
    rewards, terminations = [], []
    for _ in range(3):
        _, reward, terminated, _, info = env.step(np.zeros(1))
        rewards.append(reward)
        terminations.append(terminated)
    assert rewards == [0.0, 0.0, 1.0]
    assert terminations == [False, False, True]
    assert info["is_success"] is True


def test_door_binary_expert_success_rule():
    from sb3_road.datasets.adroit import DAPGPolicy
    from sb3_road.envs.adroit import door_success_from_observation

    policy = DAPGPolicy.load(_data_dir(), "door")
    env = gym.make(adroit_env_id("door"))
    obs, _ = env.reset(seed=3)
    rewards = []
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        rewards.append(reward)
        # the observation-based rule used for the human demos agrees with the environment
        assert bool(door_success_from_observation(obs)) == info["success"]
        if terminated or truncated:
            break
    assert terminated and info["is_success"]
    assert sum(rewards) == 1.0 and rewards[-1] == 1.0


class _DummyKitchen(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (1,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))
    tasks_to_complete = {"microwave", "kettle"}

    def reset(self, *, seed=None, options=None):
        self.done = []
        return np.zeros(1, dtype=np.float32), {}

    def step(self, action):
        new = ["microwave", "kettle"][len(self.done)]
        self.done.append(new)
        return np.zeros(1, dtype=np.float32), 1.0, len(self.done) == 2, False, {"episode_task_completions": list(self.done)}


def test_kitchen_success_counting():
    env = KitchenSuccessWrapper(_DummyKitchen())
    _, info = env.reset()
    assert info["is_success"] is False
    _, _, _, _, info = env.step(np.zeros(1))
    assert info["num_subtasks_solved"] == 1 and info["is_success"] is False
    _, _, terminated, _, info = env.step(np.zeros(1))
    assert info["num_subtasks_solved"] == 2 and info["is_success"] is True and terminated


def test_normalized_scores():
    assert success_rate([True, False, False, True]) == 0.5
    assert kitchen_score([4, 2, 0, 1]) == pytest.approx(7 / 16)
    np.testing.assert_allclose(reference_normalized_score([0.0, 50.0, 100.0], 0.0, 100.0), [0.0, 0.5, 1.0])
    assert normalized_score("sb3_road/AntMaze-Large-Eval-v0", [1.0, 0.0, 0.0, 0.0]) == 0.25
    assert normalized_score("sb3_road/door-binary-v0", [0.0, 1.0], successes=[False, True]) == 0.5
    assert normalized_score("sb3_road/kitchen-v0", [4.0, 2.0]) == 0.75
    assert normalized_score("HalfCheetah-v5", [-280.178953, 12135.0]) == pytest.approx(0.5)
    assert normalized_score("HalfCheetah-v5", [110.0], ref_min_score=10.0, ref_max_score=210.0) == pytest.approx(0.5)
    assert task_kind("sb3_road/pen-binary-v0") == "goal"
    assert normalized_score("AdroitHandPen-v1", [3076.8331017826877]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="Reference scores are unknown"):
        normalized_score("Pendulum-v1", [1.0])
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        kitchen_score([5])
    with pytest.raises(ValueError, match="at least one"):
        success_rate([])


def test_kitchen_mujoco_guard():
    from sb3_road.envs.kitchen import check_mujoco_for_kitchen

    check_mujoco_for_kitchen("3.11.0")
    check_mujoco_for_kitchen("2.3.7")
    with pytest.raises(ValueError, match=r"mujoco<3\.12"):
        check_mujoco_for_kitchen("3.12.0")
    with pytest.raises(ValueError, match="get_joint_qpos"):
        check_mujoco_for_kitchen("4.0.1")
