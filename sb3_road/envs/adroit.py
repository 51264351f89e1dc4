"""Binary Adroit tasks (Cal-QL's adroit-binary setting) on gymnasium-robotics' v1 hands."""

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_road.envs.wrappers import GoalReachingWrapper

ADROIT_TASKS = ("door", "pen", "relocate", "hammer")

#: Episode lengths of the binary tasks: 200, as in the paper (Appendix A.2) and gymnasium-robotics' registrations.
ADROIT_MAX_EPISODE_STEPS = {"door": 200, "pen": 200, "relocate": 200, "hammer": 200}

#: Index of the door hinge angle in the door observation (``qpos[1:-2]`` (27), latch, door hinge, ...).
DOOR_HINGE_INDEX = 28
#: Hinge angle above which the door counts as open (``AdroitHandDoorEnv.step``).
DOOR_OPEN_ANGLE = 1.35


def make_adroit_env(task: str, **kwargs: Any) -> gym.Env:
    """
    The raw gymnasium-robotics v1 Adroit environment (no time limit). Its sparse reward variant is used so
    that the dense reward (with gymnasium-robotics 1.4.2's sign bug in door, hammer and relocate) is never
    computed; the binary tasks only read ``info["success"]``.

    :param task: ``"door"``, ``"pen"``, ``"relocate"`` or ``"hammer"``
    :param kwargs: passed to the environment (e.g. ``render_mode``)
    :return: the environment
    """
    from gymnasium_robotics.envs.adroit_hand import adroit_door, adroit_hammer, adroit_pen, adroit_relocate

    classes = {
        "door": adroit_door.AdroitHandDoorEnv,
        "pen": adroit_pen.AdroitHandPenEnv,
        "relocate": adroit_relocate.AdroitHandRelocateEnv,
        "hammer": adroit_hammer.AdroitHandHammerEnv,
    }
    if task not in classes:
        raise ValueError(f"Unknown Adroit task {task!r}: use one of {list(ADROIT_TASKS)}")
    kwargs = {"reward_type": "sparse", **kwargs}
    return classes[task](**kwargs)


def make_adroit_binary(task: str, **kwargs: Any) -> gym.Env:
    """
    Binary Adroit task: reward 1 on the step where ``info["success"]`` first holds, 0 otherwise,
    and the episode ends there (its return is its success); success also in ``info["is_success"]``.

    :param task: ``"door"``, ``"pen"``, ``"relocate"`` or ``"hammer"``
    :param kwargs: passed to the environment
    :return: the wrapped environment
    """
    return GoalReachingWrapper(make_adroit_env(task, **kwargs))


def door_success_from_observation(observations: np.ndarray) -> np.ndarray:
    """
    The door task's own success rule (``AdroitHandDoorEnv.step``: hinge angle >= 1.35) read from observations.

    :param observations: door observations, shape (..., 39)
    :return: boolean success flags, shape (...)
    """
    observations = np.asarray(observations)
    if observations.shape[-1] != 39:
        raise ValueError(f"Door observations have 39 entries, got shape {observations.shape}")
    return observations[..., DOOR_HINGE_INDEX] >= DOOR_OPEN_ANGLE
