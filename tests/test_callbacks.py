"""Tests of MixingCallback / ROADCallback: the mixing strategy wired to a MixedReplayBuffer during real, tiny runs."""

import csv

import gymnasium as gym
import numpy as np
import pytest
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure

from sb3_road import CQL, CalQL
from sb3_road.common.buffers import MixedReplayBuffer
from sb3_road.common.callbacks import MixingCallback, ROADCallback
from sb3_road.common.datasets import OfflineDataset
from sb3_road.mixing import UCB, Decreasing, Fixed, SlidingWindowUCB, Uniform

EPISODE = 20  # steps per episode of the short Pendulum


def short_pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=EPISODE)


def random_dataset(n_episodes: int = 10, ref_scores: tuple[float, float] | None = None, seed: int = 0) -> OfflineDataset:
    """Random-action Pendulum transitions, episodes of EPISODE steps."""
    env = short_pendulum()
    env.action_space.seed(seed)
    observations, actions, rewards, next_observations, terminals, timeouts = [], [], [], [], [], []
    for episode in range(n_episodes):
        obs, _ = env.reset(seed=seed + episode)
        for t in range(EPISODE):
            action = env.action_space.sample()
            next_obs, reward, terminated, _, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            next_observations.append(next_obs)
            terminals.append(terminated)
            timeouts.append(t == EPISODE - 1)
            obs = next_obs
    ref_min, ref_max = ref_scores if ref_scores is not None else (None, None)
    return OfflineDataset.from_arrays(
        observations=np.array(observations),
        actions=np.array(actions),
        rewards=np.array(rewards),
        terminals=np.array(terminals),
        timeouts=np.array(timeouts),
        next_observations=np.array(next_observations),
        ref_min_score=ref_min,
        ref_max_score=ref_max,
    )


class RecordingMixedReplayBuffer(MixedReplayBuffer):
    """A real MixedReplayBuffer that also records, for each batch, (online size, offline_fraction, offline rows)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.batches: list[tuple[int, float, int]] = []

    def sample(self, batch_size, env=None):
        samples = super().sample(batch_size, env)
        online_size = self.buffer_size if self.full else self.pos
        self.batches.append((online_size, self.offline_fraction, int(samples.is_offline.sum())))
        return samples


def make_model(algo=SAC, dataset=None, buffer_class=MixedReplayBuffer, mode="mixed", seed=0, **kwargs):
    dataset = random_dataset() if dataset is None else dataset
    return algo(
        "MlpPolicy",
        short_pendulum(),
        replay_buffer_class=buffer_class,
        replay_buffer_kwargs=dict(dataset=dataset, offline_fraction=0.5, mode=mode),
        learning_starts=EPISODE,
        batch_size=32,
        policy_kwargs=dict(net_arch=[32, 32]),
        seed=seed,
        **kwargs,
    )


def fraction_in_play(history, final, step):
    """The fraction a gradient step after `step` env steps used: the first interval ending after it, else the last."""
    for end, m, _ in history:
        if end > step:
            return m
    return final


@pytest.mark.parametrize("algo", [SAC, TD3, TQC, CrossQ, CQL, CalQL])
def test_batches_follow_the_callback(algo):
    extra = dict(cql_n_actions=2) if algo in (CQL, CalQL) else {}
    model = make_model(algo, buffer_class=RecordingMixedReplayBuffer, **extra)
    callback = ROADCallback(seed=0)
    model.learn(6 * EPISODE, callback=callback)
    buffer = model.replay_buffer
    # one update per finished episode; UCB's first picks visit different arms
    assert [step for step, _, _ in callback.history] == [EPISODE * (k + 1) for k in range(6)]
    assert len({m for _, m, _ in callback.history}) >= 3
    assert callback.strategy.arm_counts() is not None and sum(callback.strategy.arm_counts()) == 6
    assert buffer.offline_fraction == callback.mixing_ratio
    assert len(buffer.batches) == 6 * EPISODE - EPISODE  # one batch per env step after learning_starts
    fractions = []
    for online_size, fraction, n_offline in buffer.batches:
        expected = fraction_in_play(callback.history, callback.mixing_ratio, online_size)
        assert fraction == expected
        assert n_offline == round(expected * 32)
        fractions.append(fraction)
    assert len(set(fractions)) >= 3  # the fraction did change during learn()


def test_rewards_are_episode_returns_and_normalized():
    model = make_model()
    callback = MixingCallback(Uniform(seed=1))
    model.learn(4 * EPISODE, callback=callback)
    returns = [info["r"] for info in model.ep_info_buffer]
    assert callback.reward == "return"  # no reference scores -> raw returns
    assert [r for _, _, r in callback.history] == pytest.approx(returns)

    model = make_model(dataset=random_dataset(ref_scores=(-300.0, -100.0)))
    callback = MixingCallback(Uniform(seed=1))  # default reward: normalized, since the dataset has refs
    model.learn(4 * EPISODE, callback=callback)
    returns = np.array([info["r"] for info in model.ep_info_buffer])
    assert callback.reward == "normalized_return"
    assert [r for _, _, r in callback.history] == pytest.approx((returns + 300.0) / 200.0)
    assert callback.strategy.history == [[m, r] for _, m, r in callback.history]


def test_interval_of_several_episodes_averages_them():
    model = make_model()
    callback = MixingCallback(UCB(seed=0), update_every_episodes=2)
    model.learn(6 * EPISODE, callback=callback)
    returns = [info["r"] for info in model.ep_info_buffer]
    assert [step for step, _, _ in callback.history] == [2 * EPISODE, 4 * EPISODE, 6 * EPISODE]
    assert [r for _, _, r in callback.history] == pytest.approx(np.mean(np.reshape(returns, (3, 2)), axis=1))


def test_update_every_steps():
    model = make_model()
    callback = MixingCallback(UCB(seed=0), update_every_steps=30)
    model.learn(90, callback=callback)
    returns = [info["r"] for info in model.ep_info_buffer]  # episodes end at 20, 40, 60, 80
    assert [step for step, _, _ in callback.history] == [30, 60, 90]
    assert [r for _, _, r in callback.history] == pytest.approx([returns[0], np.mean(returns[1:3]), returns[3]])


def vec_model(n_envs: int) -> SAC:
    """SAC on ``n_envs`` short Pendulums with a MixedReplayBuffer; it trains once every env has ended an episode."""
    return SAC(
        "MlpPolicy",
        make_vec_env(short_pendulum, n_envs=n_envs),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=random_dataset()),
        learning_starts=n_envs * EPISODE,
        batch_size=32,
        policy_kwargs=dict(net_arch=[32, 32]),
        seed=0,
    )


def test_several_envs():
    model = vec_model(n_envs=2)
    callback = ROADCallback(seed=0, update_every_episodes=2)
    model.learn(6 * EPISODE, callback=callback)
    # both envs end their episodes at the same step: one update per pair, over 2 env steps per step
    returns = [info["r"] for info in model.ep_info_buffer]
    assert [step for step, _, _ in callback.history] == [2 * EPISODE, 4 * EPISODE, 6 * EPISODE]
    assert [r for _, _, r in callback.history] == pytest.approx(np.mean(np.reshape(returns, (3, 2)), axis=1))
    assert model.replay_buffer.offline_fraction == callback.mixing_ratio


def test_step_intervals_keep_to_their_grid_with_several_envs():
    # 4 envs add 4 steps a step: intervals of 10 steps end at the first step at or past 10, 20, 30, ... (12, 20,
    # 32, 40), not 12 steps after the last end each time (12, 24, 36, 48)
    model = vec_model(n_envs=4)
    callback = MixingCallback(UCB(seed=0), update_every_steps=10)
    model.learn(4 * EPISODE * 2, callback=callback)  # episodes end at env steps 80 and 160 (all 4 envs at once)
    assert [step for step, _, _ in callback.history] == [80, 160]  # the intervals with a finished episode
    assert callback._interval_start == 160


def test_no_finished_episode_means_no_update():
    model = make_model()
    callback = MixingCallback(UCB(seed=0), update_every_steps=5)
    model.learn(3 * EPISODE, callback=callback)
    # intervals of 5 steps: only those that contain an episode's end update
    assert [step for step, _, _ in callback.history] == [EPISODE, 2 * EPISODE, 3 * EPISODE]
    assert sum(callback.strategy.arm_counts()) == 3


class SuccessEveryOtherEpisode(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.episodes = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            info["is_success"] = self.episodes % 2 == 1
            self.episodes += 1
        return obs, reward, terminated, truncated, info


def test_success_reward():
    model = SAC(
        "MlpPolicy",
        SuccessEveryOtherEpisode(short_pendulum()),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=random_dataset()),
        learning_starts=EPISODE,
        batch_size=32,
        policy_kwargs=dict(net_arch=[32, 32]),
        seed=0,
    )
    callback = MixingCallback(Fixed(0.2), reward="success")
    model.learn(4 * EPISODE, callback=callback)
    assert [r for _, _, r in callback.history] == [0.0, 1.0, 0.0, 1.0]
    assert model.replay_buffer.offline_fraction == 0.2

    callback = MixingCallback(Fixed(0.2), reward="success")
    with pytest.raises(ValueError, match="is_success"):
        make_model().learn(2 * EPISODE, callback=callback)


def test_decreasing_reads_progress():
    model = make_model()
    callback = MixingCallback(Decreasing())
    model.learn(5 * EPISODE, callback=callback)
    total = 5 * EPISODE
    chosen = [*[m for _, m, _ in callback.history][1:], callback.mixing_ratio]
    expected = [max(0.5 * (1 - step / total), 0.1) for step, _, _ in callback.history]
    assert chosen == pytest.approx(expected)
    assert callback.history[0][1] == 0.5  # at t = 0


def test_logger_records(tmp_path):
    model = make_model()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = ROADCallback(seed=0)
    model.learn(4 * EPISODE, callback=callback, log_interval=1)
    with open(tmp_path / "progress.csv") as file_handler:
        rows = list(csv.DictReader(file_handler))
    assert len(rows) == 4
    for key in ["road/mixing_ratio", "road/reward"] + [
        f"road/{kind}/{arm}" for kind in ("value", "count") for arm in (0.1, 0.5)
    ]:
        assert key in rows[0], key
    assert [float(row["road/mixing_ratio"]) for row in rows] == [
        *[m for _, m, _ in callback.history][1:],
        callback.mixing_ratio,
    ]
    assert [float(row["road/reward"]) for row in rows] == pytest.approx([r for _, _, r in callback.history])
    assert sum(float(rows[-1][f"road/count/{arm}"]) for arm in (0.1, 0.2, 0.3, 0.4, 0.5)) == 4


@pytest.mark.parametrize(
    "make_callback",
    [lambda seed: ROADCallback(seed=seed), lambda seed: MixingCallback(SlidingWindowUCB(window=3, seed=seed))],
)
def test_resume_makes_the_same_next_choices(tmp_path, make_callback):
    # uninterrupted: 8 episodes in one learn()
    uninterrupted = make_callback(0)
    make_model(seed=3).learn(8 * EPISODE, callback=uninterrupted)
    # interrupted after 4 episodes and a half; the state goes through a JSON file into a fresh callback
    model = make_model(seed=3)
    first = make_callback(0)
    model.learn(4 * EPISODE + EPISODE // 2, callback=first)
    first.save_mixing_state(tmp_path / "mixing.json")
    resumed = make_callback(777)  # another seed: everything must come from the file
    resumed.load_mixing_state(tmp_path / "mixing.json")
    assert resumed.mixing_ratio == first.mixing_ratio
    model.learn(8 * EPISODE - model.num_timesteps, callback=resumed, reset_num_timesteps=False)
    assert resumed.history == uninterrupted.history
    assert resumed.mixing_ratio == uninterrupted.mixing_ratio
    assert resumed.strategy.state_dict() == uninterrupted.strategy.state_dict()


def test_resumed_callback_keeps_its_choice_at_training_start():
    model = make_model()
    first = ROADCallback(seed=0)
    model.learn(3 * EPISODE, callback=first)
    resumed = ROADCallback(seed=123)
    resumed.load_state_dict(first.state_dict())
    model.replay_buffer.offline_fraction = 0.0
    model.learn(1, callback=resumed, reset_num_timesteps=False)
    assert model.replay_buffer.offline_fraction == first.mixing_ratio
    assert resumed.history == first.history


def test_bad_buffer_and_mode():
    model = SAC("MlpPolicy", short_pendulum(), learning_starts=EPISODE, policy_kwargs=dict(net_arch=[32]))
    with pytest.raises(ValueError, match="MixedReplayBuffer"):
        model.learn(10, callback=ROADCallback())
    with pytest.raises(ValueError, match="MixedReplayBuffer"):
        PPO("MlpPolicy", short_pendulum(), n_steps=16, batch_size=16).learn(16, callback=ROADCallback())
    with pytest.raises(ValueError, match="'buffer'"):
        make_model(mode="buffer").learn(10, callback=ROADCallback())
    with pytest.raises(ValueError, match="reference scores"):
        make_model().learn(10, callback=ROADCallback(reward="normalized_return"))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(update_every_episodes=0), "update_every_episodes"),
        (dict(update_every_episodes=-1), "update_every_episodes"),
        (dict(update_every_episodes=1.5), "update_every_episodes"),
        (dict(update_every_steps=0), "update_every_steps"),
        (dict(update_every_episodes=1, update_every_steps=10), "not both"),
        (dict(reward="returns"), "reward"),
        (dict(arms=()), "arms"),
        (dict(arms=(0.5, 1.5)), "arms"),
        (dict(c=-1.0), "`c`"),
    ],
)
def test_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        ROADCallback(**kwargs)


def test_road_callback_defaults():
    # the paper's arms and c; UCB1's bonus unless the printed Eq. 3 is asked for (the study's choice)
    strategy = ROADCallback(seed=0).strategy
    assert (strategy.arms, strategy.c, strategy.bonus) == ((0.1, 0.2, 0.3, 0.4, 0.5), 1.0, "ucb1")
    assert ROADCallback(bonus="paper").strategy.bonus == "paper"


def test_bad_strategy_and_state():
    with pytest.raises(ValueError, match="strategy"):
        MixingCallback("road")
    state = ROADCallback(seed=0).state_dict()
    with pytest.raises(ValueError, match="update_every_episodes"):
        ROADCallback(update_every_episodes=2).load_state_dict(state)
    with pytest.raises(ValueError, match="strategy"):
        MixingCallback(Uniform()).load_state_dict(state)
    # the saved bandit's settings and reward must be the new one's: its counts and values were made with them
    with pytest.raises(ValueError, match=r"bonus='ucb1', c=1.0; this one has bonus='paper', c=5.0"):
        ROADCallback(bonus="paper", c=5).load_state_dict(state)
    saved = {**state, "reward": "return"}
    with pytest.raises(ValueError, match="rewards are 'return', this callback's 'success'"):
        ROADCallback(reward="success").load_state_dict(saved)
    callback = ROADCallback(seed=0)  # reward resolved at learn(): a dataset with reference scores gives normalized_return
    callback.load_state_dict(saved)
    with pytest.raises(ValueError, match="rewards are 'return', this callback's 'normalized_return'"):
        make_model(dataset=random_dataset(ref_scores=(-1000.0, 0.0))).learn(EPISODE, callback=callback)


def _uniform_choices(model_seed: int, callback_seed: int | None) -> list[float]:
    """The fractions a Uniform spec callback put in play during a real learn() of a seeded model."""
    from sb3_road.zoo import MixingSpecCallback
    from tests.conftest import PointEnv, make_point_dataset

    model = CQL(
        "MlpPolicy",
        PointEnv(max_steps=4),
        replay_buffer_kwargs=dict(dataset=make_point_dataset(n_episodes=4)),
        policy_kwargs=dict(net_arch=[8]),
        batch_size=8,
        cql_n_actions=2,
        learning_starts=0,
        train_freq=1,
        gradient_steps=1,
        seed=model_seed,
        device="cpu",
    )
    callback = MixingSpecCallback("uniform", seed=callback_seed, update_every_episodes=1, reward="success")
    model.learn(24, callback=callback)
    assert len(callback.history) == 6  # one update per 4-step episode
    return [m for _, m, _ in callback.history] + [callback.mixing_ratio]


def test_mixing_spec_callback_takes_its_seed_from_the_model():
    from_model = _uniform_choices(model_seed=7, callback_seed=None)
    assert from_model == _uniform_choices(model_seed=7, callback_seed=7)
    # a given seed wins over the model's, and another seed gives other choices (5 arms, 7 picks)
    assert from_model != _uniform_choices(model_seed=7, callback_seed=8)
    assert _uniform_choices(model_seed=8, callback_seed=None) == _uniform_choices(model_seed=7, callback_seed=8)
