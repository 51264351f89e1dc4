"""
Adroit datasets from the real hand_dapg data (``../shared/data/hand_dapg``): the 25 human door demonstrations
and the DAPG expert policies for door, pen and relocate. The loaders take the folder's path.
"""

import os
import zipfile
from typing import Any

import numpy as np

from sb3_road.datasets.writer import Episode, make_episode

POLICY_TASKS = ("door", "pen", "relocate")
DEMO_FILE = "door-v0_demos.npz"
_POLICY_KEYS = ("W0", "b0", "W1", "b1", "W2", "b2", "in_shift", "in_scale", "out_shift", "out_scale", "log_std")
_DEMO_KEYS = ("observations", "actions", "rewards", "episode_lengths")

#: Standard deviation of the Gaussian noise that degrades the expert in the "cloned"-like sets, per task.
#: Chosen so that the noisy rollouts succeed in only part of the episodes (see docs/tasks.md for the rates).
DEGRADED_NOISE = {"door": 0.2, "pen": 0.6, "relocate": 0.2}


def _load_npz(path: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not os.path.isfile(path):
        raise ValueError(f"Missing data file {path}: pass --data-dir pointing at the hand_dapg folder (see its README)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: np.asarray(data[key]) for key in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(f"Corrupt data file {path} ({error}); restore it from the hand_dapg folder") from error
    missing = [key for key in keys if key not in arrays]
    if missing:
        raise ValueError(f"Corrupt or wrong data file {path}: missing arrays {missing}; restore it from hand_dapg")
    return arrays


class DAPGPolicy:
    """
    A DAPG expert policy of hand_dapg: a tanh MLP with input normalisation and output scaling; its mean
    action, clipped to [-1, 1].

    :param params: arrays ``W0, b0, W1, b1, W2, b2, in_shift, in_scale, out_shift, out_scale, log_std``
    """

    def __init__(self, params: dict[str, np.ndarray]) -> None:
        self.params = {key: np.asarray(value, dtype=np.float64) for key, value in params.items()}

    @classmethod
    def load(cls, data_dir: str, task: str) -> "DAPGPolicy":
        """
        :param data_dir: the hand_dapg folder
        :param task: ``"door"``, ``"pen"`` or ``"relocate"``
        """
        if task not in POLICY_TASKS:
            raise ValueError(f"No DAPG policy for {task!r}: hand_dapg has {list(POLICY_TASKS)}")
        return cls(_load_npz(os.path.join(data_dir, f"{task}-v0_policy.npz"), _POLICY_KEYS))

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        p = self.params
        x = (np.asarray(obs, dtype=np.float64) - p["in_shift"]) / (p["in_scale"] + 1e-8)
        x = np.tanh(x @ p["W0"].T + p["b0"])
        x = np.tanh(x @ p["W1"].T + p["b1"])
        return np.clip((x @ p["W2"].T + p["b2"]) * p["out_scale"] + p["out_shift"], -1.0, 1.0)


def load_door_demos(data_dir: str) -> list[dict[str, np.ndarray]]:
    """
    The 25 recorded human door demonstrations, split into episodes.

    :param data_dir: the hand_dapg folder
    :return: one dict per demonstration with ``observations``, ``actions``, ``rewards`` (the recorded dense reward)
    """
    data = _load_npz(os.path.join(data_dir, DEMO_FILE), _DEMO_KEYS)
    lengths = data["episode_lengths"].astype(np.int64)
    if lengths.sum() != len(data["observations"]) or len(data["actions"]) != len(data["observations"]):
        raise ValueError(f"Corrupt {DEMO_FILE}: episode_lengths do not add up to the number of steps")
    ends = np.cumsum(lengths)
    starts = ends - lengths
    keys = ("observations", "actions", "rewards")
    return [{key: data[key][start:end] for key in keys} for start, end in zip(starts, ends, strict=True)]


def door_human_episodes(data_dir: str, max_steps: int | None = None) -> list[Episode]:
    """
    The human door demonstrations as binary-reward episodes. The transitions are the recorded ones
    (``o_t, a_t, o_{t+1}``, so a demonstration of T observations gives T - 1 transitions); the reward is
    recomputed from the recorded observations by the door's own success rule (hinge angle >= 1.35):
    1 on the first transition whose next observation is a success, where the episode then terminates, as in
    ``sb3_road/door-binary-v0``; a demonstration that never opens the door ends truncated.

    :param data_dir: the hand_dapg folder
    :param max_steps: stop adding demonstrations once this many transitions are reached (None: all 25)
    :return: episodes
    """
    from sb3_road.envs.adroit import door_success_from_observation

    episodes = []
    total = 0
    for demo in load_door_demos(data_dir):
        observations = demo["observations"].astype(np.float64)
        success = door_success_from_observation(observations[1:])
        length = int(np.argmax(success)) + 1 if success.any() else len(observations) - 1
        rewards = np.zeros(length)
        terminations = np.zeros(length, dtype=bool)
        truncations = np.zeros(length, dtype=bool)
        if success.any():
            rewards[-1] = 1.0
            terminations[-1] = True
        else:
            truncations[-1] = True
        episodes.append(
            Episode(
                observations=observations[: length + 1],
                actions=np.clip(demo["actions"][:length], -1.0, 1.0).astype(np.float32),
                rewards=rewards,
                terminations=terminations,
                truncations=truncations,
                success=bool(success.any()),
            )
        )
        total += length
        if max_steps is not None and total >= max_steps:
            break
    return episodes


def rollout_episodes(
    task: str,
    policy: Any,
    num_steps: int,
    seed: int,
    action_noise: float = 0.0,
    progress: Any = None,
) -> list[Episode]:
    """
    Roll a policy out in ``sb3_road/<task>-binary-v0`` (reward 1 at success, termination there).

    :param task: ``"door"``, ``"pen"`` or ``"relocate"``
    :param policy: callable observation -> action
    :param num_steps: total number of transitions (the last episode is cut short, truncated)
    :param seed: reset seeds are ``seed * 100_003 + episode index``; the noise generator is seeded with ``seed``
    :param action_noise: standard deviation of Gaussian noise added to the actions (then clipped)
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :return: episodes
    """
    from sb3_road.envs.adroit import ADROIT_MAX_EPISODE_STEPS, make_adroit_binary

    env = make_adroit_binary(task)
    rng = np.random.default_rng(seed)
    horizon = ADROIT_MAX_EPISODE_STEPS[task]
    episodes = []
    steps = 0
    index = 0
    while steps < num_steps:
        obs, _ = env.reset(seed=seed * 100_003 + index)
        index += 1
        observations, actions, rewards, terminations = [obs], [], [], []
        success = False
        for _ in range(min(horizon, num_steps - steps)):
            action = policy(obs)
            if action_noise > 0:
                action = np.clip(action + rng.normal(0.0, action_noise, size=action.shape), -1.0, 1.0)
            obs, reward, terminated, _, info = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(float(reward))
            terminations.append(bool(terminated))
            success = bool(info["is_success"])
            if terminated:
                break
        truncations = [False] * len(rewards)
        if not terminations[-1]:
            truncations[-1] = True
        episodes.append(make_episode(observations, actions, rewards, terminations, truncations, success=success))
        steps += len(rewards)
        if progress is not None:
            progress(len(rewards))
    env.close()
    return episodes


def low_quality(episodes: list[Episode], mode: str, quantile: float = 0.75, gamma: float = 0.99) -> list[Episode]:
    """
    Lower-quality copies of a dataset (ROAD, section 5.4 and Figure 7).

    - ``"quantile"``: keep the episodes whose discounted return (``gamma``) ranks in the lowest ``quantile``
      fraction (ties in dataset order). With binary rewards this keeps the failures first, then the slowest
      successes, so some reward remains when more than ``1 - quantile`` of the episodes succeed.
    - ``"zero"``: keep only the zero-reward transitions: every rewarded step is dropped (an episode that loses
      its final step ends truncated there), so the data hold no success at all.

    :param episodes: the source episodes
    :param mode: ``"quantile"`` or ``"zero"``
    :param quantile: fraction of the episodes kept by ``"quantile"``
    :param gamma: discount of the returns ranked by ``"quantile"``
    :return: the filtered episodes
    """
    if mode == "quantile":
        if not 0.0 < quantile <= 1.0:
            raise ValueError(f"quantile must lie in (0, 1], got {quantile}")
        scores = np.array([np.sum(ep.rewards * gamma ** np.arange(len(ep))) for ep in episodes])
        order = np.argsort(scores, kind="stable")
        keep = np.sort(order[: max(1, int(np.floor(quantile * len(episodes))))])
        return [episodes[k] for k in keep]
    if mode == "zero":
        from sb3_road.datasets.writer import slice_observations

        result = []
        for ep in episodes:
            rewarded = np.flatnonzero(ep.rewards != 0)
            # cut at the first rewarded step, so that what remains is one contiguous zero-reward episode
            length = int(rewarded[0]) if rewarded.size else len(ep)
            if length == 0:
                continue
            truncations = ep.truncations[:length].copy()
            terminations = ep.terminations[:length].copy()
            if length < len(ep):
                terminations[-1] = False
                truncations[-1] = True
            result.append(
                Episode(
                    observations=slice_observations(ep.observations, 0, length + 1),
                    actions=ep.actions[:length],
                    rewards=ep.rewards[:length],
                    terminations=terminations,
                    truncations=truncations,
                    success=False,
                )
            )
        return result
    raise ValueError(f"Unknown low-quality mode {mode!r}: use 'quantile' or 'zero'")
