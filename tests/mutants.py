"""
Mutation check of the test suite: each mutant below breaks the library on purpose, and the tests named with it must
then fail. Run from the repository root::

    OMP_NUM_THREADS=1 python tests/mutants.py            # every mutant, against the tests named with it
    OMP_NUM_THREADS=1 python tests/mutants.py --suite    # every mutant, against the whole default suite (slow)
    OMP_NUM_THREADS=1 python tests/mutants.py entropy    # the mutants whose name contains "entropy"
    OMP_NUM_THREADS=1 python tests/mutants.py --tests=tests/test_learning.py   # every mutant, against other tests

Each mutant is applied to a copy of ``sb3_road/`` and ``tests/`` in a temporary folder (the working tree is never
changed), and pytest runs there; the line printed for a killed mutant lists the tests that failed. The script exits
1 if any mutant survives (its tests pass) or no longer applies (its source line changed: update the mutant).
"""

import os
import shutil
import subprocess
import sys
import tempfile
from typing import NamedTuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Mutant(NamedTuple):
    name: str
    path: str
    original: str
    mutated: str
    tests: tuple[str, ...]


CQL = "sb3_road/cql/cql.py"
MUTANTS = [
    # the five of issue 15
    Mutant(
        "done-sign",
        CQL,
        "(1 - replay_data.dones.squeeze(1))",
        "(1 + replay_data.dones.squeeze(1))",
        ("tests/test_cql_update.py",),
    ),
    Mutant("no-discount", CQL, "* discounts * target_q.view(-1)", "* target_q.view(-1)", ("tests/test_cql_update.py",)),
    Mutant(
        "max-over-target-critics",
        CQL,
        "target_q = self.critic_target.q_values(next_obs, next_actions).min(dim=0).values\n                if",
        "target_q = self.critic_target.q_values(next_obs, next_actions).max(dim=0).values\n                if",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "no-abandon-episodes",
        CQL,
        "self.replay_buffer.abandon_episodes()",
        "pass",
        ("tests/test_cql.py",),
    ),
    Mutant(
        "no-entropy-in-actor-loss",
        CQL,
        "actor_loss = (ent_coef * log_prob - q_pi).mean()",
        "actor_loss = (-q_pi).mean()",
        ("tests/test_cql_update.py",),
    ),
    # more of the update
    Mutant(
        "actor-loss-sign",
        CQL,
        "actor_loss = (ent_coef * log_prob - q_pi).mean()",
        "actor_loss = (ent_coef * log_prob + q_pi).mean()",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "max-over-target-critics-in-max-backup",
        CQL,
        "target_q = self.critic_target.q_values(next_obs, next_actions).min(dim=0).values\n                    target_q, best",
        "target_q = self.critic_target.q_values(next_obs, next_actions).max(dim=0).values\n                    target_q, best",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "td-target-without-rewards",
        CQL,
        "td_target = replay_data.rewards.squeeze(1) + ",
        "td_target = 0.0 * replay_data.rewards.squeeze(1) + ",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "backup-entropy-sign",
        CQL,
        "target_q = target_q - ent_coef * next_log_prob",
        "target_q = target_q + ent_coef * next_log_prob",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "no-cql-weight",
        CQL,
        "cql_loss = (self.cql_min_q_weight * difference).sum()",
        "cql_loss = difference.sum()",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "cql-loss-not-stepped",
        CQL,
        "critic_loss = td_loss + cql_loss",
        "critic_loss = td_loss + cql_loss.detach()",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "entropy-coefficient-loss-sign",
        CQL,
        "ent_coef_loss = -(self.log_ent_coef",
        "ent_coef_loss = (self.log_ent_coef",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "lagrange-gap-ignored",
        CQL,
        "gap = difference - self.cql_target_action_gap",
        "gap = difference",
        ("tests/test_cql_update.py",),
    ),
    Mutant(
        "calql-bounds-the-random-actions",
        "sb3_road/cql/cql.py",
        "q_random = q_values[:, :, 1 : 1 + n]\n",
        "q_random = self._bound_policy_q_values(q_values[:, :, 1 : 1 + n], mc_returns)[0]\n",
        ("tests/test_cql.py",),
    ),
    Mutant(
        "no-alpha-prime-step",
        CQL,
        "self.alpha_prime_optimizer.step()",
        "pass",
        ("tests/test_save_load.py",),
    ),
    # the bf16 path
    Mutant(
        "bf16-never-runs",
        "sb3_road/cql/policies.py",
        "th.bfloat16 if self.use_bf16 else th.float32,",
        "th.float32,",
        ("tests/test_speed_paths.py",),
    ),
    # seeding
    Mutant(
        "unseeded-offline-draw",
        "sb3_road/common/buffers.py",
        "offline_inds = np.random.randint(0, self.offline_size, size=n_offline) if",
        "offline_inds = np.random.default_rng().integers(0, self.offline_size, size=n_offline) if",
        ("tests/test_cql.py",),
    ),
    Mutant(
        "spec-callback-ignores-the-model-seed",
        "sb3_road/zoo.py",
        'if not self._seed_given and getattr(self.model, "seed", None) is not None:',
        "if False:",
        ("tests/test_callbacks.py",),
    ),
    # the console script
    Mutant(
        "ctrl-c-exits-1",
        "sb3_road/cli.py",
        "        return 130\n",
        "        return 1\n",
        ("tests/test_cli.py::test_console_script_ctrl_c_exits_130_and_can_be_resumed",),
    ),
    # the mixing figure
    Mutant(
        "mixing-figure-one-interval-late",
        "sb3_road/plots.py",
        'ratios[np.searchsorted(steps, grid, side="left")]',
        'ratios[np.maximum(np.searchsorted(steps, grid, side="right") - 1, 0)]',
        ("tests/test_plots.py",),
    ),
    # the online returns
    Mutant(
        "online-returns-never-written",
        "sb3_road/common/buffers.py",
        "self.mc_returns[indices, env_idx] = discounted_returns_to_go(",
        "_ = discounted_returns_to_go(",
        ("tests/test_cql_update.py::test_calql_bounds_online_rows_by_their_returns_in_a_real_learn",),
    ),
    Mutant(
        "online-returns-ignore-the-ring",
        "sb3_road/common/buffers.py",
        "indices = (last_pos - length + 1 + np.arange(length)) % self.buffer_size",
        "indices = np.clip(last_pos - length + 1 + np.arange(length), 0, None)",
        ("tests/test_buffers.py",),
    ),
]


def run(mutant: Mutant, targets: list[str]) -> tuple[str, str]:
    """:return: "killed", "SURVIVED" or "does not apply", and the first test that failed (pytest's line)."""
    with tempfile.TemporaryDirectory(prefix=f"mutant-{mutant.name}-") as folder:
        for part in ("sb3_road", "tests"):
            shutil.copytree(os.path.join(ROOT, part), os.path.join(folder, part), ignore=shutil.ignore_patterns("__pycache__"))
        for name in ("pyproject.toml", "setup.cfg"):
            shutil.copy(os.path.join(ROOT, name), folder)
        path = os.path.join(folder, mutant.path)
        with open(path) as handle:
            source = handle.read()
        if source.count(mutant.original) != 1:
            return "does not apply", ""
        with open(path, "w") as handle:
            handle.write(source.replace(mutant.original, mutant.mutated))
        command = [sys.executable, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", *targets]
        env = {**os.environ, "PYTHONPATH": folder, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
        result = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True)
        if result.returncode == 0:
            return "SURVIVED", ""
        failures = [line.split()[1] for line in result.stdout.splitlines() if line.startswith(("FAILED", "ERROR"))]
        if not failures:
            return "killed", result.stdout[-300:]
        names = [failure.split("::", 1)[-1] for failure in failures]
        return "killed", f"{len(failures)} failed: {', '.join(names[:4])}{', ...' if len(names) > 4 else ''}"


def main(argv: list[str]) -> int:
    whole_suite = "--suite" in argv
    chosen = [arg.split("=", 1)[1].split(",") for arg in argv if arg.startswith("--tests=")]
    names = [arg for arg in argv if not arg.startswith("--")]
    failed = False
    for mutant in MUTANTS:
        if names and not any(name in mutant.name for name in names):
            continue
        targets = ["tests/"] if whole_suite else chosen[0] if chosen else list(mutant.tests)
        outcome, failure = run(mutant, targets)
        failed |= outcome != "killed"
        print(f"{mutant.name:40s} {outcome:15s} {failure}", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
