"""
The paper's tasks as gymnasium environments, registered on ``import sb3_road.envs``.

=====================================  ==================================================================
id                                     task
=====================================  ==================================================================
``sb3_road/PointMaze-UMaze-Eval-v0``   PointMaze, D4RL eval start/goal, sparse reward, flat observations
``sb3_road/PointMaze-Medium-Eval-v0``  (also ``-Large-``)
``sb3_road/AntMaze-UMaze-Eval-v0``     AntMaze (v4), same (also ``-Medium-``, ``-Large-``)
``sb3_road/door-binary-v0``            Adroit door, reward 1 at success and termination (also ``pen``,
                                       ``relocate``, ``hammer``)
``sb3_road/kitchen-v0``                FrankaKitchen-v1, microwave/kettle/light switch/slide cabinet
``sb3_road/kitchen-mixed-v0``          FrankaKitchen-v1, microwave/kettle/bottom burner/light switch
=====================================  ==================================================================

gymnasium-robotics is only imported when one of them is made.
"""

import gymnasium as gym

from sb3_road.envs.scores import kitchen_score, normalized_score, reference_normalized_score, success_rate, task_kind

NAMESPACE = "sb3_road"
MAZE_SIZES = {"umaze": "UMaze", "medium": "Medium", "large": "Large"}


def maze_env_id(agent: str, maze: str) -> str:
    """
    Id of a registered evaluation maze.

    :param agent: ``"point"`` or ``"ant"``
    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :return: e.g. ``sb3_road/AntMaze-Large-Eval-v0``
    """
    prefix = {"point": "PointMaze", "ant": "AntMaze"}[agent]
    return f"{NAMESPACE}/{prefix}-{MAZE_SIZES[maze]}-Eval-v0"


def adroit_env_id(task: str) -> str:
    """
    Id of a registered binary Adroit task.

    :param task: ``"door"``, ``"pen"``, ``"relocate"`` or ``"hammer"``
    :return: e.g. ``sb3_road/door-binary-v0``
    """
    return f"{NAMESPACE}/{task}-binary-v0"


#: The start of gymnasium-robotics' import-time notice about the Adroit dense rewards, which sb3_road never uses.
ADROIT_DENSE_REWARD_NOTICE = "AdroitHandRelocateDense-v1, AdroitHandHammerDense-v1, AdroitHandDoorDense-v1"


def _silence_adroit_dense_reward_notice() -> None:
    """
    gymnasium-robotics prints, on stderr when it is imported, a notice that its Adroit dense rewards changed in
    v1.2.1 (a ``farama_notifications`` entry for its version, not a Python warning). sb3_road's Adroit tasks are
    binary and never compute that reward, so the notice is noise on every command. Drop exactly that entry, and
    only when it is that notice; every other notice and warning is left alone.
    """
    try:
        from importlib.metadata import version

        from farama_notifications import notifications

        robotics = notifications.get("gymnasium_robotics", {})
        installed = version("gymnasium-robotics")
    except Exception:  # not installed: nothing would be printed
        return
    text = robotics.get(installed)
    if isinstance(text, str) and text.startswith(ADROIT_DENSE_REWARD_NOTICE) and "reward functions were updated" in text:
        del robotics[installed]


def _register_all() -> list[str]:
    from sb3_road.envs.adroit import ADROIT_MAX_EPISODE_STEPS, ADROIT_TASKS
    from sb3_road.envs.kitchen import KITCHEN_COMPLETE_TASKS, KITCHEN_MAX_EPISODE_STEPS, KITCHEN_MIXED_TASKS
    from sb3_road.envs.maze import MAX_EPISODE_STEPS

    ids = []

    def _register(env_id: str, entry_point: str, max_episode_steps: int, **kwargs) -> None:
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps, kwargs=kwargs)
        ids.append(env_id)

    for agent in ("point", "ant"):
        for maze in MAZE_SIZES:
            _register(
                maze_env_id(agent, maze),
                "sb3_road.envs.maze:make_maze_eval",
                MAX_EPISODE_STEPS[agent][maze],
                agent=agent,
                maze=maze,
            )
    for task in ADROIT_TASKS:
        _register(adroit_env_id(task), "sb3_road.envs.adroit:make_adroit_binary", ADROIT_MAX_EPISODE_STEPS[task], task=task)
    _register(
        f"{NAMESPACE}/kitchen-v0",
        "sb3_road.envs.kitchen:make_kitchen",
        KITCHEN_MAX_EPISODE_STEPS,
        tasks_to_complete=list(KITCHEN_COMPLETE_TASKS),
    )
    _register(
        f"{NAMESPACE}/kitchen-mixed-v0",
        "sb3_road.envs.kitchen:make_kitchen",
        KITCHEN_MAX_EPISODE_STEPS,
        tasks_to_complete=list(KITCHEN_MIXED_TASKS),
    )
    return ids


_silence_adroit_dense_reward_notice()
#: All ids registered by this module.
ENV_IDS: list[str] = _register_all()

__all__ = [
    "ENV_IDS",
    "adroit_env_id",
    "kitchen_score",
    "maze_env_id",
    "normalized_score",
    "reference_normalized_score",
    "success_rate",
    "task_kind",
]
