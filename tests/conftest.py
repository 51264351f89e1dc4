import importlib
import os
from types import ModuleType

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from sb3_road import OfflineDataset


class PointEnv(gym.Env):
    """A 2-D point that moves by its action; reward 1 and termination within 0.2 of the goal (1, 1)."""

    def __init__(self, max_steps: int = 20, action_high: float = 1.0):
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float32)
        self.action_space = spaces.Box(-action_high, action_high, (2,), np.float32)
        self.max_steps = max_steps
        self.scale = 0.2 / action_high

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.position = np.zeros(2, dtype=np.float32)
        self.steps = 0
        return self.position.copy(), {}

    def step(self, action):
        self.position = (self.position + self.scale * np.clip(action, self.action_space.low, self.action_space.high)).astype(
            np.float32
        )
        self.steps += 1
        success = bool(np.linalg.norm(self.position - 1.0) < 0.2)
        return self.position.copy(), float(success), success, self.steps >= self.max_steps, {"is_success": success}


def make_point_dataset(n_episodes: int = 20, seed: int = 0, action_high: float = 1.0) -> OfflineDataset:
    """Noisy goal-directed episodes of PointEnv: about half of them reach the goal."""
    rng = np.random.default_rng(seed)
    env = PointEnv(action_high=action_high)
    columns = {key: [] for key in ("obs", "act", "rew", "next", "term", "trunc")}
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=episode)
        noise = 0.5 if episode % 2 else 2.0
        while True:
            action = np.clip((1.0 - obs) * 3 + noise * rng.standard_normal(2), -1, 1) * action_high
            next_obs, reward, terminated, truncated, _ = env.step(action.astype(np.float32))
            for key, value in zip(columns, (obs, action, reward, next_obs, terminated, truncated)):
                columns[key].append(value)
            obs = next_obs
            if terminated or truncated:
                break
    return dataset_from_columns(columns, ref_min_score=0.0, ref_max_score=1.0)


def dataset_from_columns(columns: dict[str, list], **kwargs) -> OfflineDataset:
    """
    :param columns: lists of ``obs, act, rew, next, term, trunc`` per transition
    :param kwargs: further arguments of ``OfflineDataset.from_arrays`` (reference scores)
    :return: the dataset
    """
    return OfflineDataset.from_arrays(
        observations=np.array(columns["obs"]),
        actions=np.array(columns["act"], dtype=np.float32),
        rewards=np.array(columns["rew"]),
        terminals=np.array(columns["term"]),
        timeouts=np.array(columns["trunc"]),
        next_observations=np.array(columns["next"]),
        **kwargs,
    )


def import_or_fail_in_ci(name: str) -> ModuleType:
    """
    Import a package that the ``tests`` extra declares. Where it is missing, the tests that need it are skipped on
    a developer's machine, but in CI (``CI=true``) the import error stands: a broken install must fail, not skip.

    :param name: the module
    :return: the module
    """
    if os.environ.get("CI", "").lower() in ("true", "1"):
        return importlib.import_module(name)
    return pytest.importorskip(name, reason=f"{name} (declared by the `tests` extra) is not installed")


#: PointEnv under a gymnasium id, for the config / CLI / rl-zoo3 paths that take env ids
POINT_ENV_ID = "sb3_road_test/Point-v0"
if POINT_ENV_ID not in gym.registry:
    gym.register(POINT_ENV_ID, entry_point=PointEnv)


@pytest.fixture
def npz_dataset(tmp_path):
    """A small PointEnv dataset written as an .npz file (with reference scores 0 and 1); its path."""
    path = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=10).to_npz(path)
    return path


@pytest.fixture
def point_env():
    return PointEnv()


@pytest.fixture
def point_dataset():
    return make_point_dataset()


@pytest.fixture(autouse=True)
def _local_minari_store(tmp_path_factory, monkeypatch):
    # tests never touch ~/.minari and never download
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
    os.environ.pop("MINARI_REMOTE", None)


if "PYTEST_XDIST_WORKER" in os.environ:
    # two pytest workers on two cores: one torch thread each, no oversubscription
    import torch

    torch.set_num_threads(1)
