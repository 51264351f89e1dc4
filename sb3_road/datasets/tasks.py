"""The datasets ``sb3-road collect`` can make: name -> how to build it."""

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from sb3_road.datasets.writer import Episode, summarize


@dataclass
class BuiltDataset:
    """What a task builder returns: the episodes and everything the Minari metadata needs."""

    episodes: list[Episode]
    observation_space: gym.spaces.Space
    action_space: gym.spaces.Space
    ref_min_score: float
    ref_max_score: float
    description: str
    env_spec: Any = None
    eval_env: str | None = None
    algorithm_name: str | None = None


@dataclass
class CollectTask:
    """
    :param name: task name (``sb3-road collect NAME``)
    :param build: ``build(steps, seed, data_dir, progress) -> BuiltDataset``
    :param default_steps: number of transitions without ``--steps``
    :param needs_data: whether it reads the hand_dapg folder
    """

    name: str
    build: Callable[..., BuiltDataset]
    default_steps: int
    needs_data: bool = False

    @property
    def default_dataset_id(self) -> str:
        return f"sb3_road/{self.name}-v0"


def _stats(episodes: list[Episode]) -> str:
    s = summarize(episodes)
    return f"{s['episodes']} episodes, {s['steps']} transitions, success rate {s['success_rate']:.3f}"


def _pointmaze(maze: str, variant: str, reward_goal: str = "current") -> Callable[..., BuiltDataset]:
    def build(steps: int, seed: int, data_dir: str | None, progress: Any) -> BuiltDataset:
        from sb3_road.datasets.maze import collect_pointmaze
        from sb3_road.envs import maze_env_id

        episodes, env = collect_pointmaze(maze, steps, seed=seed, variant=variant, progress=progress, reward_goal=reward_goal)
        goals = (
            "uniformly random goals" if variant == "diverse" else "goals among a few hand-picked cells (never the eval goal)"
        )
        if reward_goal == "eval":
            reward = (
                "sparse reward 1 within 0.45 of the evaluation goal, which is every observation's desired_goal (one "
                "noisy draw per episode), whatever goal the controller drives to"
            )
            success = "the evaluation goal reached"
        else:
            reward = "sparse reward 1 within 0.45 of the current goal"
            success = "at least one goal reached"
        description = (
            f"PointMaze {maze}, {variant}: Q-iteration planner over the maze cells gives waypoints, a PD controller "
            f"(p=10, d=-1) tracks them, Gaussian action noise 0.5; random starts, {goals}, a new goal each time one is "
            f"reached ({reward}, no terminations, episodes truncated after "
            f"the maze's episode length). Seed {seed}. {_stats(episodes)} (success: {success}). "
            f"Observations are the PointMaze Dict; evaluate in {maze_env_id('point', maze)} (flattened). "
            "Reference scores 0/1: the normalized score is the success rate."
        )
        return BuiltDataset(
            episodes=episodes,
            observation_space=env.observation_space,
            action_space=env.action_space,
            ref_min_score=0.0,
            ref_max_score=1.0,
            description=description,
            env_spec=_pointmaze_spec(maze),
            eval_env=maze_env_id("point", maze),
            algorithm_name="QIteration waypoints + PD controller + Gaussian noise 0.5",
        )

    return build


def _pointmaze_spec(maze: str) -> Any:
    """Spec of the collection environment: gymnasium-robotics' PointMaze as a continuing task over the plain map."""
    import dataclasses

    import gymnasium_robotics

    from sb3_road.envs.maze import MAX_EPISODE_STEPS, maze_layout

    gym.register_envs(gymnasium_robotics)
    base = gym.spec({"umaze": "PointMaze_UMaze-v3", "medium": "PointMaze_Medium-v3", "large": "PointMaze_Large-v3"}[maze])
    kwargs = {**base.kwargs, "maze_map": maze_layout(maze), "continuing_task": True, "reset_target": False}
    return dataclasses.replace(base, kwargs=kwargs, max_episode_steps=MAX_EPISODE_STEPS["point"][maze])


def _adroit_space(task: str) -> tuple[gym.spaces.Space, gym.spaces.Space]:
    from sb3_road.envs.adroit import make_adroit_env

    env = make_adroit_env(task)
    spaces = env.observation_space, env.action_space
    env.close()
    return spaces


def _adroit_built(task: str, episodes: list[Episode], description: str, algorithm: str) -> BuiltDataset:
    from sb3_road.envs import adroit_env_id

    observation_space, action_space = _adroit_space(task)
    return BuiltDataset(
        episodes=episodes,
        observation_space=observation_space,
        action_space=action_space,
        ref_min_score=0.0,
        ref_max_score=1.0,
        description=description
        + f" {_stats(episodes)}. Binary reward (1 at success, termination there); evaluate in {adroit_env_id(task)}. "
        "Reference scores 0/1: the normalized score is the success rate.",
        env_spec=gym.spec(adroit_env_id(task)),
        eval_env=adroit_env_id(task),
        algorithm_name=algorithm,
    )


def _door_human(steps: int, seed: int, data_dir: str | None, progress: Any) -> BuiltDataset:
    from sb3_road.datasets.adroit import door_human_episodes

    episodes = door_human_episodes(data_dir, max_steps=steps)
    if progress is not None:
        progress(sum(len(ep) for ep in episodes))
    return _adroit_built(
        "door",
        episodes,
        "Door, human: the recorded hand_dapg teleoperation demonstrations (Rajeswaran et al. 2018), transitions as "
        "recorded; reward recomputed from the recorded observations by the door's success rule (hinge >= 1.35), "
        "episodes cut at the first success.",
        "human teleoperation",
    )


def _expert(task: str) -> Callable[..., BuiltDataset]:
    def build(steps: int, seed: int, data_dir: str | None, progress: Any) -> BuiltDataset:
        from sb3_road.datasets.adroit import DAPGPolicy, rollout_episodes

        policy = DAPGPolicy.load(data_dir, task)
        episodes = rollout_episodes(task, policy, steps, seed=seed, progress=progress)
        return _adroit_built(
            task,
            episodes,
            f"{task}, expert: rollouts of the hand_dapg DAPG expert's mean action (clipped) in the binary task, seed {seed}.",
            "DAPG expert (mean action)",
        )

    return build


def _cloned_episodes(task: str, steps: int, seed: int, data_dir: str | None, progress: Any) -> tuple[list[Episode], str]:
    from sb3_road.datasets.adroit import DEGRADED_NOISE, DAPGPolicy, door_human_episodes, rollout_episodes

    policy = DAPGPolicy.load(data_dir, task)
    demo_budget = max(1, steps // 2)
    if task == "door":
        demos = door_human_episodes(data_dir, max_steps=demo_budget)[:25]
        source = f"{len(demos)} human demonstrations"
    else:
        # expert episodes from reset seeds disjoint from the degraded rollouts'
        demos = rollout_episodes(task, policy, demo_budget, seed=seed + 10_000)[:25]
        source = f"{len(demos)} DAPG expert episodes"
    if progress is not None:
        progress(sum(len(ep) for ep in demos))
    remaining = max(1, steps - sum(len(ep) for ep in demos))
    noise = DEGRADED_NOISE[task]
    rollouts = rollout_episodes(task, policy, remaining, seed=seed, action_noise=noise, progress=progress)
    description = (
        f"{task}, cloned-like: {source} plus rollouts of the DAPG expert degraded by Gaussian action noise "
        f"(std {noise}), seed {seed}; the degraded rollouts alone: {_stats(rollouts)}."
    )
    return demos + rollouts, description


def _cloned(task: str, low: str | None = None) -> Callable[..., BuiltDataset]:
    def build(steps: int, seed: int, data_dir: str | None, progress: Any) -> BuiltDataset:
        from sb3_road.datasets.adroit import low_quality

        episodes, description = _cloned_episodes(task, steps, seed, data_dir, progress)
        if low == "quantile":
            episodes = low_quality(episodes, "quantile", quantile=0.75)
            description += " Low-quality: only the episodes in the lowest 75% by discounted return (gamma 0.99)."
        elif low == "zero":
            episodes = low_quality(episodes, "zero")
            description += " Low-quality: only the zero-reward transitions (each episode cut before its success step)."
        return _adroit_built(task, episodes, description, "DAPG expert / human + noise-degraded expert")

    return build


def _halfcheetah(kind: str) -> Callable[..., BuiltDataset]:
    def build(steps: int, seed: int, data_dir: str | None, progress: Any) -> BuiltDataset:
        from sb3_road.datasets import locomotion
        from sb3_road.envs.scores import D4RL_REF_SCORES

        if kind == "random":
            episodes = locomotion.random_episodes(steps, seed, progress=progress)
            how = f"HalfCheetah-v5, random: uniformly random actions, seed {seed}."
        elif kind == "medium-replay":
            episodes, final = locomotion.sac_replay_episodes(steps, seed, progress=progress)
            how = (
                f"HalfCheetah-v5, medium-replay-like: the whole replay buffer of a {steps}-step SAC run (SB3, 64-64 "
                f"networks), seed {seed}; mean return of its last complete episodes {final:.1f}."
            )
        else:
            # the bar counts `steps`; the SAC run and the rollouts each fill half of it
            half = None if progress is None else (lambda n: progress(n / 2))
            episodes, final = locomotion.sac_policy_episodes(steps, seed, progress=half)
            how = (
                f"HalfCheetah-v5, medium-like: {steps} steps of the final policy (actions sampled) of a {steps}-step "
                f"SAC run (SB3, 64-64 networks), seed {seed}; mean return of the run's last episodes {final:.1f}."
            )
        spec = gym.spec(locomotion.HALFCHEETAH_ID)
        env = gym.make(locomotion.HALFCHEETAH_ID)
        ref_min, ref_max = D4RL_REF_SCORES["halfcheetah"]
        s = summarize(episodes)
        built = BuiltDataset(
            episodes=episodes,
            observation_space=env.observation_space,
            action_space=env.action_space,
            ref_min_score=ref_min,
            ref_max_score=ref_max,
            description=how + f" {s['episodes']} episodes, {s['steps']} transitions, mean return {s['mean_return']:.1f}. "
            "Reference scores are D4RL's halfcheetah ones.",
            env_spec=spec,
            eval_env=locomotion.HALFCHEETAH_ID,
            algorithm_name={"random": "uniform random", "medium-replay": "SAC (replay buffer)"}.get(kind, "SAC (policy)"),
        )
        env.close()
        return built

    return build


def _all_tasks() -> dict[str, CollectTask]:
    tasks = [
        *(
            CollectTask(f"pointmaze-{maze}-{variant}", _pointmaze(maze, variant), 200_000)
            for maze in ("umaze", "medium", "large")
            for variant in ("diverse", "play")
        ),
        # D4RL-style play: the same behaviour, rewards (and desired_goal) of the evaluation goal
        *(
            CollectTask(f"pointmaze-{maze}-play-evalgoal", _pointmaze(maze, "play", "eval"), 200_000)
            for maze in ("umaze", "medium", "large")
        ),
        CollectTask("door-human", _door_human, 10_000, needs_data=True),
        *(CollectTask(f"{task}-expert", _expert(task), 20_000, needs_data=True) for task in ("door", "pen", "relocate")),
        *(CollectTask(f"{task}-cloned", _cloned(task), 20_000, needs_data=True) for task in ("door", "pen", "relocate")),
        *(
            CollectTask(f"{task}-cloned-low", _cloned(task, "quantile"), 20_000, needs_data=True)
            for task in ("door", "pen", "relocate")
        ),
        *(
            CollectTask(f"{task}-cloned-zero", _cloned(task, "zero"), 20_000, needs_data=True)
            for task in ("door", "pen", "relocate")
        ),
        CollectTask("halfcheetah-random", _halfcheetah("random"), 100_000),
        CollectTask("halfcheetah-medium-replay", _halfcheetah("medium-replay"), 20_000),
        CollectTask("halfcheetah-medium", _halfcheetah("medium"), 50_000),
    ]
    return {task.name: task for task in tasks}


#: Every task of ``sb3-road collect``, by name.
COLLECT_TASKS: dict[str, CollectTask] = _all_tasks()
