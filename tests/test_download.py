"""
The opt-in download of Minari datasets (``--download``, ``download: true``, ``from_minari(..., download=True)``).

This machine cannot reach Minari's remote, so these tests go up to the Minari call and no further:
``minari.download_dataset`` is replaced by a stand-in that writes a real (tiny) Minari dataset into the local
store with the project's own writer, as a successful download would leave it. Everything on sb3_road's side of
that call (the flag, the config key, the lookup before and after, the error messages) is the real code.
"""

import numpy as np
import pytest
import torch as th
import yaml
from tests.conftest import POINT_ENV_ID, PointEnv

from sb3_road import OfflineDataset
from sb3_road.cli import main
from sb3_road.config import resolve_config

minari = pytest.importorskip("minari")

th.set_num_threads(1)

DATASET_ID = "sb3_road_test/point-remote-v0"


def write_point_dataset(dataset_id: str, n_episodes: int = 6) -> None:
    """A few noisy goal-directed PointEnv episodes, written into the local Minari store."""
    from sb3_road.datasets.writer import make_episode, write_minari_dataset

    env, rng, episodes = PointEnv(), np.random.default_rng(0), []
    for index in range(n_episodes):
        obs, _ = env.reset(seed=index)
        steps = {key: [] for key in ("obs", "act", "rew", "term", "trunc")}
        steps["obs"].append(obs)
        while True:
            action = np.clip((1.0 - obs) * 3 + rng.standard_normal(2), -1, 1).astype(np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            for key, value in zip(("obs", "act", "rew", "term", "trunc"), (obs, action, reward, terminated, truncated)):
                steps[key].append(value)
            if terminated or truncated:
                break
        episodes.append(make_episode(steps["obs"], steps["act"], steps["rew"], steps["term"], steps["trunc"]))
    write_minari_dataset(dataset_id, episodes, env.observation_space, env.action_space, 0.0, 1.0, "PointEnv test data")


@pytest.fixture
def remote(monkeypatch):
    """Stands in for Minari's remote: records the ids asked for and writes the dataset locally."""
    calls = []

    def download_dataset(dataset_id: str, force_download: bool = False) -> None:
        calls.append(dataset_id)
        if dataset_id != DATASET_ID:
            raise ValueError(f"Couldn't find any version for dataset {dataset_id} in the remote.")
        write_point_dataset(dataset_id)

    monkeypatch.setattr(minari, "download_dataset", download_dataset)
    return calls


def test_default_never_downloads(remote):
    with pytest.raises(ValueError, match=r"not in the local store.*--download"):
        OfflineDataset.from_minari(DATASET_ID)
    assert remote == []


def test_download_fetches_a_missing_dataset_once(remote):
    dataset = OfflineDataset.from_minari(DATASET_ID, download=True)
    assert remote == [DATASET_ID]
    assert dataset.source == DATASET_ID and dataset.observations.shape[1] == 2 and dataset.num_episodes == 6
    # a dataset that is already local is read from the store, never fetched again
    again = OfflineDataset.load(DATASET_ID, download=True)
    assert remote == [DATASET_ID] and len(again) == len(dataset)


def test_a_failed_download_names_the_dataset_and_the_fix(remote):
    with pytest.raises(ValueError, match=r"Could not download the Minari dataset 'nobody/nothing-v0'.*minari list remote"):
        OfflineDataset.from_minari("nobody/nothing-v0", download=True)
    assert remote == ["nobody/nothing-v0"]


def test_download_config_key():
    assert resolve_config({"env": POINT_ENV_ID, "dataset": DATASET_ID})["download"] is False
    assert resolve_config({"env": POINT_ENV_ID, "dataset": DATASET_ID, "download": True})["download"] is True
    with pytest.raises(ValueError, match="'download' must be true or false"):
        resolve_config({"env": POINT_ENV_ID, "dataset": DATASET_ID, "download": "yes"})


def test_train_download_flag(tmp_path, remote, capsys):
    base = ["train", "--env", POINT_ENV_ID, "--dataset", DATASET_ID, "--offline-steps", "5", "--online-steps", "40"]
    base += ["--eval-every", "0", "--eval-episodes", "1", "--no-progress", "-p", "batch_size=16", "-p", "cql_n_actions=2"]
    base += ["-p", "policy_kwargs={net_arch: [16, 16]}"]
    # without the flag: exit code 2, and the message offers the flag
    assert main([*base, "--out", str(tmp_path / "local-only")]) == 2
    assert "--download" in capsys.readouterr().err and remote == []
    # with it: Minari's download is asked for the dataset, and the run goes on with it
    out = tmp_path / "downloaded"
    assert main([*base, "--download", "--out", str(out)]) == 0
    assert remote == [DATASET_ID]
    config = yaml.safe_load((out / "config.yml").read_text())
    assert config["download"] is True and config["dataset"] == DATASET_ID
