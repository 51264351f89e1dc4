"""
What happens in the first steps of online fine-tuning, term by term (issue 10's fine-tuning dip).

Fine-tunes a saved pre-training run (``sb3-road train ... --online-steps 0``) and records, at every ``train()`` call
(with the default loop: after every episode):

- what the online buffer holds (rows, finished episodes) and how much of the batch it supplies;
- the share of the online rows of a batch whose return-to-go is known (finite ``mc_returns``: their episode ended,
  so Cal-QL's bound applies to them) and the mean of those returns;
- the entropy coefficient, the Lagrange multiplier of the CQL term, the policy's mean standard deviation (before the
  tanh) on the batch's states;
- the Q-values of the batch's offline rows and online rows;
- the online gradient steps taken so far;
- the return and success of each behaviour episode (the stochastic policy that collects the data);

and the deterministic evaluation score every ``--eval-every`` steps. The result is a JSON file of per-call rows.
The recorder draws one extra batch per call, so the run does not repeat an uninstrumented one draw for draw.

    python benchmarks/finetune_terms.py runs/study/pretrain/door-cloned/calql/s0 --online-steps 3000 \
        --mixing fixed:0.5 --out benchmarks/results/finetune-terms-door.json

``-p key=value`` overrides the fine-tuning run's settings (those that must match pre-training cannot change; see
``sb3_road.training.load_pretrained``).
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback

from sb3_road.config import build_model, parse_overrides
from sb3_road.training import Evaluator, load_pretrained


class TermRecorder(BaseCallback):
    """Record the terms of each train() call, and evaluate every ``eval_every`` steps."""

    def __init__(self, evaluator: Evaluator, eval_every: int) -> None:
        super().__init__()
        self.evaluator = evaluator
        self.eval_every = eval_every
        self.rows: list[dict] = []
        self.episodes: list[tuple[int, float, bool]] = []
        self.evaluations: list[tuple[int, float]] = []
        self._return = 0.0

    def _on_training_start(self) -> None:
        self._updates_at_start = int(self.model._n_updates)
        self.evaluations.append((0, self.evaluator(self.model)[0]))

    def _on_step(self) -> bool:
        reward = float(self.locals["rewards"][0])
        self._return += reward
        if self.locals["dones"][0]:
            info = self.locals["infos"][0]
            self.episodes.append((int(self.num_timesteps), self._return, bool(info.get("is_success", False))))
            self._return = 0.0
        if self.num_timesteps % self.eval_every == 0:
            self.evaluations.append((int(self.num_timesteps), self.evaluator(self.model)[0]))
        return True

    def _on_rollout_end(self) -> None:
        model = self.model
        buffer = model.replay_buffer
        with th.no_grad():
            batch = buffer.sample(model.batch_size)
            n_offline = round(buffer.offline_fraction * model.batch_size) if buffer.size() > 0 else model.batch_size
            q = model.critic.q_values(batch.observations, batch.actions.unsqueeze(1)).min(dim=0).values.view(-1)
            _, log_std, _ = model.actor.get_action_dist_params(batch.observations)
            returns = batch.mc_returns.view(-1)[n_offline:]
        finite = th.isfinite(returns)
        alpha_prime = model.log_alpha_prime.detach() if model.log_alpha_prime is not None else None
        row = {
            "step": int(model.num_timesteps),
            "online_rows": int(buffer.size()),
            "finished_episodes": len(self.episodes),
            "offline_fraction": float(buffer.offline_fraction),
            "online_rows_in_batch": int(model.batch_size - n_offline),
            "online_rows_with_return": float(finite.float().mean()) if len(returns) else None,
            "online_mean_return": float(returns[finite].mean()) if bool(finite.any()) else None,
            "ent_coef": float(th.exp(model.log_ent_coef.detach())) if model.log_ent_coef is not None else None,
            "alpha_prime": float(th.clamp(alpha_prime.exp(), 0.0, 1e6)) if alpha_prime is not None else None,
            "policy_std": float(log_std.exp().mean()),
            "q_offline_rows": float(q[:n_offline].mean()) if n_offline else None,
            "q_online_rows": float(q[n_offline:].mean()) if n_offline < model.batch_size else None,
            # online gradient steps taken before this call (the call's own come after it)
            "gradient_steps": int(model._n_updates) - self._updates_at_start,
            "last_episode_return": self.episodes[-1][1] if self.episodes else None,
            "last_episode_success": self.episodes[-1][2] if self.episodes else None,
        }
        self.rows.append(row)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("pretrained", help="a pre-training run folder (sb3-road train ... --online-steps 0)")
    parser.add_argument("--online-steps", type=int, default=3000)
    parser.add_argument("--mixing", default="fixed:0.5")
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("-p", "--param", action="append", default=[], metavar="key=value")
    parser.add_argument("--out", required=True, help="the JSON file to write")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    with open(os.path.join(args.pretrained, "config.yml")) as file:
        config = yaml.safe_load(file)
    overrides = {"mixing": args.mixing, "online_steps": args.online_steps, **parse_overrides(args.param)}
    if args.seed is not None:
        overrides["seed"] = args.seed
    model, callbacks, info = build_model(config, overrides)
    load_pretrained(model, args.pretrained, info.config)
    evaluator = Evaluator(info, args.eval_episodes, info.config["seed"])
    recorder = TermRecorder(evaluator, args.eval_every)
    start = time.time()
    model.learn(args.online_steps, callback=[*callbacks, recorder])
    evaluator.close()
    result = {
        "command": " ".join(sys.argv),
        "config": info.config,
        "wall_time_s": round(time.time() - start, 1),
        "evaluations": recorder.evaluations,
        "episodes": recorder.episodes,
        "train_calls": recorder.rows,
    }
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as file:
        json.dump(result, file, indent=1, default=float)
    scores = " ".join(f"{step}:{score:.2f}" for step, score in recorder.evaluations)
    successes = np.mean([success for _, _, success in recorder.episodes]) if recorder.episodes else float("nan")
    print(f"evaluations {scores}; behaviour episodes {len(recorder.episodes)}, success {successes:.2f} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
