"""
PointMaze datasets after the recipe of Minari's D4RL pointmaze datasets: a Q-iteration planner over the maze
cells gives waypoints, a PD controller (p = 10, d = -1) tracks them, Gaussian noise (0.5) is added to the actions.
"""

from typing import Any

import numpy as np

from sb3_road.datasets.writer import Episode, make_episode

#: Hand-picked goal cells of the "play" variant: spread over the maze, never the evaluation goal.
PLAY_GOAL_CELLS: dict[str, list[tuple[int, int]]] = {
    "umaze": [(1, 3), (3, 3), (1, 2)],
    "medium": [(1, 5), (2, 4), (4, 1), (5, 4), (6, 2)],
    "large": [(1, 4), (3, 6), (5, 4), (1, 10), (5, 9), (7, 5), (3, 1)],
}


class QIterationPlanner:
    """
    Q-iteration over the free cells of a maze: the agent moves to a neighbouring free cell (or stays), and
    gets reward 1 when it moves into the goal cell. The greedy action of a cell gives the next waypoint.

    :param layout: maze map, 1 for a wall, 0 for a free cell
    :param gamma: discount factor of the planning problem
    :param num_iterations: Q-iteration sweeps (more than the longest shortest path is enough)
    """

    MOVES = ((0, 0), (-1, 0), (1, 0), (0, -1), (0, 1))

    def __init__(self, layout: list[list[int]], gamma: float = 0.99, num_iterations: int = 200) -> None:
        self.layout = np.asarray(layout)
        self.gamma = gamma
        self.num_iterations = num_iterations
        self.cells = [
            (i, j) for i in range(self.layout.shape[0]) for j in range(self.layout.shape[1]) if self.layout[i, j] == 0
        ]
        self.index = {cell: k for k, cell in enumerate(self.cells)}
        # next cell of each (cell, move); a move into a wall stays in place
        self.transitions = np.zeros((len(self.cells), len(self.MOVES)), dtype=np.int64)
        for k, (i, j) in enumerate(self.cells):
            for a, (di, dj) in enumerate(self.MOVES):
                self.transitions[k, a] = self.index.get((i + di, j + dj), k)
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    def q_values(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """
        Q-table of reaching ``goal_cell``, shape (num_cells, num_moves).
        """
        goal_cell = tuple(int(c) for c in goal_cell)
        if goal_cell not in self._cache:
            if goal_cell not in self.index:
                raise ValueError(f"Goal cell {goal_cell} is a wall or outside the maze")
            rewards = (self.transitions == self.index[goal_cell]).astype(np.float64)
            q = np.zeros_like(rewards)
            for _ in range(self.num_iterations):
                q = rewards + self.gamma * q.max(axis=1)[self.transitions]
            self._cache[goal_cell] = q
        return self._cache[goal_cell]

    def next_cell(self, cell: tuple[int, int], goal_cell: tuple[int, int]) -> tuple[int, int]:
        """
        The neighbouring cell to move to from ``cell`` on the way to ``goal_cell`` (``cell`` itself at the goal).
        """
        cell = tuple(int(c) for c in cell)
        if cell == tuple(goal_cell) or cell not in self.index:
            return cell
        q = self.q_values(goal_cell)
        return self.cells[self.transitions[self.index[cell], int(np.argmax(q[self.index[cell]]))]]


class WaypointController:
    """
    PD controller that drives the PointMaze ball through the planner's waypoints (cell centres) to the goal,
    ``action = p * (waypoint - position) + d * velocity`` clipped to [-1, 1].

    :param maze: the environment's ``Maze`` (``env.unwrapped.maze``), for cell <-> position conversions
    :param planner: Q-iteration planner over the same layout
    :param p_gain: proportional gain
    :param d_gain: derivative gain (negative: damping)
    """

    def __init__(self, maze: Any, planner: QIterationPlanner, p_gain: float = 10.0, d_gain: float = -1.0) -> None:
        self.maze = maze
        self.planner = planner
        self.p_gain = p_gain
        self.d_gain = d_gain

    def waypoint(self, position: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """
        Where to steer from ``position``: the centre of the next cell, or the goal itself in the goal's cell.
        """
        cell = tuple(self.maze.cell_xy_to_rowcol(position))
        goal_cell = tuple(self.maze.cell_xy_to_rowcol(goal))
        if cell == goal_cell:
            return np.asarray(goal, dtype=np.float64)
        return np.asarray(self.maze.cell_rowcol_to_xy(np.array(self.planner.next_cell(cell, goal_cell))), dtype=np.float64)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        position = obs["achieved_goal"]
        velocity = obs["observation"][2:4]
        action = self.p_gain * (self.waypoint(position, obs["desired_goal"]) - position) + self.d_gain * velocity
        return np.clip(action, -1.0, 1.0)


def _cell_goal(env: Any, cell: tuple[int, int]) -> np.ndarray:
    unwrapped = env.unwrapped
    return unwrapped.add_xy_position_noise(unwrapped.maze.cell_rowcol_to_xy(np.array(cell)).astype(np.float64))


def _relabel_to_goal(observations: list[dict], goal: np.ndarray, radius: float) -> tuple[list[dict], list[float]]:
    """
    :param observations: an episode's Dict observations, ``T + 1`` of them
    :param goal: the goal every observation's ``desired_goal`` becomes
    :param radius: distance of ``achieved_goal`` to the goal within which a step is rewarded
    :return: the new observations, and the ``T`` rewards (1 where the next observation is within ``radius``)
    """
    goal = np.asarray(goal, dtype=observations[0]["desired_goal"].dtype)
    relabeled = [{**obs, "desired_goal": goal.copy()} for obs in observations]
    rewards = [float(np.linalg.norm(obs["achieved_goal"] - goal) <= radius) for obs in observations[1:]]
    return relabeled, rewards


def collect_pointmaze(
    maze: str,
    num_steps: int,
    seed: int = 0,
    variant: str = "diverse",
    action_noise: float = 0.5,
    progress: Any = None,
    reward_goal: str = "current",
) -> tuple[list[Episode], Any]:
    """
    Drive the waypoint controller in a PointMaze with random starts. Each time the goal is reached a new goal
    is drawn (uniformly over the free cells for ``"diverse"``, among :data:`PLAY_GOAL_CELLS` for ``"play"``);
    the sparse reward is 1 within 0.45 of the current goal; episodes are cut (truncated, never terminated)
    after the maze's episode length, as in Minari's D4RL pointmaze datasets.

    With ``reward_goal="eval"`` the behaviour is the same (the same episodes of states and actions for the same
    seed), but every observation's ``desired_goal`` is the evaluation goal (one draw per episode, with the
    evaluation environment's +-0.25-cell noise) and the reward is 1 within 0.45 of it, as in D4RL's AntMaze,
    whose observations hold no goal and whose rewards mark the fixed evaluation goal whatever goal the data's
    controller was driving to. The "play" data then reach that goal only in passing.

    :param maze: ``"umaze"``, ``"medium"`` or ``"large"``
    :param num_steps: total number of transitions
    :param seed: seed of the environment and the action noise
    :param variant: ``"diverse"`` or ``"play"``
    :param action_noise: standard deviation of the Gaussian action noise
    :param progress: callable ``progress(n)`` told of each ``n`` new steps, or None
    :param reward_goal: ``"current"`` (the goal the controller drives to) or ``"eval"`` (the evaluation goal)
    :return: the episodes, and the environment (for its spaces)
    """
    from sb3_road.envs.maze import EVAL_CELLS, GOAL_RADIUS, MAX_EPISODE_STEPS, maze_layout, make_maze_env

    if variant not in ("diverse", "play"):
        raise ValueError(f"Unknown pointmaze variant {variant!r}: use 'diverse' or 'play'")
    if reward_goal not in ("current", "eval"):
        raise ValueError(f"Unknown reward_goal {reward_goal!r}: use 'current' or 'eval'")
    layout = maze_layout(maze)
    env = make_maze_env("point", maze, maze_map=layout, reward_type="sparse", continuing_task=True, reset_target=False)
    planner = QIterationPlanner(layout)
    controller = WaypointController(env.unwrapped.maze, planner)
    free_cells = planner.cells
    if variant == "play":
        goal_cells = [cell for cell in PLAY_GOAL_CELLS[maze] if cell != EVAL_CELLS[maze][1]]
    else:
        goal_cells = free_cells
    rng = np.random.default_rng(seed)
    # the evaluation goals' noise has its own generator, so that the behaviour is that of reward_goal="current"
    eval_goal_rng = np.random.default_rng([seed, 1])
    eval_goal_xy = env.unwrapped.maze.cell_rowcol_to_xy(np.array(EVAL_CELLS[maze][1]))
    max_steps = MAX_EPISODE_STEPS["point"][maze]
    episodes: list[Episode] = []
    steps = 0
    episode_index = 0
    while steps < num_steps:
        goal_cell = goal_cells[rng.integers(len(goal_cells))]
        start_choices = [cell for cell in free_cells if cell != goal_cell]
        start_cell = start_choices[rng.integers(len(start_choices))]
        obs, _ = env.reset(
            seed=seed * 100_003 + episode_index, options={"goal_cell": np.array(goal_cell), "reset_cell": np.array(start_cell)}
        )
        episode_index += 1
        observations, actions, rewards = [obs], [], []
        length = min(max_steps, num_steps - steps)
        for _ in range(length):
            action = controller(obs)
            if action_noise > 0:
                action = np.clip(action + rng.normal(0.0, action_noise, size=action.shape), -1.0, 1.0)
            obs, reward, _, _, info = env.step(action.astype(np.float32))
            actions.append(action)
            rewards.append(float(reward))
            if info["success"]:
                # a new goal, seen from the next observation on
                choices = [
                    cell for cell in goal_cells if cell != tuple(env.unwrapped.maze.cell_xy_to_rowcol(obs["achieved_goal"]))
                ]
                env.unwrapped.goal = _cell_goal(env, choices[rng.integers(len(choices))])
                env.unwrapped.update_target_site_pos()
            observations.append(obs)
        if reward_goal == "eval":
            spread = env.unwrapped.position_noise_range  # the evaluation environment's noise, in cells
            noise = eval_goal_rng.uniform(-spread, spread, size=2) * env.unwrapped.maze.maze_size_scaling
            observations, rewards = _relabel_to_goal(observations, eval_goal_xy + noise, GOAL_RADIUS)
        truncations = [False] * length
        truncations[-1] = True
        episodes.append(
            make_episode(
                observations, actions, rewards, [False] * length, truncations, success=bool(np.any(np.asarray(rewards) > 0))
            )
        )
        steps += length
        if progress is not None:
            progress(length)
    return episodes, env
