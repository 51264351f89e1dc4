import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.monitor import Monitor
from tests.conftest import PointEnv, make_point_dataset

from sb3_road import CalQL, MixedReplayBuffer, OfflineDataset
from sb3_road.common.callbacks import ROADCallback
from sb3_road.common.checkpoints import (
    CheckpointError,
    ResumableEnv,
    checkpoint_name,
    dataset_checksum,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)

th.set_num_threads(1)


def make_model(dataset_path, seed=3):
    model = CalQL(
        "MlpPolicy",
        ResumableEnv(Monitor(PointEnv())),
        replay_buffer_class=MixedReplayBuffer,
        replay_buffer_kwargs=dict(dataset=dataset_path),
        batch_size=16,
        cql_n_actions=2,
        learning_starts=50,  # steps 37 to 50 act with the action space's own random generator
        train_freq=1,  # rollouts of one step: learn(37) stops in the middle of an episode
        cql_lagrange=True,  # a Lagrange multiplier and its optimizer to restore
        policy_kwargs=dict(net_arch=[16, 16]),
        seed=seed,
    )
    callback = ROADCallback(seed=seed, update_every_steps=15, reward="return")
    return model, callback


def weights(model):
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


@pytest.fixture
def dataset_path(tmp_path):
    path = str(tmp_path / "point.npz")
    make_point_dataset(n_episodes=6).to_npz(path)
    return path


def test_resumed_model_continues_bit_for_bit(tmp_path, dataset_path):
    # an uninterrupted run: pre-train, 37 online steps (mid-episode), checkpoint, 40 more steps
    model, callback = make_model(dataset_path)
    model.pretrain(15)
    model.learn(37, callback=callback)
    path = save_checkpoint(str(tmp_path / "ckpt"), model, callback, run_state={"note": 1})
    model.learn(40, callback=callback, reset_num_timesteps=False)

    # a new process would build the same model and load the checkpoint
    resumed, resumed_callback = make_model(dataset_path, seed=3)
    np.random.seed(123)  # random states that the checkpoint must replace
    th.manual_seed(123)
    restored = load_checkpoint(path, resumed, resumed_callback)
    assert restored["run_state"] == {"note": 1} and restored["exact_envs"]
    assert resumed.num_timesteps == 37 and resumed._n_offline_updates == 15 and resumed.replay_buffer.pos == 37
    resumed.learn(40, callback=resumed_callback, reset_num_timesteps=False)

    expected, got = weights(model), weights(resumed)
    assert all(th.equal(expected[k], got[k]) for k in expected)
    assert th.equal(model.log_alpha_prime, resumed.log_alpha_prime)
    assert model._n_updates == resumed._n_updates and model.num_timesteps == resumed.num_timesteps == 77
    assert callback.history == resumed_callback.history and len(callback.history) >= 3
    assert callback.strategy.arm_counts() == resumed_callback.strategy.arm_counts()
    for name in ("observations", "actions", "rewards", "dones", "mc_returns"):
        assert np.array_equal(getattr(model.replay_buffer, name)[:77], getattr(resumed.replay_buffer, name)[:77]), name


def test_the_checkpoint_refuses_a_changed_dataset(tmp_path, dataset_path):
    model, callback = make_model(dataset_path)
    model.learn(20, callback=callback)
    path = save_checkpoint(str(tmp_path / "ckpt"), model, callback)
    make_point_dataset(n_episodes=6, seed=1).to_npz(dataset_path)  # the file changes under the run
    resumed, resumed_callback = make_model(dataset_path)
    with pytest.raises(CheckpointError, match="dataset changed"):
        load_checkpoint(path, resumed, resumed_callback)
    assert dataset_checksum(OfflineDataset.from_npz(dataset_path)) != dataset_checksum(make_point_dataset(n_episodes=6))


def test_incomplete_checkpoints_are_never_used_and_are_cleaned_up(tmp_path, dataset_path):
    model, callback = make_model(dataset_path)
    model.learn(20, callback=callback)
    folder = tmp_path / "checkpoints"
    first = save_checkpoint(str(folder / checkpoint_name(0, 10)), model, callback)
    second = save_checkpoint(str(folder / checkpoint_name(0, 20)), model, callback)
    # what a kill leaves: a staging folder of a dead process, and a newer folder without its manifest
    (folder / ".tmp-ckpt-0000000000-000000000030-999999999").mkdir()
    (folder / checkpoint_name(0, 40)).mkdir()
    (folder / checkpoint_name(0, 40) / "model.pt").write_bytes(b"half")
    assert latest_checkpoint(str(folder)) == second and list_checkpoints(str(folder)) == [first, second]
    prune_checkpoints(str(folder), keep=1)
    assert os.listdir(folder) == [os.path.basename(second)]
    with pytest.raises(CheckpointError, match="already exists"):
        save_checkpoint(second, model, callback)
    with pytest.raises(CheckpointError, match="not a complete checkpoint"):
        load_checkpoint(str(tmp_path), model, callback)


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "sb3_road/PointMaze-UMaze-Eval-v0"])
def test_resumable_env_rebuilds_the_state_by_replay(env_id):
    if env_id.startswith("sb3_road/"):
        pytest.importorskip("gymnasium_robotics")
        import sb3_road.envs  # noqa: F401

    def make():
        env = gym.make(env_id)
        if isinstance(env.observation_space, gym.spaces.Dict):
            env = gym.wrappers.FlattenObservation(env)
        return ResumableEnv(Monitor(env))

    env, copy = make(), make()
    env.reset(seed=5)
    for _ in range(3):  # the second episode starts from the generator as the first left it
        env.step(env.action_space.sample())
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    copy.reset(seed=99)
    copy.restore(env.get_state())
    action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
    first, second = env.step(action), copy.step(action)
    assert np.array_equal(first[0], second[0]) and first[1] == second[1]
    assert env.env.get_episode_rewards() == [] and env.env.rewards == copy.env.rewards  # Monitor's return rebuilt


def tiny_run_config(dataset_path, **changes):
    from tests.conftest import POINT_ENV_ID

    config = dict(
        env=POINT_ENV_ID, dataset=dataset_path, offline_steps=10, online_steps=60, eval_every=0, eval_episodes=1,
        checkpoint_every=20, batch_size=16, cql_n_actions=2, policy_kwargs={"net_arch": [16, 16]},
        mixing_kwargs={"update_every_steps": 20, "reward": "return"},
    )  # fmt: skip
    config.update(changes)
    return config


def test_train_run_reports_each_checkpoint_and_cleans_dead_staging(tmp_path, dataset_path):
    from sb3_road.training import train_run

    out = tmp_path / "runs" / "run"
    dead = tmp_path / "runs" / ".run.tmp-999999999-1"  # what an older version left when killed
    dead.mkdir(parents=True)
    (dead / "progress.csv").write_text("x")
    seen = []
    result = train_run(
        tiny_run_config(dataset_path),
        out=str(out),
        progress_bar=False,
        on_checkpoint=lambda p, r: seen.append((p, len(r.evaluations))),
    )
    names = [os.path.basename(path) for path, _ in seen]
    # the offline multiple (10 < 20: none), after pre-training, at 20, 40 online steps, and the final one
    assert names == [checkpoint_name(10, 0), checkpoint_name(10, 20), checkpoint_name(10, 40), checkpoint_name(10, 60)]
    assert [n for _, n in seen] == [1, 1, 1, 2] and result.out == str(out)
    assert not dead.exists() and sorted(os.listdir(tmp_path / "runs")) == ["run"]
    assert os.listdir(out / "checkpoints") == [checkpoint_name(10, 60)]


def test_resume_refuses_a_run_that_is_still_running(tmp_path, dataset_path):
    import socket
    import subprocess

    from sb3_road.training import RUNNING, train_run

    out = tmp_path / "run"
    train_run(tiny_run_config(dataset_path, online_steps=20), out=str(out), progress_bar=False)
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        (out / RUNNING).write_text(f"pid {sleeper.pid}\nhost {socket.gethostname()}\nstarted now\n")
        with pytest.raises(ValueError, match=f"still running \\(pid {sleeper.pid}"):
            train_run(resume=str(out), overrides={"online_steps": 40}, progress_bar=False)
    finally:
        sleeper.kill()
        sleeper.wait()
    # what a kill in the middle of writing a file leaves behind
    (out / "mixing_history.csv.tmp-999999999").write_text("half")
    (out / ".model-999999999.zip").write_bytes(b"half")
    result = train_run(resume=str(out), overrides={"online_steps": 40}, progress_bar=False)  # its process is gone
    assert not (out / RUNNING).exists() and result.evaluations[-1][0] == 40
    assert not [name for name in os.listdir(out) if "999999999" in name]


@pytest.mark.parametrize("mixing", ["road", "balanced-replay"])
def test_a_run_goes_on_from_a_copied_checkpoint_alone(tmp_path, dataset_path, mixing):
    # what a sweep's trial restart does: the checkpoint folder was copied elsewhere (Ray Tune's storage), the run
    # folder is gone; a new folder made from the copy resumes and ends as the uninterrupted run
    import shutil

    from sb3_road.training import restore_run_folder, train_run

    config = tiny_run_config(dataset_path, deterministic=True, mixing=mixing)
    if mixing == "balanced-replay":
        config["mixing_kwargs"] = {"batch_size": 16}
    reference = train_run(config, out=str(tmp_path / "reference"), progress_bar=False)
    copies = tmp_path / "storage"

    def keep_a_copy(path, result):
        if os.path.basename(path) == checkpoint_name(10, 40):
            shutil.copytree(path, copies / "checkpoint_000002")

    train_run(config, out=str(tmp_path / "first"), progress_bar=False, on_checkpoint=keep_a_copy)
    shutil.rmtree(tmp_path / "first")
    out = restore_run_folder(str(copies / "checkpoint_000002"), str(tmp_path / "restored"))
    assert os.listdir(os.path.join(out, "checkpoints")) == [checkpoint_name(10, 40)]
    result = train_run(resume=out, progress_bar=False)
    assert result.evaluations == reference.evaluations
    expected, got = (CalQL.load(os.path.join(run, "model.zip")).policy.state_dict() for run in (reference.out, out))
    assert all(th.equal(expected[k], got[k]) for k in expected)
    # Balanced Replay's callback drops, when learn() starts, the batches drawn before it (not rescored): its br/
    # statistics of the next update differ after a resume, its weights and evaluations do not
    for name in ("mixing_history.csv", "progress.csv") if mixing != "balanced-replay" else ():
        rows = [open(os.path.join(run, name)).read().splitlines() for run in (out, reference.out)]
        if name == "progress.csv":  # wall-clock columns aside
            header = rows[0][0].split(",")
            keep = [i for i, key in enumerate(header) if not key.startswith("time/") or key.endswith("steps")]
            rows = [[",".join(line.split(",")[i] for i in keep) for line in table] for table in rows]
        assert rows[0] == rows[1], name
    with pytest.raises(CheckpointError, match="not a complete checkpoint"):
        restore_run_folder(str(tmp_path), str(tmp_path / "other"))


class _FlakyPointEnv(PointEnv):
    """PointEnv whose step() raises once the test marks the instance broken (it marks the evaluation's copy)."""

    instances: list["_FlakyPointEnv"] = []

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.broken = False
        _FlakyPointEnv.instances.append(self)

    def step(self, action):
        if self.broken:
            raise RuntimeError("the simulator lost its connection")
        return super().step(action)


def test_an_evaluation_env_that_breaks_online_stops_without_a_checkpoint_of_that_step(tmp_path, dataset_path):
    # the evaluation runs inside a step's callbacks, when SB3 has counted the step but not stored its transition:
    # a checkpoint there would be of a step without its transition, so the run stops on its last checkpoint, and
    # --resume evaluates that step again
    from sb3_road.common.guards import TrainingStopped
    from sb3_road.training import train_run

    env_id = "test/FlakyPoint-v0"
    if env_id not in gym.envs.registry:
        gym.register(env_id, entry_point=_FlakyPointEnv)
    _FlakyPointEnv.instances = []

    def break_the_evaluation_env(step, score, ratio):
        if step == 0:  # the training env is the first copy made, the evaluation's the second
            _FlakyPointEnv.instances[1].broken = True

    out = tmp_path / "run"
    config = tiny_run_config(dataset_path, env=env_id, online_steps=40, eval_every=20, checkpoint_every=20)
    with pytest.raises(TrainingStopped, match=r"the evaluation environment's step\(\) raised RuntimeError") as stopped:
        train_run(config, out=str(out), progress_bar=False, on_evaluation=break_the_evaluation_env)
    message = str(stopped.value)
    assert "at online step 20" in message and "the last good checkpoint is" in message and "--resume" in message
    assert os.listdir(out / "checkpoints") == [checkpoint_name(10, 0)]  # the end of pre-training, nothing later
    result = train_run(resume=str(out), progress_bar=False)  # a healthy environment again
    assert [step for step, *_ in result.evaluations] == [0, 20, 40]
