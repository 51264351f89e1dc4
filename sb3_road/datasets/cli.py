"""``sb3-road collect``: make a dataset and write it into the local Minari store."""

import argparse
import os
import re
import sys

DEFAULT_DATA_DIR = os.path.join("..", "shared", "data", "hand_dapg")


def default_data_dir() -> str | None:
    """
    ``../shared/data/hand_dapg`` beside the checkout: looked up relative to the current directory, then to the
    repository root (the folder above the ``sb3_road`` package). None if neither exists.
    """
    repo_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    for base in (os.getcwd(), repo_root):
        candidate = os.path.normpath(os.path.join(base, DEFAULT_DATA_DIR))
        if os.path.isdir(candidate):
            return candidate
    return None


def add_collect_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Arguments of ``sb3-road collect``.

    :param parser: the (sub)parser to fill
    """
    parser.add_argument("task", nargs="?", help="dataset to make (see --list)")
    parser.add_argument("--list", action="store_true", help="print the task names, one a line, and exit")
    parser.add_argument("--steps", type=int, default=None, help="number of transitions (default: the task's size)")
    parser.add_argument("--seed", type=int, default=0, help="seed (the dataset is deterministic for a seed)")
    parser.add_argument(
        "--data-dir",
        default=None,
        help=f"hand_dapg folder for the Adroit tasks (default: {DEFAULT_DATA_DIR} beside the checkout)",
    )
    parser.add_argument("--dataset-id", default=None, help="Minari dataset id (default: sb3_road/<task>-v0)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset with the same id")
    parser.add_argument("--no-progress", action="store_true", help="do not show the progress bar")


#: A Minari id as ``collect`` writes one: path components that start with a letter, digit or '_' (so no ``..``, no
#: absolute path, no space), and a version.
DATASET_ID = re.compile(r"(?:[A-Za-z0-9_][A-Za-z0-9_.-]*/)*[A-Za-z0-9_][A-Za-z0-9_.-]*-v[0-9]+")


def collect(
    task: str,
    steps: int | None = None,
    seed: int = 0,
    data_dir: str | None = None,
    dataset_id: str | None = None,
    overwrite: bool = False,
    progress_bar: bool = True,
):
    """
    Make a dataset and write it into the local Minari store (``MINARI_DATASETS_PATH``).

    :param task: a name of :data:`sb3_road.datasets.tasks.COLLECT_TASKS`
    :param steps: number of transitions (None: the task's default size)
    :param seed: seed
    :param data_dir: hand_dapg folder (None: the default beside the checkout)
    :param dataset_id: Minari id (None: ``sb3_road/<task>-v0``)
    :param overwrite: replace an existing dataset
    :param progress_bar: show a tqdm progress bar
    :return: the written ``minari.MinariDataset``
    """
    from sb3_road.datasets.tasks import COLLECT_TASKS
    from sb3_road.datasets.writer import dataset_exists, write_minari_dataset

    if task not in COLLECT_TASKS:
        raise ValueError(f"Unknown task {task!r}; known tasks: {', '.join(COLLECT_TASKS)}")
    spec = COLLECT_TASKS[task]
    steps = spec.default_steps if steps is None else steps
    if steps < 1:
        raise ValueError(f"--steps must be at least 1, got {steps}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"--seed must be a non-negative integer, got {seed!r}")
    dataset_id = dataset_id or spec.default_dataset_id
    if not isinstance(dataset_id, str) or not DATASET_ID.fullmatch(dataset_id):  # before anything is written
        raise ValueError(
            f"--dataset-id {dataset_id!r} is not a Minari id: write it as NAMESPACE/NAME-vN (e.g. sb3_road/my-door-v0), "
            "with letters, digits, '_', '-' and '.' only, and a version"
        )
    if dataset_exists(dataset_id) and not overwrite:
        raise ValueError(f"Dataset {dataset_id} already exists in the local Minari store; pass --overwrite to replace it")
    if spec.needs_data:
        data_dir = data_dir or default_data_dir()
        if data_dir is None:
            raise ValueError(f"Task {task} needs the hand_dapg data: none at {DEFAULT_DATA_DIR}; pass --data-dir")
        if not os.path.isdir(data_dir):
            raise ValueError(f"Data folder {data_dir} does not exist; pass --data-dir pointing at the hand_dapg folder")

    from tqdm.auto import tqdm

    with tqdm(total=steps, desc=task, unit="step", disable=not progress_bar) as bar:
        built = spec.build(steps, seed, data_dir, bar.update)
    return write_minari_dataset(
        dataset_id,
        built.episodes,
        built.observation_space,
        built.action_space,
        ref_min_score=built.ref_min_score,
        ref_max_score=built.ref_max_score,
        description=built.description,
        env_spec=built.env_spec,
        eval_env=built.eval_env,
        algorithm_name=built.algorithm_name,
        overwrite=overwrite,
    )


def run_collect(args: argparse.Namespace) -> int:
    """
    Handler of ``sb3-road collect``.

    :param args: parsed arguments of :func:`add_collect_arguments`
    :return: exit code (0, or 2 on bad input)
    """
    from sb3_road.datasets.tasks import COLLECT_TASKS

    if args.list:
        for name in COLLECT_TASKS:
            print(name)
        return 0
    if args.task is None:
        print(f"sb3-road collect: error: give a task (one of: {', '.join(COLLECT_TASKS)}) or --list", file=sys.stderr)
        return 2
    try:
        dataset = collect(
            args.task,
            steps=args.steps,
            seed=args.seed,
            data_dir=args.data_dir,
            dataset_id=args.dataset_id,
            overwrite=args.overwrite,
            progress_bar=not args.no_progress,
        )
    except ValueError as error:
        print(f"sb3-road collect: error: {error}", file=sys.stderr)
        return 2
    print(
        f"Wrote {dataset.spec.dataset_id}: {dataset.total_episodes} episodes, {dataset.total_steps} steps\n"
        f"{dataset.storage.metadata.get('description', '')}"
    )
    return 0
