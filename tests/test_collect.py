import os

import gymnasium as gym
import numpy as np
import pytest

import sb3_road.envs  # noqa: F401  (registers the ids)
from sb3_road.cli import main
from sb3_road.datasets.tasks import COLLECT_TASKS
from sb3_road.datasets.writer import Episode, make_episode, write_minari_dataset
from tests.conftest import import_or_fail_in_ci

minari = import_or_fail_in_ci("minari")  # the `tasks` extra


@pytest.fixture(autouse=True)
def local_minari_store(tmp_path, monkeypatch):
    # never touch ~/.minari
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.fixture
def data_dir():
    from sb3_road.datasets.cli import default_data_dir

    path = default_data_dir()
    if path is None:
        pytest.skip("hand_dapg data not found at ../shared/data/hand_dapg")
    return path


def _episodes(dataset):
    return list(dataset.iterate_episodes())


def test_list(capsys):
    assert main(["collect", "--list"]) == 0
    names = capsys.readouterr().out.split()
    assert names == list(COLLECT_TASKS)
    for expected in ("pointmaze-medium-diverse", "pointmaze-large-play", "door-human", "pen-expert", "relocate-cloned"):
        assert expected in names
    assert "halfcheetah-medium-replay" in names and "halfcheetah-medium" in names and "door-cloned-zero" in names


# tasks small enough for the default run; the rest share their code paths
FAST_TASKS = [
    ("pointmaze-umaze-diverse", 400),
    ("pointmaze-medium-play", 300),
    ("pointmaze-large-play-evalgoal", 300),
    ("door-human", 300),
    ("door-expert", 300),
    ("pen-cloned", 300),
    ("relocate-cloned-low", 400),
    ("door-cloned-zero", 400),
    ("halfcheetah-random", 300),
    pytest.param("halfcheetah-medium-replay", 300, marks=pytest.mark.expensive),
    pytest.param("halfcheetah-medium", 300, marks=pytest.mark.expensive),
]


@pytest.mark.parametrize("task,steps", FAST_TASKS)
def test_collect_loads_back(task, steps, request, capsys):
    spec = COLLECT_TASKS[task]
    # only the Adroit tasks read the hand_dapg folder: the others run (and must pass) without it
    data_dir = request.getfixturevalue("data_dir") if spec.needs_data else None
    argv = ["collect", task, "--steps", str(steps), "--seed", "1", "--no-progress"]
    assert main([*argv, "--data-dir", data_dir] if data_dir else argv) == 0
    assert spec.default_dataset_id in capsys.readouterr().out
    dataset = minari.load_dataset(spec.default_dataset_id)
    built = spec.build(steps, 1, data_dir, None)  # deterministic for a seed: the same data again
    assert dataset.observation_space == built.observation_space
    assert dataset.action_space == built.action_space
    episodes = _episodes(dataset)
    assert len(episodes) == len(built.episodes) == dataset.total_episodes
    assert dataset.total_steps == sum(len(ep) for ep in built.episodes)
    if task != "door-human" and not task.endswith(("-low", "-zero")):
        assert steps <= dataset.total_steps
    metadata = dataset.storage.metadata
    assert metadata["ref_min_score"] == built.ref_min_score
    assert metadata["ref_max_score"] == built.ref_max_score
    assert "seed 1" in metadata["description"].lower() or task == "door-human"
    for loaded, made in zip(episodes, built.episodes, strict=True):
        np.testing.assert_allclose(loaded.rewards, made.rewards)
        np.testing.assert_allclose(loaded.actions, made.actions, rtol=1e-6)
        np.testing.assert_array_equal(loaded.terminations, made.terminations)
        np.testing.assert_array_equal(loaded.truncations, made.truncations)
        assert loaded.terminations[-1] or loaded.truncations[-1]
        assert dataset.observation_space.contains(
            gym.spaces.utils.unflatten(
                dataset.observation_space, gym.spaces.flatten(dataset.observation_space, _first(loaded.observations))
            )
        )
    if task.startswith(("door", "pen", "relocate")):
        # binary reward: 1 only at a terminal success step
        for loaded in episodes:
            assert set(np.unique(loaded.rewards)) <= {0.0, 1.0}
            np.testing.assert_array_equal(loaded.rewards == 1.0, loaded.terminations)
        if task.endswith("-zero"):
            assert all(loaded.rewards.sum() == 0 for loaded in episodes)
    if task.startswith("pointmaze"):
        assert set(np.unique(np.concatenate([ep.rewards for ep in episodes]))) <= {0.0, 1.0}
        assert not any(ep.terminations.any() for ep in episodes)


def _first(observations):
    if isinstance(observations, dict):
        return {key: _first(value) for key, value in observations.items()}
    return observations[0]


def test_sac_replay_buffer_to_episodes():
    from sb3_road.datasets.locomotion import sac_replay_episodes

    # no gradient step (learning_starts = run length): only the buffer -> episodes conversion is exercised
    episodes, final_return = sac_replay_episodes(1100, seed=0, learning_starts=1100)
    assert [len(ep) for ep in episodes] == [1000, 100]
    assert episodes[0].truncations[-1] and not episodes[0].terminations.any()
    assert episodes[1].truncations[-1]
    assert all(len(ep.observations) == len(ep) + 1 for ep in episodes)
    env = gym.make("HalfCheetah-v5")
    assert env.observation_space.contains(episodes[0].observations[-1].astype(np.float64))
    assert final_return == pytest.approx(episodes[0].episode_return)


def test_collect_seed_changes_data():
    first = COLLECT_TASKS["pointmaze-umaze-diverse"].build(200, 0, None, None)
    again = COLLECT_TASKS["pointmaze-umaze-diverse"].build(200, 0, None, None)
    other = COLLECT_TASKS["pointmaze-umaze-diverse"].build(200, 1, None, None)
    np.testing.assert_array_equal(first.episodes[0].actions, again.episodes[0].actions)
    assert not np.array_equal(first.episodes[0].actions, other.episodes[0].actions)


def test_evalgoal_play_rewards_the_evaluation_goal():
    from sb3_road.envs.maze import EVAL_CELLS, GOAL_RADIUS, make_maze_env

    play = COLLECT_TASKS["pointmaze-umaze-play"].build(600, 0, None, None)
    relabeled = COLLECT_TASKS["pointmaze-umaze-play-evalgoal"].build(600, 0, None, None)
    maze = make_maze_env("point", "umaze").unwrapped.maze
    eval_goal = maze.cell_rowcol_to_xy(np.array(EVAL_CELLS["umaze"][1]))
    assert len(play.episodes) == len(relabeled.episodes) == 2
    for before, after in zip(play.episodes, relabeled.episodes, strict=True):
        # the same behaviour: states and actions
        np.testing.assert_array_equal(before.actions, after.actions)
        np.testing.assert_array_equal(before.observations["achieved_goal"], after.observations["achieved_goal"])
        np.testing.assert_array_equal(before.observations["observation"], after.observations["observation"])
        # one evaluation goal per episode, inside the evaluation cell's +-0.25-cell noise
        goals = after.observations["desired_goal"]
        np.testing.assert_array_equal(goals, np.repeat(goals[:1], len(goals), axis=0))
        assert np.all(np.abs(goals[0] - eval_goal) <= 0.25 * maze.maze_size_scaling)
        assert not np.allclose(before.observations["desired_goal"], goals)
        # rewarded where the next state is within the goal radius of it, whatever the controller's goal
        distance = np.linalg.norm(after.observations["achieved_goal"][1:] - goals[0], axis=1)
        np.testing.assert_array_equal(after.rewards, (distance <= GOAL_RADIUS).astype(np.float64))
        assert after.success == bool(after.rewards.any())
    # seed 0's first episode passes through the evaluation goal; the play data's own rewards are elsewhere
    assert relabeled.episodes[0].rewards.sum() > 0 and relabeled.episodes[1].rewards.sum() == 0
    assert "evaluation goal" in relabeled.description


def test_collect_loads_through_offline_dataset(data_dir):
    from sb3_road.common import datasets

    assert main(["collect", "door-cloned", "--steps", "400", "--data-dir", data_dir, "--no-progress"]) == 0
    ds = datasets.OfflineDataset.from_minari("sb3_road/door-cloned-v0")
    assert ds.observations.shape[1] == gym.make("sb3_road/door-binary-v0").observation_space.shape[0]
    assert ds.ref_min_score == 0.0 and ds.ref_max_score == 1.0
    assert len(ds) == minari.load_dataset("sb3_road/door-cloned-v0").total_steps
    np.testing.assert_array_equal(ds.terminals, ds.rewards == 1.0)
    assert main(["collect", "pointmaze-umaze-diverse", "--steps", "300", "--no-progress"]) == 0
    ds = datasets.OfflineDataset.from_minari("sb3_road/pointmaze-umaze-diverse-v0")
    assert ds.observations.shape[1] == gym.make("sb3_road/PointMaze-UMaze-Eval-v0").observation_space.shape[0] == 8


def _rollout_raw(env, steps, seed):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    observations, actions, rewards = [obs], [], []
    for _ in range(steps):
        action = env.action_space.sample()
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
    return make_episode(observations, actions, rewards, [False] * steps, [False] * (steps - 1) + [True])


@pytest.mark.parametrize("kind", ["antmaze", "kitchen"])
def test_d4rl_like_dict_datasets_through_offline_dataset(kind):
    """Datasets with the structure of Minari's D4RL antmaze / kitchen ones (Dict and nested Dict observations)."""
    from sb3_road.common import datasets

    if kind == "antmaze":
        from sb3_road.envs.maze import make_maze_env

        raw_env = make_maze_env("ant", "large", continuing_task=True)
        eval_id = "sb3_road/AntMaze-Large-Eval-v0"
    else:
        from sb3_road.envs.kitchen import make_kitchen_env

        raw_env = make_kitchen_env()
        eval_id = "sb3_road/kitchen-v0"
        assert isinstance(raw_env.observation_space["achieved_goal"], gym.spaces.Dict)
    episode = _rollout_raw(raw_env, 6, seed=0)
    dataset_id = f"test/{kind}-like-v0"
    write_minari_dataset(
        dataset_id, [episode], raw_env.observation_space, raw_env.action_space, 0.0, 1.0, f"{kind}-like test data"
    )
    # the same structure with an evaluation env recorded, as Minari's D4RL datasets have
    write_minari_dataset(
        f"test/{kind}-like-eval-v0",
        [episode],
        raw_env.observation_space,
        raw_env.action_space,
        0.0,
        1.0,
        "x",
        eval_env=eval_id,
    )
    assert (
        datasets.OfflineDataset.from_minari(f"test/{kind}-like-eval-v0").observations.shape[1]
        == gym.make(eval_id).observation_space.shape[0]
    )
    ds = datasets.OfflineDataset.from_minari(dataset_id)
    eval_env = gym.make(eval_id)
    assert ds.observations.shape == (6, eval_env.observation_space.shape[0])
    # the eval wrapper flattens a raw observation into the very same vector
    raw_first = _first(episode.observations)
    wrapper = eval_env.env
    while not isinstance(wrapper, gym.wrappers.FlattenObservation):
        wrapper = wrapper.env
    np.testing.assert_allclose(ds.observations[0], wrapper.observation(raw_first), rtol=1e-6)
    assert ds.ref_min_score == 0.0 and ds.ref_max_score == 1.0


def test_existing_dataset_not_overwritten(capsys):
    args = ["collect", "pointmaze-umaze-play", "--steps", "100", "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert main([*args, "--overwrite", "--steps", "150"]) == 0
    assert minari.load_dataset("sb3_road/pointmaze-umaze-play-v0").total_steps == 150
    assert main([*args, "--dataset-id", "mine/other-v0"]) == 0
    assert minari.load_dataset("mine/other-v0").total_steps == 100


def test_unknown_task(capsys):
    assert main(["collect", "antmaze-huge-diverse"]) == 2
    err = capsys.readouterr().err
    assert "Unknown task 'antmaze-huge-diverse'" in err and "pointmaze-medium-diverse" in err and "door-human" in err


def test_missing_and_corrupt_data(tmp_path, capsys):
    missing = tmp_path / "nowhere"
    assert main(["collect", "door-human", "--data-dir", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "door-v0_demos.npz").write_bytes(b"not a zip file at all")
    (bad / "pen-v0_policy.npz").write_bytes(b"\x00" * 64)
    assert main(["collect", "door-human", "--data-dir", str(bad), "--no-progress"]) == 2
    assert "Corrupt" in capsys.readouterr().err
    assert main(["collect", "pen-expert", "--data-dir", str(bad), "--no-progress"]) == 2
    assert "Corrupt" in capsys.readouterr().err
    assert main(["collect", "relocate-expert", "--data-dir", str(bad), "--no-progress"]) == 2
    assert "Missing data file" in capsys.readouterr().err
    np.savez(bad / "door-v0_policy.npz", W0=np.zeros(3))
    assert main(["collect", "door-expert", "--data-dir", str(bad), "--no-progress"]) == 2
    assert "missing arrays" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(os.environ["MINARI_DATASETS_PATH"], "sb3_road", "door-expert-v0"))


@pytest.mark.parametrize("maze", ["umaze", "medium", "large"])
def test_waypoint_controller_reaches_eval_goal(maze):
    from sb3_road.datasets.maze import QIterationPlanner, WaypointController
    from sb3_road.envs import maze_env_id
    from sb3_road.envs.maze import maze_layout

    env = gym.make(maze_env_id("point", maze))
    controller = WaypointController(env.unwrapped.maze, QIterationPlanner(maze_layout(maze)))
    for seed in range(2):
        obs, _ = env.reset(seed=seed)
        while True:
            raw = gym.spaces.unflatten(env.unwrapped.observation_space, obs)
            obs, reward, terminated, truncated, info = env.step(controller(raw).astype(np.float32))
            if terminated or truncated:
                break
        assert terminated and info["is_success"] and reward == 1.0


def test_planner_shortest_path():
    from sb3_road.datasets.maze import QIterationPlanner
    from sb3_road.envs.maze import maze_layout

    planner = QIterationPlanner(maze_layout("umaze"))
    path = [(1, 1)]
    while path[-1] != (3, 1):
        path.append(planner.next_cell(path[-1], (3, 1)))
    assert path == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    with pytest.raises(ValueError, match="wall"):
        planner.q_values((0, 0))


@pytest.mark.parametrize("task", ["door", "pen", "relocate"])
def test_expert_rollouts_succeed(task, data_dir):
    from sb3_road.datasets.adroit import DAPGPolicy, rollout_episodes

    episodes = rollout_episodes(task, DAPGPolicy.load(data_dir, task), 4 * 200, seed=0)
    complete = [ep for ep in episodes if ep.terminations[-1] or len(ep) == 200]
    # door and relocate: every episode; pen's mean-action expert solves about three in four (docs/tasks.md)
    needed = 0.5 if task == "pen" else 1.0
    assert np.mean([ep.success for ep in complete]) >= needed
    for ep in episodes:
        assert ep.episode_return == float(ep.success)


def test_door_human_rewards_from_success_rule(data_dir):
    from sb3_road.datasets.adroit import door_human_episodes, load_door_demos
    from sb3_road.envs.adroit import door_success_from_observation

    demos = load_door_demos(data_dir)
    episodes = door_human_episodes(data_dir)
    assert len(demos) == len(episodes) == 25
    for demo, ep in zip(demos, episodes, strict=True):
        opened = door_success_from_observation(demo["observations"][1:])
        assert ep.success == bool(opened.any())
        if ep.success:
            assert len(ep) == int(np.argmax(opened)) + 1 and ep.rewards[-1] == 1.0 and ep.terminations[-1]
        else:
            assert len(ep) == len(demo["observations"]) - 1 and ep.truncations[-1]
        np.testing.assert_array_equal(ep.observations[: len(ep)], demo["observations"][: len(ep)])


def test_low_quality_variants():
    from sb3_road.datasets.adroit import low_quality

    def ep(length, success):
        rewards = np.zeros(length)
        rewards[-1] = float(success)
        terms = np.zeros(length, dtype=bool)
        terms[-1] = success
        return Episode(
            np.zeros((length + 1, 2)),
            np.zeros((length, 1)),
            rewards,
            terms,
            ~terms & (np.arange(length) == length - 1),
            success,
        )

    episodes = [ep(10, True), ep(50, True), ep(20, False), ep(30, True)]
    low = low_quality(episodes, "quantile", quantile=0.75)
    # failure first, then the slowest successes; the fastest success (length 10) is dropped
    assert sorted(len(e) for e in low) == [20, 30, 50]
    zero = low_quality(episodes, "zero")
    assert [len(e) for e in zero] == [9, 49, 20, 29]
    assert all(e.rewards.sum() == 0 and not e.terminations.any() and e.truncations[-1] for e in zero)
    assert all(len(e.observations) == len(e) + 1 for e in zero)
    with pytest.raises(ValueError, match="Unknown low-quality mode"):
        low_quality(episodes, "median")


def test_halfcheetah_medium_and_medium_replay_share_one_sac_run():
    # `halfcheetah-medium` and `-medium-replay` of one size and seed claim to be the policy and the buffer of the
    # same SAC run: that needs the run to be reproducible from its seed
    import torch

    from sb3_road.datasets.locomotion import train_sac

    first, second, other = train_sac(200, seed=3), train_sac(200, seed=3), train_sac(200, seed=4)
    np.testing.assert_array_equal(first.replay_buffer.observations, second.replay_buffer.observations)
    np.testing.assert_array_equal(first.replay_buffer.actions, second.replay_buffer.actions)
    for a, b in zip(first.policy.parameters(), second.policy.parameters(), strict=True):
        assert torch.equal(a, b)
    assert not np.array_equal(first.replay_buffer.actions, other.replay_buffer.actions)
