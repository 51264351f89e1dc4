"""PointMaze and AntMaze with D4RL's fixed evaluation start and goal."""

import copy
from typing import Any

import gymnasium as gym
from gymnasium.wrappers import FlattenObservation

from sb3_road.envs.wrappers import GoalReachingWrapper

# Cells are (row, column) of gymnasium-robotics' maze maps (row 0 is the top wall).
# The evaluation start is D4RL's (1, 1); the goals are D4RL AntMaze's eval targets:
# umaze (0, 8), medium (20, 20), large (32, 24) in D4RL's coordinates (scaling 4, origin at the start cell).
EVAL_CELLS: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "umaze": ((1, 1), (3, 1)),
    "medium": ((1, 1), (6, 6)),
    "large": ((1, 1), (7, 9)),
}

#: Episode lengths: D4RL AntMaze (700 / 1000 / 1000) and Minari's PointMaze datasets (300 / 600 / 800).
MAX_EPISODE_STEPS: dict[str, dict[str, int]] = {
    "point": {"umaze": 300, "medium": 600, "large": 800},
    "ant": {"umaze": 700, "medium": 1000, "large": 1000},
}

#: Distance to the goal under which gymnasium-robotics' mazes count a success.
GOAL_RADIUS = 0.45


def maze_layout(maze: str) -> list[list[int]]:
    """
    The wall layout (1 wall, 0 free) of a maze.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :return: a fresh copy of gymnasium-robotics' map
    """
    from gymnasium_robotics.envs.maze import maps

    layouts = {"umaze": maps.U_MAZE, "medium": maps.MEDIUM_MAZE, "large": maps.LARGE_MAZE}
    if maze not in layouts:
        raise ValueError(f"Unknown maze {maze!r}: use one of {sorted(layouts)}")
    return [[1 if cell == 1 else 0 for cell in row] for row in layouts[maze]]


def eval_maze_map(maze: str) -> list[list[Any]]:
    """
    The maze map with D4RL's evaluation start (``"r"``) and goal (``"g"``) cells marked.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :return: map for gymnasium-robotics' ``maze_map`` argument
    """
    layout = copy.deepcopy(maze_layout(maze))
    (r_row, r_col), (g_row, g_col) = EVAL_CELLS[maze]
    layout[r_row][r_col] = "r"
    layout[g_row][g_col] = "g"
    return layout


def make_maze_env(agent: str, maze: str, maze_map: list[list[Any]] | None = None, **kwargs: Any) -> gym.Env:
    """
    The raw gymnasium-robotics maze environment (Dict observations, no time limit).

    :param agent: ``"point"`` (PointMaze v3) or ``"ant"`` (AntMaze v4, as Minari's D4RL AntMaze: 27-dim ant state)
    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param maze_map: map to use instead of the evaluation map
    :param kwargs: passed to the environment (``reward_type``, ``continuing_task``, ``render_mode``, ...)
    :return: the environment
    """
    if maze_map is None:
        maze_map = eval_maze_map(maze)
    if agent == "point":
        from gymnasium_robotics.envs.maze.point_maze import PointMazeEnv

        return PointMazeEnv(maze_map=maze_map, **kwargs)
    if agent == "ant":
        from gymnasium_robotics.envs.maze.ant_maze_v4 import AntMazeEnv

        return AntMazeEnv(maze_map=maze_map, **kwargs)
    raise ValueError(f"Unknown maze agent {agent!r}: use 'point' or 'ant'")


def make_maze_eval(agent: str, maze: str, **kwargs: Any) -> gym.Env:
    """
    Goal-reaching evaluation maze of the paper: the start and goal cells are D4RL's evaluation cells
    (gymnasium-robotics adds its usual uniform noise of +-0.25 cell inside them), reward 1 within
    0.45 of the goal and termination there, observations flattened like ``FlattenObservation``
    (``achieved_goal``, ``desired_goal``, ``observation`` in that order), success in ``info["is_success"]``.

    :param agent: ``"point"`` or ``"ant"``
    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param kwargs: passed to the gymnasium-robotics environment (e.g. ``render_mode``)
    :return: the wrapped environment
    """
    kwargs = {"reward_type": "sparse", "continuing_task": False, "reset_target": False, **kwargs}
    env = make_maze_env(agent, maze, **kwargs)
    return FlattenObservation(GoalReachingWrapper(env))
