"""Normalized scores of the paper's tasks (ROAD, Appendix C.1)."""

import re
from collections.abc import Sequence

import numpy as np

#: Number of sub-tasks of the D4RL FrankaKitchen task (microwave, kettle, light switch, slide cabinet).
KITCHEN_NUM_SUBTASKS = 4

#: D4RL's reference returns of the dense MuJoCo and Adroit tasks (random policy, expert policy).
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "halfcheetah": (-280.178953, 12135.0),
    "door": (-56.512833, 2880.5693087298737),
    "pen": (96.262799, 3076.8331017826877),
    "relocate": (-6.425911, 4233.877797728884),
    "hammer": (-274.856578, 12794.134825156867),
}


def success_rate(successes: Sequence[bool] | np.ndarray) -> float:
    """
    Normalized score of a goal-reaching sparse task (AntMaze, PointMaze, binary Adroit): the fraction of
    evaluation episodes that reached the goal.

    :param successes: one flag per evaluation episode
    :return: success rate in [0, 1]
    """
    successes = np.asarray(successes, dtype=np.float64).reshape(-1)
    if successes.size == 0:
        raise ValueError("success_rate() needs at least one episode; pass one success flag per evaluation episode")
    return float(successes.mean())


def kitchen_score(subtasks_solved: Sequence[float] | np.ndarray, num_subtasks: int = KITCHEN_NUM_SUBTASKS) -> float:
    """
    Normalized score of FrankaKitchen: the fraction of the sub-tasks solved, averaged over episodes.
    With ``sb3_road/kitchen-v0`` the undiscounted return of an episode is the number of sub-tasks it solved.

    :param subtasks_solved: number of sub-tasks solved in each episode (or its return)
    :param num_subtasks: sub-tasks per episode
    :return: score in [0, 1]
    """
    solved = np.asarray(subtasks_solved, dtype=np.float64).reshape(-1)
    if solved.size == 0:
        raise ValueError("kitchen_score() needs at least one episode; pass the sub-tasks solved in each episode")
    if np.any(solved < 0) or np.any(solved > num_subtasks):
        raise ValueError(f"kitchen_score(): sub-tasks solved must lie in [0, {num_subtasks}], got {solved.tolist()}")
    return float(solved.mean() / num_subtasks)


def reference_normalized_score(
    returns: Sequence[float] | np.ndarray | float, ref_min_score: float | None, ref_max_score: float | None
) -> np.ndarray:
    """
    D4RL normalized score ``(R - ref_min) / (ref_max - ref_min)`` of undiscounted returns.

    :param returns: one return or an array of returns
    :param ref_min_score: reference return of a random policy
    :param ref_max_score: reference return of an expert policy
    :return: normalized scores, same shape as ``returns``
    """
    if ref_min_score is None or ref_max_score is None:
        raise ValueError("Reference scores are unknown: pass ref_min_score and ref_max_score (e.g. from the dataset metadata)")
    if ref_max_score == ref_min_score:
        raise ValueError(f"ref_max_score must differ from ref_min_score, both are {ref_min_score}")
    return (np.asarray(returns, dtype=np.float64) - ref_min_score) / (ref_max_score - ref_min_score)


def normalized_score(
    env_id: str,
    returns: Sequence[float] | np.ndarray,
    successes: Sequence[bool] | np.ndarray | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> float:
    """
    Normalized score of a set of evaluation episodes, following Appendix C.1 of the ROAD paper:
    goal-reaching sparse tasks (mazes, binary Adroit) score their success rate, FrankaKitchen the fraction of
    sub-tasks solved, every other task ``(R - ref_min) / (ref_max - ref_min)`` averaged over episodes.

    :param env_id: environment id, e.g. ``sb3_road/AntMaze-Large-Eval-v0`` or ``HalfCheetah-v5``
    :param returns: undiscounted return of each episode
    :param successes: success flag of each episode (``info["is_success"]`` at its end); for goal tasks,
        defaults to ``return > 0`` (the return of a sparse goal task is 1 exactly when it succeeded)
    :param ref_min_score: reference return of a random policy (dense tasks only)
    :param ref_max_score: reference return of an expert policy (dense tasks only)
    :return: the normalized score (mean over episodes)
    """
    kind = task_kind(env_id)
    returns = np.asarray(returns, dtype=np.float64).reshape(-1)
    if kind == "goal":
        if successes is None:
            successes = returns > 0
        return success_rate(successes)
    if kind == "kitchen":
        return kitchen_score(returns)
    if ref_min_score is None and ref_max_score is None:
        for name, refs in D4RL_REF_SCORES.items():
            # "pen" must match "AdroitHandPen-v1" or "D4RL/pen/human-v2", never "Pendulum-v1"
            if re.search(rf"(^|[^a-z]|adroithand){name}([^a-z]|$)", env_id.lower()):
                ref_min_score, ref_max_score = refs
                break
    return float(np.mean(reference_normalized_score(returns, ref_min_score, ref_max_score)))


def task_kind(env_id: str) -> str:
    """
    Which rule of Appendix C.1 scores an environment.

    :param env_id: environment id
    :return: ``"goal"`` (success rate), ``"kitchen"`` (fraction of sub-tasks) or ``"reference"`` (D4RL normalization)
    """
    name = env_id.lower()
    if "kitchen" in name:
        return "kitchen"
    if "maze" in name or "binary" in name or "sparse" in name:
        return "goal"
    return "reference"
