"""
d3rlpy's side of issue 10's fine-tuning dip, term by term: the peer of ``finetune_terms.py``.

d3rlpy 2.8.1's ``CalQL`` pre-trains offline on the same Minari dataset as an sb3_road pre-training run, then
fine-tunes with d3rlpy's own ``fit_online`` loop and its own ``MixedReplayBuffer`` (a share of each batch from the
offline data, the rest from a FIFO online buffer). After every finished behaviour episode the script records the
same terms as ``finetune_terms.py`` (online rows and episodes, online rows of a batch, the share of those whose
return-to-go is their episode's full one and its mean, the temperature, the policy's std, Q on the offline and the
online rows, the episode's return and success), and it evaluates the deterministic policy every ``--eval-every``
steps. The JSON has ``finetune_terms.py``'s layout, so that ``compare_finetune_terms.py`` reads both.

    MINARI_DATASETS_PATH=/work/data/minari python benchmarks/d3rlpy_finetune_terms.py \
        /work/runs/study/pretrain/pointmaze-medium-diverse/calql/s0 --online-steps 3000 --mixing fixed:0.5 \
        --eval-every 500 --out benchmarks/results/finetune-terms-pointmaze-medium-d3rlpy.json

Run it with sb3_road's Python. It is two processes:

- this one (sb3_road's environment) reads the pre-training run's ``config.yml``, holds the environments (the same
  ``gym.make`` of the same id as sb3_road's run, seeded alike) and evaluates with sb3_road's own ``Evaluator``;
- a worker, this same file run by ``benchmarks/.venv-d3rlpy``'s Python (made once by ``d3rlpy_venv.py``; d3rlpy
  pins gymnasium 1.0, which sb3_road's tasks do not run on), reads the dataset with h5py, trains d3rlpy and
  reaches the environments through a proxy ``gymnasium.Env`` that forwards ``reset``/``step`` over a pipe.

Variants: ``--no-write-at-termination`` (d3rlpy's default buffer: online rows enter at every step, updates from
step 2), ``--update-start-step``, ``--update-interval`` / ``--n-updates``, ``--transition-picker sparse`` (d3rlpy's
failure rule for returns-to-go), ``--record-every N`` (terms also every N steps inside episodes).

Both sides see one environment implementation, and the worker's flattened dataset is checked against
sb3_road's own reading of it (hashes of every array, and the returns-to-go of the first episodes).
"""

import argparse
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
#: episodes whose returns-to-go the two sides compare before training
CHECKED_EPISODES = 3


def array_digest(array: np.ndarray, dtype: Any) -> str:
    """sha256 of an array's bytes in a fixed dtype and layout (the same on both sides)."""
    return hashlib.sha256(np.ascontiguousarray(array, dtype=dtype).tobytes()).hexdigest()[:16]


class Channel:
    """One JSON object per line each way."""

    def __init__(self, reader, writer) -> None:
        self.reader = reader
        self.writer = writer

    def send(self, message: dict[str, Any]) -> None:
        self.writer.write(json.dumps(message) + "\n")
        self.writer.flush()

    def receive(self) -> dict[str, Any]:
        line = self.reader.readline()
        if not line:
            raise RuntimeError("the other process of d3rlpy_finetune_terms.py stopped (see its stderr above)")
        return json.loads(line)


# ================================================================================== the worker (d3rlpy's venv)
def read_dataset(path: str, obs_keys: list[str]) -> dict[str, np.ndarray]:
    """
    The Minari file's episodes as flat arrays, observations flattened like sb3_road's ``flatten_batch`` (the Dict
    keys in ``obs_keys`` order, concatenated), the last observation of each episode left out (d3rlpy's
    ``MDPDataset`` takes one observation per step), the end of a recorded episode closing it as a timeout.
    """
    import h5py

    columns: dict[str, list[np.ndarray]] = {key: [] for key in ("obs", "actions", "rewards", "terminals", "timeouts")}
    with h5py.File(path, "r") as file:
        for name in sorted(file.keys(), key=lambda key: int(key.split("_")[-1])):
            episode = file[name]
            length = len(episode["rewards"])
            parts = [np.asarray(episode["observations"][key][:length]).reshape(length, -1) for key in obs_keys]
            columns["obs"].append(np.concatenate(parts, axis=1).astype(np.float32))
            columns["actions"].append(np.asarray(episode["actions"], dtype=np.float32).reshape(length, -1))
            columns["rewards"].append(np.asarray(episode["rewards"], dtype=np.float32).reshape(-1))
            terminals = np.asarray(episode["terminations"], dtype=bool).reshape(-1)
            timeouts = np.asarray(episode["truncations"], dtype=bool).reshape(-1).copy()
            timeouts[-1] |= not terminals[-1]
            columns["terminals"].append(terminals)
            columns["timeouts"].append(timeouts & ~terminals)
    return {key: np.concatenate(value) for key, value in columns.items()}


def make_picker(kind: str, failure_return: float, step_reward: float):
    """
    d3rlpy's transition picker for Cal-QL's returns-to-go of a sparse task, both read in raw reward units
    (d3rlpy's reward scaler is applied to them afterwards).

    ``"sparse"`` is d3rlpy's ``SparseRewardTransitionPicker`` (its Cal-QL reproduction's): a transition whose
    remaining rewards in its episode all equal ``step_reward`` gets ``failure_return``. ``"episode"`` is
    sb3_road's rule (``discounted_returns_to_go``): only an episode whose every reward equals ``step_reward`` gets
    ``failure_return`` at all its steps; the others keep their discounted return to the episode's end.
    """
    import d3rlpy

    if kind == "sparse":
        return d3rlpy.dataset.SparseRewardTransitionPicker(failure_return=failure_return, step_reward=step_reward)
    if kind != "episode":
        raise ValueError(f"Unknown transition picker {kind!r}: use 'episode' or 'sparse'.")
    import dataclasses

    class EpisodeFailureTransitionPicker:
        def __init__(self) -> None:
            self._basic = d3rlpy.dataset.BasicTransitionPicker()

        def __call__(self, episode, index):
            transition = self._basic(episode, index)
            if np.all(episode.rewards == step_reward):
                rewards_to_go = np.array([[failure_return]], dtype=np.float32)
                transition = dataclasses.replace(transition, rewards_to_go=rewards_to_go)
            return transition

    return EpisodeFailureTransitionPicker()


def make_proxy_env(channel: Channel, obs_dim: int, act_dim: int, log: list[tuple[int, float, bool]]):
    import gymnasium as gym

    class PipeEnv(gym.Env):
        """The behaviour environment, stepped over the pipe; keeps each finished episode's (step, return, success)."""

        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

        def __init__(self) -> None:
            self.steps = 0
            self.episode_return = 0.0
            self.finished = False

        def reset(self, *, seed=None, options=None):
            channel.send({"op": "reset"})
            reply = channel.receive()
            return np.asarray(reply["obs"], dtype=np.float32), {}

        def step(self, action):
            channel.send({"op": "step", "action": np.asarray(action, dtype=np.float64).reshape(-1).tolist()})
            reply = channel.receive()
            self.steps += 1
            self.episode_return += reply["reward"]
            if reply["terminated"] or reply["truncated"]:
                log.append((self.steps, self.episode_return, bool(reply["success"])))
                self.episode_return = 0.0
                self.finished = True
            obs = np.asarray(reply["obs"], dtype=np.float32)
            return obs, reply["reward"], reply["terminated"], reply["truncated"], {"is_success": reply["success"]}

    return PipeEnv()


def evaluate_remote(channel: Channel, algo, step: int) -> float:
    """
    Ask the sb3_road process to evaluate at online step ``step`` (which seeds the evaluation's episodes, as in an
    sb3_road run), and answer its observations (one row per environment copy) with the deterministic actions.
    """
    channel.send({"op": "evaluate", "step": int(step)})
    while True:
        message = channel.receive()
        if "score" in message:
            return float(message["score"])
        actions = algo.predict(np.asarray(message["obs"], dtype=np.float32))
        channel.send({"action": np.asarray(actions, dtype=np.float64).tolist()})


def record_terms(algo, online, offline, picker, settings: dict[str, Any], env, log) -> dict[str, Any]:
    """
    The terms of ``finetune_terms.TermRecorder``, on one extra batch drawn as d3rlpy's ``MixedReplayBuffer`` draws
    it (``int((1 - ratio) * B)`` online rows first, then offline rows), except that an online row also says whether
    its episode has ended (its return-to-go is then the full one).
    """
    import torch
    from d3rlpy.dataset import TransitionMiniBatch
    from d3rlpy.models.torch import get_parameter
    from d3rlpy.torch_utility import TorchMiniBatch

    batch_size = settings["batch_size"]
    n_online = int((1 - settings["offline_fraction"]) * batch_size) if online.transition_count > 0 else 0
    active = online._writer._active_episode
    transitions, finished = [], []
    for _ in range(n_online):
        episode, index = online.buffer[np.random.randint(online.buffer.transition_count)]
        finished.append(episode is not active)
        transitions.append(picker(episode, index))
    transitions += [offline.sample_transition() for _ in range(batch_size - n_online)]
    config = algo.config
    batch = TorchMiniBatch.from_batch(
        TransitionMiniBatch.from_transitions(transitions),
        gamma=config.gamma,
        compute_returns_to_go=True,
        device=algo._device,
        observation_scaler=config.observation_scaler,
        action_scaler=config.action_scaler,
        reward_scaler=config.reward_scaler,
    )
    modules = algo.impl._modules
    with torch.no_grad():
        q = algo.impl._q_func_forwarder.compute_expected_q(batch.observations, batch.actions, "min").view(-1)
        log_std = modules.policy(batch.observations).logstd
        returns = batch.returns_to_go.view(-1)[:n_online]
        temperature = float(get_parameter(modules.log_temp).exp())
        alpha = float(get_parameter(modules.log_alpha).exp().clamp(0, 1e6))
    finished_mask = torch.as_tensor(finished, dtype=torch.bool)
    return {
        "step": env.steps,
        "online_rows": int(online.transition_count),
        "finished_episodes": len(log),
        "offline_fraction": settings["offline_fraction"],
        "online_rows_in_batch": n_online,
        "online_rows_with_return": float(finished_mask.float().mean()) if n_online else None,
        "online_mean_return": float(returns[finished_mask].mean()) if bool(finished_mask.any()) else None,
        # what d3rlpy uses as the bound of the rows whose episode is still running (partial rewards, or the
        # picker's failure return when they are all step rewards)
        "online_unfinished_mean_return": float(returns[~finished_mask].mean()) if bool((~finished_mask).any()) else None,
        "ent_coef": temperature,
        "alpha_prime": alpha,
        "policy_std": float(log_std.exp().mean()),
        "q_offline_rows": float(q[n_online:].mean()) if n_online < batch_size else None,
        "q_online_rows": float(q[:n_online].mean()) if n_online else None,
        # online gradient steps taken so far
        "gradient_steps": int(algo.grad_step) - settings["offline_steps"],
        "last_episode_return": log[-1][1] if log else None,
        "last_episode_success": log[-1][2] if log else None,
    }


def worker() -> None:
    # the protocol owns the real stdout; whatever d3rlpy prints goes to stderr
    protocol_out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    channel = Channel(sys.stdin, protocol_out)
    settings = channel.receive()
    import torch

    torch.set_num_threads(1)
    import d3rlpy

    d3rlpy.seed(settings["seed"])
    arrays = read_dataset(settings["dataset_file"], settings["obs_keys"])
    digests = {
        "observations": array_digest(arrays["obs"], np.float32),
        "actions": array_digest(arrays["actions"], np.float32),
        "rewards": array_digest(arrays["rewards"], np.float32),
        "terminals": array_digest(arrays["terminals"], np.bool_),
        "timeouts": array_digest(arrays["timeouts"], np.bool_),
    }
    picker = make_picker(settings["transition_picker"], settings["failure_return_raw"], 0.0)
    offline = d3rlpy.dataset.MDPDataset(
        observations=arrays["obs"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"].astype(np.float32),
        timeouts=arrays["timeouts"].astype(np.float32),
        transition_picker=picker,
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )
    reward_scaler = d3rlpy.preprocessing.ConstantShiftRewardScaler(
        shift=settings["reward_bias"], multiplier=settings["reward_scale"], multiply_first=True
    )
    # the returns-to-go d3rlpy computes for the first episodes' transitions, for the check against sb3_road's
    from d3rlpy.torch_utility import _compute_return_to_go

    checked = []
    for episode in offline.episodes[:CHECKED_EPISODES]:
        for index in range(episode.transition_count):
            rewards_to_go = picker(episode, index).rewards_to_go
            checked.append(float(_compute_return_to_go(settings["gamma"], rewards_to_go, reward_scaler)[0]))
    channel.send(
        {
            "ready": True,
            "d3rlpy": d3rlpy.__version__,
            "torch": torch.__version__,
            "digests": digests,
            "transitions": int(offline.transition_count),
            "episodes": len(offline.episodes),
            "episode_transitions": [int(episode.transition_count) for episode in offline.episodes[:CHECKED_EPISODES]],
            "returns_to_go": checked,
        }
    )
    algo = d3rlpy.algos.CalQLConfig(
        actor_encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=settings["pi"]),
        critic_encoder_factory=d3rlpy.models.VectorEncoderFactory(hidden_units=settings["qf"]),
        actor_learning_rate=settings["actor_learning_rate"],
        critic_learning_rate=settings["critic_learning_rate"],
        temp_learning_rate=settings["actor_learning_rate"],
        alpha_learning_rate=settings["critic_learning_rate"],
        initial_alpha=math.e,
        batch_size=settings["batch_size"],
        gamma=settings["gamma"],
        tau=settings["tau"],
        n_action_samples=settings["n_action_samples"],
        conservative_weight=settings["conservative_weight"],
        alpha_threshold=settings["alpha_threshold"],
        max_q_backup=settings["max_q_backup"],
        reward_scaler=reward_scaler,
    ).create(device="cpu:0")
    start = time.time()
    algo.fit(
        offline,
        n_steps=settings["offline_steps"],
        n_steps_per_epoch=settings["offline_steps"],
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        show_progress=False,
        save_interval=10**9,
    )
    pretrain_s = time.time() - start

    log: list[tuple[int, float, bool]] = []
    env = make_proxy_env(channel, settings["obs_dim"], settings["act_dim"], log)
    online = d3rlpy.dataset.create_fifo_replay_buffer(
        limit=settings["online_steps"] + 1,
        env=env,
        transition_picker=picker,
        write_at_termination=settings["write_at_termination"],
    )
    mixed = d3rlpy.dataset.MixedReplayBuffer(
        primary_replay_buffer=online, secondary_replay_buffer=offline, secondary_mix_ratio=settings["offline_fraction"]
    )
    evaluations = [(0, evaluate_remote(channel, algo, 0))]
    rows, periodic_rows = [], []

    def callback(algo_, epoch: int, total_step: int) -> None:
        if env.finished:
            env.finished = False
            rows.append(record_terms(algo_, online, offline, picker, settings, env, log))
        elif settings["record_every"] and total_step % settings["record_every"] == 0:
            periodic_rows.append(record_terms(algo_, online, offline, picker, settings, env, log))
        if total_step % settings["eval_every"] == 0:
            evaluations.append((total_step, evaluate_remote(channel, algo_, total_step)))

    start = time.time()
    algo.fit_online(
        env,
        buffer=mixed,
        n_steps=settings["online_steps"],
        n_steps_per_epoch=settings["online_steps"],
        update_interval=settings["update_interval"],
        n_updates=settings["n_updates"],
        update_start_step=settings["update_start_step"],
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        show_progress=False,
        save_interval=10**9,
        callback=callback,
    )
    channel.send(
        {
            "op": "done",
            "pretrain_s": round(pretrain_s, 1),
            "online_s": round(time.time() - start, 1),
            "gradient_steps": int(algo.grad_step) - settings["offline_steps"],
            "evaluations": evaluations,
            "episodes": log,
            "train_calls": rows,
            "periodic_calls": periodic_rows,
        }
    )


# ================================================================================== the sb3_road process
class RemotePolicy:
    """What ``evaluate_policy`` calls ``predict`` on: the worker's d3rlpy policy, asked over the pipe."""

    def __init__(self, channel: Channel) -> None:
        self.channel = channel

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        assert deterministic, "the evaluation is deterministic"
        self.channel.send({"obs": np.asarray(observation, dtype=np.float64).tolist()})
        return np.asarray(self.channel.receive()["action"], dtype=np.float32), None


#: the settings of sb3_road's run that d3rlpy has no counterpart for, or only a different one
NOT_MATCHED = [
    "online loop: sb3_road collects a whole episode, then takes one gradient step per step collected "
    "(train_freq=(1, 'episode'), gradient_steps=-1); d3rlpy's fit_online updates every update_interval steps "
    "(here n_updates=1 every step, the same update-to-data ratio) from update_start_step on",
    "updates start: d3rlpy's loop draws its online share from the first update on and fails on an empty online "
    "buffer, so with write_at_termination its updates start at update_start_step (default: the episode limit, "
    "when the first episode has surely ended); sb3_road's start after the first episode, whatever its length",
    "offline transitions: d3rlpy's MDPDataset stores no next observation, so the last step of every "
    "time-limited episode is not a transition (one per 600-step episode); sb3_road keeps it",
    "initialisation: sb3_road's orthogonal init (gain sqrt(2), heads 1e-2) and log-std offset -1 (initial std "
    "about 0.37); d3rlpy's PyTorch default init and no offset (log-std clamped to [-20, 2])",
    "temperature loss: d3rlpy's -(exp(log_temp) * (log_prob - |A|)), SB3's -(log_ent_coef * (log_prob - |A|)): "
    "the same target entropy, gradients scaled by the temperature",
    "random streams: the networks, batches and policy samples differ (different libraries), the environment "
    "seeds are the same",
]


def worker_settings(config: dict[str, Any], args: argparse.Namespace, env, dataset) -> dict[str, Any]:
    """d3rlpy's settings from sb3_road's resolved run configuration."""
    from minari.storage.datasets_root_dir import get_dataset_path

    algo = str(config["algo"]).lower()
    if algo != "calql":
        raise ValueError(f"The pre-training run is {algo!r}; this comparison is for Cal-QL runs (algo: calql).")
    if str(config.get("mixing", "")).split(":")[0] != "fixed" and args.offline_fraction is None:
        raise ValueError("d3rlpy mixes at a fixed ratio only: give --offline-fraction, or a run with a fixed mixing.")
    kwargs = config.get("policy_kwargs") or {}
    net_arch = kwargs.get("net_arch", {})
    gamma, scale, bias = float(config["gamma"]), float(config["reward_scale"]), float(config["reward_bias"])
    if not np.isin(dataset.rewards, (0.0, 1.0)).all():
        raise ValueError("This comparison is for sparse {0, 1} reward datasets (sb3_road's failure-return rule applies).")
    # sb3_road's failure return (every scaled reward the failure reward, forever), in d3rlpy's raw reward units
    failure_return_raw = ((scale * 0.0 + bias) / (1.0 - gamma) - bias) / scale
    # d3rlpy's loop fails on an empty online buffer: with write_at_termination it has rows once the first episode
    # has ended (by the episode limit at the latest), without it from the second step on
    default_start = int(env.spec.max_episode_steps) if args.write_at_termination else 1
    offline_fraction = args.offline_fraction
    if offline_fraction is None:
        offline_fraction = (
            float(str(args.mixing).split(":")[1]) if ":" in str(args.mixing) else float(config["offline_fraction"])
        )
    source = Path(get_dataset_path(config["dataset"]))
    dataset_file = next(
        (path for path in (source / "data" / "main_data.hdf5", source / "main_data.hdf5") if path.exists()), None
    )
    if dataset_file is None:
        raise ValueError(f"No main_data.hdf5 under {source}: point MINARI_DATASETS_PATH at the store that holds it.")
    return {
        "seed": int(config["seed"] if args.seed is None else args.seed),
        "dataset_file": str(dataset_file),
        "obs_keys": list(dataset.source_observation_space.spaces),
        "obs_dim": int(env.observation_space.shape[0]),
        "act_dim": int(env.action_space.shape[0]),
        "pi": list(net_arch.get("pi", [256, 256])),
        "qf": list(net_arch.get("qf", [256, 256])),
        "actor_learning_rate": float(config["actor_learning_rate"]),
        "critic_learning_rate": float(config["critic_learning_rate"]),
        "batch_size": int(config["batch_size"]),
        "gamma": gamma,
        "tau": float(config["tau"]),
        "n_action_samples": int(config["cql_n_actions"]),
        "conservative_weight": float(config["cql_min_q_weight"]),
        "alpha_threshold": float(config["cql_target_action_gap"]),
        "max_q_backup": bool(config["cql_max_target_backup"]),
        "reward_scale": scale,
        "reward_bias": bias,
        "failure_return_raw": failure_return_raw,
        "transition_picker": args.transition_picker,
        "offline_steps": int(config["offline_steps"] if args.offline_steps is None else args.offline_steps),
        "online_steps": args.online_steps,
        "offline_fraction": offline_fraction,
        "write_at_termination": args.write_at_termination,
        "update_interval": args.update_interval,
        "n_updates": args.n_updates,
        "update_start_step": default_start if args.update_start_step is None else args.update_start_step,
        "eval_every": args.eval_every,
        "record_every": args.record_every,
    }


def check_config(config: dict[str, Any]) -> None:
    """Refuse what d3rlpy's CalQL cannot do the same way."""
    for key, needed in (("cql_lagrange", True), ("cql_importance_sample", True), ("backup_entropy", False)):
        if bool(config.get(key)) != needed:
            raise ValueError(f"d3rlpy's CalQL always has {key}={needed}; the pre-training run has {key}={config.get(key)}.")
    if float(config.get("cql_temp", 1.0)) != 1.0:
        raise ValueError(f"d3rlpy's CalQL has no log-sum-exp temperature; the run has cql_temp={config['cql_temp']}.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pretrained", help="an sb3_road pre-training run folder: its config.yml gives the settings")
    parser.add_argument("--online-steps", type=int, default=3000)
    parser.add_argument("--offline-steps", type=int, default=None, help="default: the run's offline_steps")
    parser.add_argument("--mixing", default="fixed:0.5", help="fixed:M, the offline share of each batch")
    parser.add_argument("--offline-fraction", type=float, default=None, help="overrides --mixing")
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument(
        "--write-at-termination",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="online rows enter d3rlpy's buffer when their episode ends (d3rlpy's Cal-QL reproduction; default), "
        "or at every step with --no-write-at-termination (d3rlpy's default buffer)",
    )
    parser.add_argument("--update-interval", type=int, default=1)
    parser.add_argument("--n-updates", type=int, default=1)
    parser.add_argument(
        "--update-start-step",
        type=int,
        default=None,
        help="default: the environment's episode limit with --write-at-termination, else 1",
    )
    parser.add_argument(
        "--transition-picker",
        choices=("episode", "sparse"),
        default="episode",
        help="returns-to-go of failures: sb3_road's whole-episode rule (default) or d3rlpy's suffix rule",
    )
    parser.add_argument(
        "--record-every",
        type=int,
        default=0,
        help="also record the terms every N steps inside episodes ('periodic_calls'; 0: only at episode ends)",
    )
    parser.add_argument("--out", required=True, help="the JSON file to write")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker()
        return 0

    import subprocess

    import torch as th
    import yaml

    sys.path.insert(0, str(HERE))
    from d3rlpy_venv import ensure_d3rlpy_venv

    from sb3_road.config import build_model
    from sb3_road.training import Evaluator

    th.set_num_threads(1)
    if not os.path.isfile(os.path.join(args.pretrained, "config.yml")):
        raise ValueError(f"'{args.pretrained}' has no config.yml: give an sb3-road run folder (sb3-road train ... --out DIR).")
    with open(os.path.join(args.pretrained, "config.yml")) as file:
        config = yaml.safe_load(file)
    overrides = {"mixing": args.mixing, "online_steps": args.online_steps}
    if args.seed is not None:
        overrides["seed"] = args.seed
    # sb3_road's model is built only for its resolved config, dataset, environment factory and returns-to-go
    model, _, info = build_model(config, overrides)
    config = info.config
    check_config(config)
    env = info.make_env()
    settings = worker_settings(config, args, env, info.dataset)
    python = ensure_d3rlpy_venv()
    process = subprocess.Popen(
        [str(python), str(Path(__file__).resolve()), "--worker", "--out", "-", args.pretrained],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    channel = Channel(process.stdout, process.stdin)
    channel.send(settings)
    ready = channel.receive()
    checks = check_same_data(ready, info.dataset, model.replay_buffer)
    print(f"d3rlpy {ready['d3rlpy']}, torch {ready['torch']}; data checks: {checks}", flush=True)
    # d3rlpy's own failure rule (--transition-picker sparse) gives other returns-to-go on purpose
    same_returns = checks["returns_to_go_max_abs_diff"] <= 1e-3 or settings["transition_picker"] != "episode"
    if not checks["same_arrays"] or not same_returns:
        process.kill()
        raise RuntimeError(f"The d3rlpy worker does not see the dataset sb3_road sees: {checks}")

    evaluator = Evaluator(info, args.eval_episodes, config["seed"])
    policy = RemotePolicy(channel)
    seed = settings["seed"]
    start = time.time()
    while True:
        request = channel.receive()
        op = request["op"]
        if op == "reset":
            obs, _ = env.reset(seed=seed)
            seed = None  # the first reset seeds the environment, as SB3 seeds its training env
            channel.send({"obs": np.asarray(obs, dtype=np.float64).tolist()})
        elif op == "step":
            obs, reward, terminated, truncated, step_info = env.step(np.asarray(request["action"], dtype=np.float32))
            reply = {"obs": np.asarray(obs, dtype=np.float64).tolist(), "reward": float(reward)}
            reply.update(terminated=bool(terminated), truncated=bool(truncated), success=bool(step_info.get("is_success")))
            channel.send(reply)
        elif op == "evaluate":
            channel.send({"score": evaluator(policy, step=request["step"])[0]})
        elif op == "done":
            break
        else:
            raise RuntimeError(f"unknown request from the d3rlpy worker: {request}")
    process.wait(timeout=60)
    evaluator.close()
    env.close()
    result = {
        "command": " ".join(sys.argv),
        "config": config,
        "d3rlpy": {"version": ready["d3rlpy"], "torch": ready["torch"], "settings": settings, "not_matched": NOT_MATCHED},
        "data_checks": checks,
        "wall_time_s": round(time.time() - start, 1),
        "pretrain_s": request["pretrain_s"],
        "gradient_steps": request["gradient_steps"],
        "evaluations": request["evaluations"],
        "episodes": request["episodes"],
        "train_calls": request["train_calls"],
        "periodic_calls": request["periodic_calls"],
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as file:
        json.dump(result, file, indent=1, default=float)
    scores = " ".join(f"{step}:{score:.2f}" for step, score in result["evaluations"])
    successes = np.mean([success for _, _, success in result["episodes"]]) if result["episodes"] else float("nan")
    print(f"evaluations {scores}; behaviour episodes {len(result['episodes'])}, success {successes:.2f} -> {args.out}")
    return 0


def check_same_data(ready: dict[str, Any], dataset, buffer) -> dict[str, Any]:
    """Compare the worker's arrays and returns-to-go with sb3_road's dataset and MixedReplayBuffer."""
    ours = {
        "observations": array_digest(dataset.observations, np.float32),
        "actions": array_digest(dataset.actions, np.float32),
        "rewards": array_digest(dataset.rewards, np.float32),
        "terminals": array_digest(dataset.terminals, np.bool_),
        "timeouts": array_digest(dataset.timeouts, np.bool_),
    }
    mc_returns = buffer._offline["mc_returns"].reshape(-1)
    rows = []
    for episode, start in enumerate(dataset.episode_starts[:CHECKED_EPISODES]):
        rows.extend(range(start, start + ready["episode_transitions"][episode]))
    difference = np.abs(mc_returns[rows] - np.asarray(ready["returns_to_go"], dtype=np.float32))
    return {
        "same_arrays": ours == ready["digests"],
        "differing_arrays": sorted(key for key in ours if ours[key] != ready["digests"][key]),
        "transitions": {"sb3_road": len(dataset), "d3rlpy": ready["transitions"]},
        "episodes": {"sb3_road": int(dataset.num_episodes), "d3rlpy": ready["episodes"]},
        "returns_to_go_checked": len(rows),
        "returns_to_go_max_abs_diff": float(difference.max()),
    }


if __name__ == "__main__":
    raise SystemExit(main())
