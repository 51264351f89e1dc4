import csv
import os

import numpy as np
import pytest
import yaml

from sb3_road import plots
from tests.conftest import import_or_fail_in_ci

import_or_fail_in_ci("matplotlib")  # the `plots` extra


def write_run(root, name, env="Task-v0", algo="calql", mixing="road", seed=0, evals=(), history=(), label=None):
    """A fake run folder in the layout of `sb3-road train`."""
    path = os.path.join(root, name)
    os.makedirs(path)
    with open(os.path.join(path, "config.yml"), "w") as file:
        yaml.safe_dump(dict(env=env, algo=algo, mixing=mixing, seed=seed, label=label), file)
    with open(os.path.join(path, "progress.csv"), "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["time/total_timesteps", "eval/normalized_score", "train/critic_loss"])
        for step, score in evals:
            writer.writerow([step, "", 1.0])  # a training row without evaluation
            writer.writerow([step, score, ""])
    if history:
        with open(os.path.join(path, "mixing_history.csv"), "w", newline="") as file:
            writer = csv.writer(file)
            writer.writerow(["step", "m", "reward"])
            writer.writerows(history)
    return path


def read_csv(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_curves(tmp_path):
    write_run(tmp_path, "a0", seed=0, evals=[(0, 0.0), (100, 0.4), (200, 0.6)])
    write_run(tmp_path, "a1", seed=1, evals=[(0, 0.2), (100, 0.6), (200, 1.0)])
    write_run(tmp_path, "b0", mixing="fixed:0.5", evals=[(0, 0.1), (200, 0.3)])
    write_run(tmp_path, "c0", env="Other-v0", evals=[(0, 0.5), (50, 0.7)])
    write_run(tmp_path, "d0", env="Other-v0", label="ROAD every 5 episodes", evals=[(0, 0.1), (50, 0.2)])
    out = str(tmp_path / "fig" / "curves.png")
    csv_path = plots.plot([str(tmp_path / "*")], out, kind="curves")
    assert os.path.getsize(out) > 1000 and csv_path == str(tmp_path / "fig" / "curves.csv")
    rows = read_csv(csv_path)
    road = [r for r in rows if r["task"] == "Task-v0" and r["method"] == "road"]
    assert [int(r["step"]) for r in road] == [0, 100, 200]
    assert [float(r["mean"]) for r in road] == pytest.approx([0.1, 0.5, 0.8])
    assert [float(r["std"]) for r in road] == pytest.approx([0.1, 0.1, 0.2])
    assert {r["n_seeds"] for r in road} == {"2"}
    fixed = [r for r in rows if r["method"] == "fixed:0.5"]
    assert [float(r["mean"]) for r in fixed] == pytest.approx([0.1, 0.3])
    assert {r["task"] for r in rows} == {"Task-v0", "Other-v0"}
    assert {r["method"] for r in rows if r["task"] == "Other-v0"} == {"road", "ROAD every 5 episodes"}


def test_curves_interpolate_on_common_steps(tmp_path):
    write_run(tmp_path, "a0", seed=0, evals=[(0, 0.0), (100, 1.0)])
    write_run(tmp_path, "a1", seed=1, evals=[(0, 0.0), (50, 0.0), (150, 1.0)])
    rows = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "c.png")))
    # the grid stops at the shortest seed (100); seed 1 at step 100 is interpolated to 0.5
    assert [int(r["step"]) for r in rows] == [0, 50, 100]
    assert [float(r["mean"]) for r in rows] == pytest.approx([0.0, 0.25, 0.75])


def test_mixing(tmp_path):
    write_run(tmp_path, "a0", seed=0, evals=[(0, 0.0)], history=[(10, 0.1, 0.0), (30, 0.5, 1.0)])
    write_run(tmp_path, "a1", seed=1, evals=[(0, 0.0)], history=[(10, 0.3, 0.0), (20, 0.1, 0.0)])
    write_run(tmp_path, "fixed", mixing="fixed:0.5", evals=[(0, 0.0)])  # no history: left out
    out = str(tmp_path / "m.png")
    rows = read_csv(plots.plot([str(tmp_path / "*")], out, kind="mixing"))
    assert os.path.getsize(out) > 1000
    # a0 played 0.1 on (0, 10] and 0.5 on (10, 30]; a1 0.3 on (0, 10] and 0.1 on (10, 20]: the grid ends at 20
    assert [int(r["step"]) for r in rows] == [0, 10, 20]
    assert [float(r["mean_m"]) for r in rows] == pytest.approx([0.2, 0.2, 0.3])
    assert [float(r["std_m"]) for r in rows] == pytest.approx([0.1, 0.1, 0.2])
    assert {r["method"] for r in rows} == {"road"}


def test_mixing_figure_draws_each_m_over_the_interval_it_was_in_play(tmp_path, monkeypatch):
    import matplotlib.pyplot as plt

    # the history of a real MixingCallback: (step at which the interval ended, m in play during it, its reward)
    write_run(tmp_path, "a0", evals=[(0, 0.0)], history=[(100, 0.1, 0.0), (250, 0.4, 1.0), (300, 0.2, 0.5)])
    figures = []
    close = plt.close

    def keep_and_close(figure=None):
        figures.append(figure)
        close(figure)

    monkeypatch.setattr(plt, "close", keep_and_close)
    plots.plot([str(tmp_path / "a0")], str(tmp_path / "m.png"), kind="mixing")
    (line,) = figures[0].axes[0].get_lines()
    x, y = line.get_xdata(), line.get_ydata()
    np.testing.assert_array_equal(x, [0, 100, 100, 250, 250, 300])
    np.testing.assert_allclose(y, [0.1, 0.1, 0.4, 0.4, 0.2, 0.2])
    # every m over its own interval: the horizontal segment from 0 to 100 is at 0.1, 100 to 250 at 0.4, ...
    segments = {(x[i], x[i + 1]): (y[i], y[i + 1]) for i in range(len(x) - 1) if x[i] < x[i + 1]}
    assert segments == {(0, 100): (0.1, 0.1), (100, 250): (0.4, 0.4), (250, 300): (0.2, 0.2)}


def test_sensitivity(tmp_path):
    for seed, score in enumerate([0.2, 0.4]):
        write_run(tmp_path, f"c05_{seed}", mixing="road:c=0.5", seed=seed, evals=[(0, 0.0), (100, score)])
    write_run(tmp_path, "c2", mixing="road:c=2", evals=[(0, 0.0), (100, 0.9)])
    write_run(tmp_path, "fixed", mixing="fixed:0.3", evals=[(100, 0.1)])  # no c: left out
    # the other reading of Eq. 3 is its own line, not averaged into road's points
    write_run(tmp_path, "ucb1_c05", mixing="road:bonus=ucb1:c=0.5", evals=[(0, 0.0), (100, 1.0)])
    write_run(tmp_path, "ucb1_c1", mixing="road:bonus=ucb1", evals=[(0, 0.0), (100, 0.7)])
    write_run(tmp_path, "pex_road", mixing="road", label="pex+road", evals=[(0, 0.0), (100, 0.1)])  # its own line too
    rows = read_csv(plots.plot([str(tmp_path / "*")], str(tmp_path / "s.png"), kind="sensitivity"))
    assert [(r["strategy"], float(r["c"])) for r in rows] == [
        ("pex+road", 1.0),
        ("road", 0.5),
        ("road", 2.0),
        ("road:bonus=ucb1", 0.5),
        ("road:bonus=ucb1", 1.0),
    ]
    assert [float(r["mean"]) for r in rows] == pytest.approx([0.1, 0.3, 0.9, 1.0, 0.7])
    assert [int(r["n_seeds"]) for r in rows] == [1, 2, 1, 1, 1]


@pytest.mark.parametrize(
    "spec,strategy",
    [("road", "road"), ("road:0.5", "road"), ("road:c=2", "road"), ("road:bonus=ucb1:c=0.1", "road:bonus=ucb1"),
     ("road:c=0.1:bonus=ucb1", "road:bonus=ucb1"), ("ucb:2:bonus=ucb1", "ucb:bonus=ucb1"),
     ("discounted-ucb:0.9:c=2", "discounted-ucb:0.9"),
     ("road:c=0.5 cql_min_q_weight=5", "road:cql_min_q_weight=5"),  # a sweep's label: the extra axis stays
     ("road:bonus=paper:c=2 cql_min_q_weight=1", "road:bonus=paper:cql_min_q_weight=1")],
)  # fmt: skip
def test_the_sensitivity_lines_are_the_specs_without_c(spec, strategy):
    assert plots.without_exploration_parameter(spec) == strategy


def test_aggregate(tmp_path):
    import_or_fail_in_ci("rliable")
    rng = np.random.default_rng(0)
    finals = {}
    for task in ("A-v0", "B-v0"):
        for seed in range(5):
            good, bad = 0.8 + 0.1 * rng.random(), 0.1 * rng.random()
            finals[(task, seed)] = (good, bad)
            write_run(tmp_path, f"{task}_road_{seed}", env=task, seed=seed, evals=[(0, 0.0), (10, good)])
            write_run(tmp_path, f"{task}_fixed_{seed}", env=task, mixing="fixed:0.5", seed=seed, evals=[(0, 0.0), (10, bad)])
    out = str(tmp_path / "agg.png")
    rows = read_csv(plots.plot([str(tmp_path)], out, kind="aggregate", reps=300))
    assert os.path.getsize(out) > 1000
    by_key = {(r["method"], r["metric"]): r for r in rows}
    road_mean = np.mean([v[0] for v in finals.values()])
    assert float(by_key[("road", "mean")]["estimate"]) == pytest.approx(road_mean)
    for row in rows:
        assert float(row["ci_low"]) <= float(row["estimate"]) <= float(row["ci_high"])
        assert row["n_seeds"] == "5" and row["n_tasks"] == "2"
    improvement = read_csv(str(tmp_path / "agg_improvement.csv"))
    probability = {(r["method_x"], r["method_y"]): float(r["probability"]) for r in improvement}
    # only P(bandit > other) when both kinds are there
    assert probability == {("road", "fixed:0.5"): pytest.approx(1.0)}


def test_the_aggregate_intervals_follow_the_seed(tmp_path):
    # rliable resamples with NumPy's global generator: the seed must decide the intervals, and the caller's global
    # state must come back untouched
    import_or_fail_in_ci("rliable")
    rng = np.random.default_rng(1)
    for task in ("A-v0", "B-v0"):
        for seed in range(5):
            for mixing in ("road", "fixed:0.5"):
                write_run(tmp_path, f"{task}_{mixing}_{seed}", env=task, mixing=mixing, seed=seed, evals=[(10, rng.random())])
    runs = plots.find_runs([str(tmp_path)])
    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    first = plots.aggregate_statistics(runs, reps=200, seed=0)
    assert np.random.random() == expected_next
    np.random.seed(456)  # another global state before the call changes nothing
    assert plots.aggregate_statistics(runs, reps=200, seed=0) == first
    other = plots.aggregate_statistics(runs, reps=200, seed=1)
    assert [row[2] for row in other[0]] == [row[2] for row in first[0]]  # the point estimates do not depend on it
    assert [row[3:5] for row in other[0]] != [row[3:5] for row in first[0]]


def test_aggregate_pairs_without_bandits(tmp_path):
    import_or_fail_in_ci("rliable")
    for seed in range(3):
        write_run(tmp_path, f"a{seed}", mixing="fixed:0.1", seed=seed, evals=[(10, 0.9)])
        write_run(tmp_path, f"b{seed}", mixing="fixed:0.5", seed=seed, evals=[(10, 0.1)])
    plots.plot([str(tmp_path)], str(tmp_path / "agg.png"), kind="aggregate", reps=100)
    improvement = read_csv(str(tmp_path / "agg_improvement.csv"))
    probability = {(r["method_x"], r["method_y"]): float(r["probability"]) for r in improvement}
    assert probability == {("fixed:0.1", "fixed:0.5"): pytest.approx(1.0), ("fixed:0.5", "fixed:0.1"): pytest.approx(0.0)}


def test_tasks_by_algo_pools_two_backbones(tmp_path):
    # one task run with two algorithms: by default the methods carry the algorithm ("calql/road"); with
    # tasks_by_algo the (task, algorithm) pairs are the tasks and "road" is one method over both
    finals = {("calql", 0): (0.9, 0.1), ("calql", 1): (0.7, 0.3), ("cql", 0): (0.2, 0.6), ("cql", 1): (0.0, 0.8)}
    for (algo, seed), (road, fixed) in finals.items():
        write_run(tmp_path, f"{algo}_r{seed}", algo=algo, seed=seed, evals=[(10, road)])
        write_run(tmp_path, f"{algo}_f{seed}", algo=algo, mixing="fixed:0.5", seed=seed, evals=[(10, fixed)])
    apart = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "apart.png"), kind="fixed-average"))
    assert {r["method"] for r in apart} == {"calql/fixed:0.5", "calql/road", "cql/fixed:0.5", "cql/road"}
    assert {r["n_tasks"] for r in apart} == {"1"}
    pooled = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "pooled.png"), kind="fixed-average", tasks_by_algo=True))
    by_method = {r["method"]: r for r in pooled}
    assert set(by_method) == {"fixed:0.5", "road"}
    # per seed, the mean over the two (task, algorithm) pairs
    assert float(by_method["road"]["mean"]) == pytest.approx(np.mean([(0.9 + 0.2) / 2, (0.7 + 0.0) / 2]))
    assert float(by_method["fixed:0.5"]["mean"]) == pytest.approx(np.mean([(0.1 + 0.6) / 2, (0.3 + 0.8) / 2]))
    assert {r["n_tasks"] for r in pooled} == {"2"}
    curves = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "c.png"), tasks_by_algo=True))
    assert {r["task"] for r in curves} == {"Task-v0 (calql)", "Task-v0 (cql)"}


def test_a_folder_search_stops_at_each_run_and_a_pretraining_is_its_own_method(tmp_path):
    # a run's checkpoints/ hold earlier copies of its config.yml and progress.csv: not runs of their own
    run = write_run(tmp_path / "finetune", "road_s0", seed=0, evals=[(0, 0.1), (100, 0.5), (200, 0.9)])
    copy = os.path.join(run, "checkpoints", "ckpt-100")
    os.makedirs(copy)
    for name in ("config.yml", "progress.csv"):
        with open(os.path.join(run, name)) as source, open(os.path.join(copy, name), "w") as target:
            target.write(source.read())
    # run_study.py / sb3-road sweep save a task's pre-training with a placeholder spec and no online phase
    pretraining = write_run(tmp_path / "pretrain", "s0", mixing="fixed:0.5", seed=0, evals=[(0, 0.1)])
    with open(os.path.join(pretraining, "config.yml")) as file:
        config = yaml.safe_load(file)
    with open(os.path.join(pretraining, "config.yml"), "w") as file:
        yaml.safe_dump({**config, "online_steps": 0}, file)
    # the copies Tune keeps of a trial's checkpoints (a manifest.json beside config.yml and progress.csv)
    tune_copy = tmp_path / "tune" / "exp" / "trial_0" / "checkpoint_000000" / "ckpt-100"
    tune_copy.mkdir(parents=True)
    for name in ("config.yml", "progress.csv"):
        (tune_copy / name).write_text(open(os.path.join(copy, name)).read())
    (tune_copy / "manifest.json").write_text("{}")
    runs = plots.find_runs([str(tmp_path)])
    found = [os.path.relpath(r.path, tmp_path) for r in runs]
    assert found == [os.path.join("finetune", "road_s0"), os.path.join("pretrain", "s0")]
    assert [r.method() for r in runs] == ["road", plots.PRETRAINING]


def test_the_steps_of_a_run_come_in_order_with_the_last_value_of_a_repeated_one(tmp_path):
    # rows out of step order (an evaluation at 300 before the 200 and 350 of a process that went on with another
    # --eval-every), and a step logged twice (300 again: its last value counts)
    write_run(tmp_path, "r", evals=[(100, 0.1), (300, 0.9), (200, 0.5), (350, 0.6), (300, 0.7), (500, 0.8)])
    steps, scores = plots.find_runs([str(tmp_path / "r")])[0].scores()
    assert steps.tolist() == [100, 200, 300, 350, 500] and scores.tolist() == pytest.approx([0.1, 0.5, 0.7, 0.6, 0.8])


def test_the_aggregate_pairs_scores_by_seed(tmp_path):
    # task A evaluated seeds 0, 2 and 10, task B seeds 2 and 10 (its seed 0 has no evaluation): a row per seed that
    # both tasks evaluated, in numeric order (2 before 10), each holding that seed's two scores
    finals = {("A-v0", 0): 0.1, ("A-v0", 2): 0.2, ("A-v0", 10): 0.3, ("B-v0", 0): None, ("B-v0", 2): 0.6, ("B-v0", 10): 0.7}
    for (task, seed), final in finals.items():
        write_run(tmp_path, f"{task}_{seed}", env=task, seed=seed, evals=[(10, final)] if final else [])
    with pytest.warns(
        UserWarning, match=r"'road' leaves out 1 seed\(s\) not evaluated on every task \(seed 0: none on B-v0\)"
    ):
        matrices, tasks = plots.score_matrices(plots.find_runs([str(tmp_path)]))
    assert tasks == ["A-v0", "B-v0"]
    assert matrices["road"].tolist() == [[0.2, 0.6], [0.3, 0.7]]
    with pytest.warns(UserWarning, match="leaves out"):
        (row,) = [r for r in plots.fixed_average_statistics(plots.find_runs([str(tmp_path)])) if r[0] == "road"]
    assert row[1] == pytest.approx(np.mean([0.4, 0.5])) and row[3] == 2  # seeds 2 and 10
    # a seed twice for one method and task (two folders' runs) is not two seeds
    write_run(tmp_path, "B-v0_2_again", env="B-v0", seed=2, evals=[(10, 0.9)])
    with pytest.raises(ValueError, match="Two runs of 'road' on 'B-v0' have seed 2"):
        plots.score_matrices(plots.find_runs([str(tmp_path)]))


def test_labelled_bandit_runs_count_as_bandits_in_the_aggregate(tmp_path):
    # PEX's rows carry labels; the probability of improvement is of the bandit (by its spec) over the others
    import_or_fail_in_ci("rliable")
    for seed in range(3):
        write_run(tmp_path, f"r{seed}", mixing="road:bonus=paper", label="pex+road", seed=seed, evals=[(10, 0.9)])
        write_run(tmp_path, f"f{seed}", mixing="fixed:0.5", label="pex+fixed:0.5", seed=seed, evals=[(10, 0.1)])
    _, improvement = plots.aggregate_statistics(plots.find_runs([str(tmp_path)]), reps=100)
    assert [(row[0], row[1]) for row in improvement] == [("pex+road", "pex+fixed:0.5")]
    assert improvement[0][2] == pytest.approx(1.0)


def test_runs_without_a_normalized_score_say_why(tmp_path):
    # a dataset without reference scores: the evaluations log their mean return, and a NaN normalized score
    run = write_run(tmp_path, "r", evals=[])
    with open(os.path.join(run, "progress.csv"), "w") as file:
        file.write("time/total_timesteps,eval/normalized_score,eval/mean_reward\n0,nan,-1200.5\n10,nan,-900.0\n")
    with pytest.raises(ValueError, match="their dataset has no reference scores"):
        plots.plot([run], str(tmp_path / "c.png"), kind="curves")


def test_pulls(tmp_path):
    # seed 0 pulls 0.1 three times out of four, seed 1 half and half; road's arms 0.2-0.4 are never pulled: they
    # are bars of height 0, and the uniform share is over road's five arms
    write_run(tmp_path, "r0", seed=0, history=[(10, 0.1, 0.0), (20, 0.1, 1.0), (30, 0.1, 0.0), (40, 0.5, 1.0)])
    write_run(tmp_path, "r1", seed=1, history=[(10, 0.1, 0.0), (20, 0.5, 1.0)])
    write_run(tmp_path, "f", mixing="fixed:0.3", evals=[(0, 0.1)])  # no history: left out
    rows = read_csv(plots.plot([str(tmp_path / "*")], str(tmp_path / "p.png"), kind="pulls"))
    assert os.path.getsize(tmp_path / "p.png") > 1000
    assert [(r["method"], float(r["m"])) for r in rows] == [("road", m) for m in (0.1, 0.2, 0.3, 0.4, 0.5)]
    assert [float(r["mean_share"]) for r in rows] == pytest.approx([0.625, 0, 0, 0, 0.375])
    assert [float(r["std_share"]) for r in rows] == pytest.approx([0.125, 0, 0, 0, 0.125])
    assert {r["n_seeds"] for r in rows} == {"2"}


def test_pulls_with_different_arm_sets(tmp_path):
    # each bar stands over its own arm: road's arms are 0.1-0.5, road:arms=0.1,0.3's two of them
    write_run(tmp_path, "a", seed=0, history=[(10, 0.1, 0.0), (20, 0.2, 1.0), (30, 0.2, 0.0), (40, 0.1, 1.0)])
    write_run(tmp_path, "b", mixing="road:arms=0.1,0.3", seed=0, history=[(10, 0.1, 0.0), (20, 0.3, 1.0), (30, 0.3, 0.0)])
    rows = plots.pull_statistics(plots.find_runs([str(tmp_path / "*")]))
    arms, bars = plots.pull_bar_layout(rows)
    assert arms == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    assert list(bars) == ["road", "road:arms=0.1,0.3"]
    (pos_a, width, shares_a, _), (pos_b, _, shares_b, _) = bars["road"], bars["road:arms=0.1,0.3"]
    assert width == pytest.approx(0.4)
    assert pos_a == pytest.approx([0 - 0.2, 1 - 0.2, 2 - 0.2, 3 - 0.2, 4 - 0.2])  # left of each slot's centre
    assert pos_b == pytest.approx([0 + 0.2, 2 + 0.2])  # arms 0.1 and 0.3: the third slot, not the second
    assert shares_a == pytest.approx([0.5, 0.5, 0, 0, 0])
    assert shares_b == pytest.approx([1 / 3, 2 / 3])
    plots.plot([str(tmp_path / "*")], str(tmp_path / "p.png"), kind="pulls")
    assert os.path.getsize(tmp_path / "p.png") > 1000


def test_fixed_average(tmp_path):
    # per seed, the mean over the two tasks; then mean and standard error over seeds
    finals = {("A-v0", 0): (0.2, 0.6), ("A-v0", 1): (0.4, 0.8), ("B-v0", 0): (0.0, 1.0), ("B-v0", 1): (0.2, 0.6)}
    for (task, seed), (fixed, road) in finals.items():
        write_run(tmp_path, f"{task}_f{seed}", env=task, mixing="fixed:0.2", seed=seed, evals=[(10, fixed)])
        write_run(tmp_path, f"{task}_r{seed}", env=task, seed=seed, evals=[(10, road)])
    rows = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "a.png"), kind="fixed-average"))
    assert [r["method"] for r in rows] == ["fixed:0.2", "road"]  # fixed ratios first
    per_seed = {"fixed:0.2": [0.1, 0.3], "road": [0.8, 0.7]}
    for row in rows:
        values = per_seed[row["method"]]
        assert float(row["mean"]) == pytest.approx(np.mean(values))
        assert float(row["se"]) == pytest.approx(np.std(values, ddof=1) / np.sqrt(2))
        assert row["n_seeds"] == "2" and row["n_tasks"] == "2"


def test_two_datasets_of_one_env_are_two_tasks(tmp_path):
    for name, dataset in (("a", "sb3_road/door-cloned-v0"), ("b", "sb3_road/door-cloned-low-v0")):
        path = write_run(tmp_path, name, env="sb3_road/door-binary-v0", evals=[(0, 0.5)])
        with open(os.path.join(path, "config.yml")) as file:
            config = yaml.safe_load(file)
        with open(os.path.join(path, "config.yml"), "w") as file:
            yaml.safe_dump({**config, "dataset": dataset}, file)
    rows = read_csv(plots.plot([str(tmp_path)], str(tmp_path / "c.png")))
    assert {r["task"] for r in rows} == {"sb3_road/door-cloned-v0", "sb3_road/door-cloned-low-v0"}
    # a dataset given as a file is not a task name: the env is
    path = write_run(tmp_path, "c", env="Other-v0", evals=[(0, 0.5)])
    with open(os.path.join(path, "config.yml")) as file:
        config = yaml.safe_load(file)
    with open(os.path.join(path, "config.yml"), "w") as file:
        yaml.safe_dump({**config, "dataset": str(tmp_path / "data.npz")}, file)
    assert plots.load_run(path).task == "Other-v0"


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="No run folder matches"):
        plots.plot([str(tmp_path / "nothing*")], str(tmp_path / "x.png"))
    with pytest.raises(ValueError, match="No run folders"):
        plots.plot([str(tmp_path)], str(tmp_path / "x.png"))
    write_run(tmp_path, "a", evals=[(0, 0.1)])
    with pytest.raises(ValueError, match="Unknown plot kind"):
        plots.plot([str(tmp_path / "a")], str(tmp_path / "x.png"), kind="bars")
    with pytest.raises(ValueError, match="mixing_history"):
        plots.plot([str(tmp_path / "a")], str(tmp_path / "x.png"), kind="mixing")
    write_run(tmp_path, "b", env="B-v0", mixing="fixed:0.5", evals=[(0, 0.1)])
    with pytest.raises(ValueError, match="aggregate needs every pair"):
        plots.plot([str(tmp_path)], str(tmp_path / "x.png"), kind="aggregate")


def test_unfinished_runs_are_left_out_unless_asked_for(tmp_path):
    from sb3_road.training import RUNNING

    assert plots.RUNNING == RUNNING  # the marker that `sb3-road train` writes
    write_run(tmp_path, "done", mixing="road:c=1", evals=[(0, 0.2), (10, 0.8)])
    live = write_run(tmp_path, "live", mixing="road:c=1", seed=1, evals=[(0, 0.2)])
    with open(os.path.join(live, RUNNING), "w") as file:
        file.write("pid 1\n")
    out = str(tmp_path / "fig" / "s.png")
    with pytest.warns(UserWarning, match=r"Left out 1 unfinished run\(s\).*live.*--include-unfinished"):
        csv_path = plots.plot([str(tmp_path)], out, kind="sensitivity")
    (row,) = read_csv(csv_path)
    assert (row["n_seeds"], float(row["mean"])) == ("1", 0.8)  # the live run's 0.2 would have made it 0.5
    (row,) = read_csv(plots.plot([str(tmp_path)], out, kind="sensitivity", include_unfinished=True))
    assert (row["n_seeds"], float(row["mean"])) == ("2", 0.5)
    with pytest.raises(ValueError, match=r"Every run found \(1\) is unfinished.*--include-unfinished"):
        plots.plot([live], out)


def test_import_is_light():
    import subprocess
    import sys

    code = (
        "import sys, sb3_road.plots, sb3_road.cli, sb3_road.config, sb3_road.training; "
        "heavy = [m for m in ('matplotlib', 'rliable', 'rl_zoo3', 'minari', 'gymnasium_robotics') if m in sys.modules]; "
        "assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
