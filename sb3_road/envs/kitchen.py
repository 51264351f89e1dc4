"""FrankaKitchen-v1 in the paper's setting."""

from typing import Any

import gymnasium as gym
from gymnasium.wrappers import FlattenObservation

from sb3_road.envs.wrappers import KitchenSuccessWrapper

#: The four sub-tasks of D4RL's kitchen-complete / kitchen-partial (and Minari's kitchen complete/partial).
KITCHEN_COMPLETE_TASKS = ("microwave", "kettle", "light switch", "slide cabinet")
#: The four sub-tasks of D4RL's kitchen-mixed (and Minari's D4RL/kitchen/mixed-v2).
KITCHEN_MIXED_TASKS = ("microwave", "kettle", "bottom burner", "light switch")
KITCHEN_MAX_EPISODE_STEPS = 280


def check_mujoco_for_kitchen(version: str | None = None) -> None:
    """
    Fail early, with the fix, where gymnasium-robotics' kitchen would die in an ``AssertionError``.

    :param version: mujoco version to check (default: the installed one)
    """
    if version is None:
        import mujoco

        version = mujoco.__version__
    major_minor = tuple(int(part) for part in version.split(".")[:2] if part.isdigit())
    if major_minor >= (3, 12):
        raise ValueError(
            f"FrankaKitchen-v1 does not run with mujoco {version}: gymnasium-robotics 1.4.2 compares a pybind11 enum "
            "with np.int32 in mujoco_utils.get_joint_qpos, which mujoco >= 3.12 breaks. "
            "Install mujoco<3.12 (pip install 'sb3_road[tasks]' pins it)."
        )


def make_kitchen_env(tasks_to_complete: tuple[str, ...] | list[str] = KITCHEN_COMPLETE_TASKS, **kwargs: Any) -> gym.Env:
    """
    The raw ``FrankaKitchen-v1`` environment (nested Dict observations, no time limit).

    mujoco >= 3.12 breaks its construction (gymnasium-robotics 1.4.2 compares a pybind11 enum with
    ``np.int32`` in ``mujoco_utils.get_joint_qpos``); the ``tasks`` extra keeps ``mujoco<3.12``.

    :param tasks_to_complete: the sub-tasks of an episode
    :param kwargs: passed to the environment
    :return: the environment
    """
    check_mujoco_for_kitchen()
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import KitchenEnv

    return KitchenEnv(tasks_to_complete=list(tasks_to_complete), **kwargs)


def make_kitchen(tasks_to_complete: tuple[str, ...] | list[str] = KITCHEN_COMPLETE_TASKS, **kwargs: Any) -> gym.Env:
    """
    FrankaKitchen with flat observations (``FlattenObservation`` over the nested Dict space, as
    ``OfflineDataset.from_minari`` flattens Minari's kitchen datasets), reward = sub-tasks solved on the step,
    termination once all are solved, ``info["is_success"]`` when all are solved.

    :param tasks_to_complete: the sub-tasks of an episode
    :param kwargs: passed to the environment
    :return: the wrapped environment
    """
    return FlattenObservation(KitchenSuccessWrapper(make_kitchen_env(tasks_to_complete, **kwargs)))
