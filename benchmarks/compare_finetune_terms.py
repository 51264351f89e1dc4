"""
Side-by-side markdown tables of two or more fine-tuning term recordings (issue 10's fine-tuning dip): the JSON files
of ``finetune_terms.py`` (sb3_road) and ``d3rlpy_finetune_terms.py`` (d3rlpy).

    python benchmarks/compare_finetune_terms.py benchmarks/results/finetune-terms-pointmaze-medium-ours.json \
        benchmarks/results/finetune-terms-pointmaze-medium-d3rlpy.json --labels sb3_road d3rlpy

Prints the evaluation scores over online steps (with the score after pre-training, the lowest online score and
the final one), then one row per early behaviour episode and run: when it ended, what the online buffer held, how
many online rows a batch takes and how many of those have their episode's full return-to-go (and its mean), the
entropy coefficient (d3rlpy's temperature), the Lagrange multiplier, the policy's std and Q on the batch's offline
and online rows, the online gradient steps taken so far, and the episode's return and success.
"""

import argparse
import json
import os
from typing import Any

#: (column title, key of a train_calls row, format)
TERM_COLUMNS = (
    ("ended at step", "step", "{:d}"),
    ("online rows", "online_rows", "{:d}"),
    ("grad. steps so far", "gradient_steps", "{:d}"),
    ("online rows in batch", "online_rows_in_batch", "{:d}"),
    ("share with full return", "online_rows_with_return", "{:.2f}"),
    ("mean return of those", "online_mean_return", "{:.1f}"),
    ("ent. coef", "ent_coef", "{:.3f}"),
    ("alpha'", "alpha_prime", "{:.1f}"),
    ("policy std", "policy_std", "{:.3f}"),
    ("Q offline rows", "q_offline_rows", "{:.1f}"),
    ("Q online rows", "q_online_rows", "{:.1f}"),
    ("episode return", "last_episode_return", "{:.0f}"),
)


def load(path: str) -> dict[str, Any]:
    """
    :param path: a JSON file of ``finetune_terms.py`` or ``d3rlpy_finetune_terms.py``
    :return: its content
    """
    if not os.path.isfile(path):
        raise ValueError(
            f"No such file: '{path}'. Give the JSON files that finetune_terms.py / d3rlpy_finetune_terms.py wrote."
        )
    with open(path) as file:
        result = json.load(file)
    missing = [key for key in ("evaluations", "train_calls") if key not in result]
    if missing:
        raise ValueError(f"'{path}' is not a fine-tuning term recording: it lacks {missing}.")
    return result


def cell(value: Any, spec: str) -> str:
    if value is None:
        return "-"
    if spec == "{:d}":
        return spec.format(int(value))
    return spec.format(float(value))


def scores_table(results: dict[str, dict[str, Any]]) -> str:
    """Evaluation scores over online steps, one row per run."""
    steps = sorted({int(step) for result in results.values() for step, _ in result["evaluations"]})
    header = "| online steps | " + " | ".join(str(step) for step in steps) + " | after pre-training | lowest online | final |"
    lines = [header, "|" + " --- |" * (len(steps) + 4)]
    for label, result in results.items():
        by_step = {int(step): float(score) for step, score in result["evaluations"]}
        online = [score for step, score in by_step.items() if step > 0]
        summary = [by_step.get(0), min(online) if online else None, by_step[max(by_step)]]
        row = [cell(by_step.get(step), "{:.2f}") for step in steps] + [cell(value, "{:.2f}") for value in summary]
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def terms_table(results: dict[str, dict[str, Any]], episodes: int) -> str:
    """One row per early behaviour episode and run, at the point where that episode ended."""
    lines = [
        "| episode | run | " + " | ".join(title for title, _, _ in TERM_COLUMNS) + " |",
        "|" + " --- |" * (len(TERM_COLUMNS) + 2),
    ]
    for index in range(episodes):
        for label, result in results.items():
            rows = result["train_calls"]
            if index >= len(rows):
                continue
            row = rows[index]
            values = [cell(row.get(key), spec) for _, key, spec in TERM_COLUMNS]
            if row.get("last_episode_success") is not None:
                values[-1] += " (success)" if row["last_episode_success"] else " (failure)"
            lines.append(f"| {index + 1} | {label} | " + " | ".join(values) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("files", nargs="+", help="JSON files of finetune_terms.py / d3rlpy_finetune_terms.py")
    parser.add_argument("--labels", nargs="+", default=None, help="one name per file (default: the file names)")
    parser.add_argument("--episodes", type=int, default=6, help="early behaviour episodes to show")
    args = parser.parse_args(argv)
    labels = args.labels or [os.path.splitext(os.path.basename(path))[0] for path in args.files]
    if len(labels) != len(args.files):
        parser.error(f"--labels gives {len(labels)} names for {len(args.files)} files: give one name per file.")
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}.")
    results = {label: load(path) for label, path in zip(labels, args.files)}
    print("Normalized score (deterministic policy, 20 episodes unless the runs say otherwise):\n")
    print(scores_table(results))
    print("\nTerms at the end of each early behaviour episode (one extra batch drawn by the recorder):\n")
    print(terms_table(results, args.episodes))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
