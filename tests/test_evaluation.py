"""The Evaluator: its episodes run side by side, are all counted, and are fixed by the run's seed and the step."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC

from sb3_road.config import BuildInfo
from sb3_road.training import Evaluator


class RandomStartEnv(gym.Env):
    """One-step episodes that start at a random point of [-1, 1]^2; the return is the start's x, success is x > 0."""

    def __init__(self):
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.start = self.np_random.uniform(-1.0, 1.0, 2).astype(np.float32)
        return self.start, {}

    def step(self, action):
        x = float(self.start[0])
        return self.start, x, True, False, {"is_success": x > 0}


def starts_of(seed: int, n: int) -> list[float]:
    """The x of the first ``n`` starts of one environment copy seeded with ``seed`` (the later ones unseeded)."""
    env = RandomStartEnv()
    xs = [float(env.reset(seed=seed)[0][0])]
    xs += [float(env.reset()[0][0]) for _ in range(n - 1)]
    return xs


@pytest.fixture
def evaluator_of():
    made = []

    def make(n_episodes, n_envs=None, seed=3):
        info = BuildInfo(config={"env": "RandomStart"}, algorithm_kwargs={}, make_env=RandomStartEnv)
        evaluator = Evaluator(info, n_episodes, seed, n_envs)
        made.append(evaluator)
        return evaluator

    yield make
    for evaluator in made:
        evaluator.close()


@pytest.fixture(scope="module")
def model():
    return SAC("MlpPolicy", RandomStartEnv(), seed=0, device="cpu")


@pytest.mark.parametrize("n_episodes, n_envs", [(7, 3), (5, 1), (4, 4), (30, None)])
def test_every_episode_is_counted_once_from_the_seeded_copies(evaluator_of, model, n_episodes, n_envs):
    evaluator = evaluator_of(n_episodes, n_envs)
    copies = evaluator.env.num_envs
    assert copies == (min(n_episodes, 20) if n_envs is None else n_envs)
    _, mean_return, success_rate = evaluator(model, step=1_000)
    # SB3's evaluate_policy gives copy i (n + i) // copies episodes: the first ones after seeding it with base + i
    base = evaluator.episode_seed(1_000)
    xs = [x for i in range(copies) for x in starts_of(base + i, (n_episodes + i) // copies)]
    assert len(xs) == n_episodes
    assert mean_return == pytest.approx(np.mean(xs), abs=1e-6)
    assert success_rate == pytest.approx(np.mean([x > 0 for x in xs]))


def test_the_step_and_the_seed_fix_the_episodes(evaluator_of, model):
    evaluator = evaluator_of(6)
    first = evaluator(model, step=500)
    assert evaluator(model, step=2_000) != first  # another step, other start states
    assert evaluator(model, step=500) == first  # the same step again: the same episodes (nothing carried over)
    assert evaluator_of(6)(model, step=500) == first  # a fresh evaluator (a resumed run) evaluates the same way
    assert evaluator_of(6, seed=4)(model, step=500) != first  # another run seed, other episodes
