"""Tests of the mixing strategies (sb3_road.mixing): the bandit alone, no RL."""

import json
import math

import numpy as np
import pytest

from sb3_road.mixing import (
    STRATEGIES,
    UCB,
    Decreasing,
    DelayedUCB,
    DiscountedUCB,
    Fixed,
    SlidingWindowUCB,
    TrainingProgress,
    Uniform,
    make_strategy,
    parse_mixing_spec,
)

ARMS3 = (0.1, 0.2, 0.3)


def play(strategy, means, rounds, rng, noise=0.1):
    """Play a synthetic bandit: ``means[t][arm index]`` is the mean reward of each arm at round t."""
    chosen = np.empty(rounds, dtype=np.int64)
    for t in range(rounds):
        arm = strategy.arms.index(strategy.choose())
        chosen[t] = arm
        strategy.update(float(np.clip(means[t][arm] + noise * rng.standard_normal(), 0.0, 1.0)))
    return chosen


def test_eq3_paper_bonus_by_hand():
    ucb = UCB(arms=ARMS3, c=1.0, bonus="paper", seed=3)
    # The first three picks: a random arm (Algorithm 1, line 2), then the arms with N = 0; each arm exactly once
    first_reward = {0.1: 0.2, 0.2: 0.9, 0.3: 0.5}
    first = []
    for _ in range(3):
        m = ucb.choose()
        first.append(m)
        ucb.update(first_reward[m])
    assert sorted(first) == list(ARMS3)
    assert ucb.arm_counts() == [1, 1, 1]
    assert ucb.arm_values() == pytest.approx([0.2, 0.9, 0.5])
    # From here on, Eq. 3: R[m'] + sqrt(c * sum(N) / N[m']), computed by hand:
    # sum(N)=3: [0.2+1.732, 0.9+1.732, 0.5+1.732] -> 0.2, reward 0.3, R[0.2] = 0.9 + (0.3-0.9)/2 = 0.6
    # sum(N)=4: [0.2+2, 0.6+1.414, 0.5+2] = [2.2, 2.014, 2.5] -> 0.3, reward 0.8, R[0.3] = 0.5 + 0.3/2 = 0.65
    # sum(N)=5: [0.2+2.236, 0.6+1.581, 0.65+1.581] = [2.436, 2.181, 2.231] -> 0.1, reward 0.0, R[0.1] = 0.1
    # sum(N)=6: [0.1+1.732, 0.6+1.732, 0.65+1.732] -> 0.3, reward 0.35, R[0.3] = 0.65 + (0.35-0.65)/3 = 0.55
    # sum(N)=7: [0.1+1.871, 0.6+1.871, 0.55+1.528] = [1.971, 2.471, 2.078] -> 0.2
    expected_choices = [0.2, 0.3, 0.1, 0.3, 0.2]
    rewards = [0.3, 0.8, 0.0, 0.35]
    assert ucb.ucb_values() == pytest.approx([0.2 + math.sqrt(3), 0.9 + math.sqrt(3), 0.5 + math.sqrt(3)])
    choices = []
    for reward in rewards:
        choices.append(ucb.choose())
        ucb.update(reward)
    choices.append(ucb.choose())
    assert choices == expected_choices
    assert ucb.arm_counts() == [2, 2, 3]
    assert ucb.arm_values() == pytest.approx([0.1, 0.6, 0.55])
    assert ucb.ucb_values() == pytest.approx([0.1 + math.sqrt(3.5), 0.6 + math.sqrt(3.5), 0.55 + math.sqrt(7 / 3)])
    # choose() without an update in between keeps the arm (no new decision, no randomness consumed)
    assert ucb.choose() == 0.2


def test_ucb1_bonus_by_hand():
    ucb = UCB(arms=(0.1, 0.2), c=2.0, bonus="ucb1", seed=0)
    first_reward = {0.1: 1.0, 0.2: 0.0}
    for _ in range(2):
        ucb.update(first_reward[ucb.choose()])
    # sum(N)=2: [1 + sqrt(2 ln2), 0 + sqrt(2 ln2)] = [2.177, 1.177] -> 0.1, reward 0 -> R[0.1] = 0.5
    # sum(N)=3: [0.5 + sqrt(2 ln3 / 2), sqrt(2 ln3)] = [1.548, 1.482] -> 0.1, reward 0 -> R[0.1] = 1/3
    # sum(N)=4: [1/3 + sqrt(2 ln4 / 3), sqrt(2 ln4)] = [1.295, 1.665] -> 0.2
    assert ucb.ucb_values() == pytest.approx([1 + math.sqrt(2 * math.log(2)), math.sqrt(2 * math.log(2))])
    choices = []
    for reward in (0.0, 0.0):
        choices.append(ucb.choose())
        ucb.update(reward)
    choices.append(ucb.choose())
    assert choices == [0.1, 0.1, 0.2]
    assert ucb.arm_values() == pytest.approx([1 / 3, 0.0])


def test_first_arm_and_ties_follow_the_seed():
    firsts = set()
    for seed in range(20):
        a, b = UCB(seed=seed), UCB(seed=seed)
        sequence_a, sequence_b = [], []
        for _ in range(12):
            sequence_a.append(a.choose())
            sequence_b.append(b.choose())
            a.update(0.5)  # all arms equal: every choice after the first five is a tie
            b.update(0.5)
        assert sequence_a == sequence_b
        assert sorted(sequence_a[:5]) == [0.1, 0.2, 0.3, 0.4, 0.5]
        firsts.add(sequence_a[0])
    assert len(firsts) >= 3  # the first arm is random, not always the same


def test_stationary_bandit_ucb1_sublinear_regret():
    means = [0.2, 0.35, 0.5, 0.65, 0.8]
    for seed in range(3):
        rng = np.random.default_rng(seed)
        ucb = UCB(c=2.0, bonus="ucb1", seed=seed)
        chosen = play(ucb, [means] * 2000, 2000, rng)
        regret = max(means) - np.asarray(means)[chosen]
        assert np.bincount(chosen, minlength=5)[4] > 0.6 * 2000
        assert regret[1000:].sum() < 0.6 * regret[:1000].sum()


def test_stationary_bandit_paper_bonus_keeps_a_fixed_share():
    # Eq. 3's bonus sqrt(c * t / N) grows with t: pulls settle at shares f_i = c / (lambda - mu_i)**2 (sum 1),
    # so every arm keeps being explored; the best arm still gets the largest share.
    means = np.array([0.2, 0.35, 0.5, 0.65, 0.8])
    low, high = means.max() + 1e-9, 100.0
    for _ in range(200):  # bisection for lambda
        lam = (low + high) / 2
        low, high = (lam, high) if (1.0 / (lam - means) ** 2).sum() > 1 else (low, lam)
    predicted = 1.0 / (lam - means) ** 2
    rng = np.random.default_rng(0)
    chosen = play(UCB(c=1.0, bonus="paper", seed=0), [means] * 2000, 2000, rng)
    shares = np.bincount(chosen, minlength=5) / 2000
    assert np.argmax(shares) == 4
    assert shares == pytest.approx(predicted, abs=0.03)


def switch_time(chosen, start, best, block=50):
    """Rounds after ``start`` until ``best`` first holds the majority of a block of pulls."""
    for s in range(start, len(chosen) - block):
        if (chosen[s : s + block] == best).mean() > 0.5:
            return s - start
    return len(chosen)


def test_nonstationary_windowed_and_discounted_switch_faster():
    # The best arm changes at round 1000 from arm 0 to arm 1; arm 0 stays good enough that plain UCB's
    # long-run mean keeps it on top for a while
    before, after = [0.9, 0.2, 0.5], [0.6, 0.8, 0.5]
    times = {"ucb": [], "sliding": [], "discounted": []}
    for seed in range(5):
        makers = {
            "ucb": lambda: UCB(ARMS3, c=0.2, bonus="ucb1", seed=seed),  # noqa: B023
            "sliding": lambda: SlidingWindowUCB(ARMS3, c=0.2, window=100, bonus="ucb1", seed=seed),  # noqa: B023
            "discounted": lambda: DiscountedUCB(ARMS3, c=0.2, gamma=0.97, bonus="ucb1", seed=seed),  # noqa: B023
        }
        for key, make in makers.items():
            rng = np.random.default_rng(100 + seed)
            chosen = play(make(), [before] * 1000 + [after] * 1000, 2000, rng)
            assert np.bincount(chosen[:1000], minlength=3).argmax() == 0
            times[key].append(switch_time(chosen, 1000, 1))
    assert max(times["sliding"]) <= 60, times
    assert max(times["discounted"]) <= 60, times
    assert np.median(times["ucb"]) > 2 * max(max(times["sliding"]), max(times["discounted"]), 10), times


def test_discounted_ucb_gamma_one_is_ucb_and_window_keeps_recent():
    rng = np.random.default_rng(0)
    rewards = rng.random(60)
    plain, discounted = UCB(seed=1), DiscountedUCB(gamma=1.0, seed=1)
    for reward in rewards:
        assert plain.choose() == discounted.choose()
        plain.update(reward)
        discounted.update(reward)
    sliding = SlidingWindowUCB(arms=(0.5,), window=3, seed=0)
    for reward in (1.0, 0.0, 0.0, 0.0):
        sliding.choose()
        sliding.update(reward)
    assert sliding.arm_values() == [0.0]  # the 1.0 has left the window
    assert sliding.arm_counts() == [4]  # pull counts are kept for logging


def test_delayed_feedback_credited_to_earlier_arms():
    delayed = DelayedUCB(arms=ARMS3, c=1.0, mean_delay=1.0, max_delay=2, seed=0)
    plain = UCB(arms=ARMS3, c=1.0, seed=0)
    order = []
    for reward in (0.0, 0.0, 1.0):
        m = delayed.choose()
        assert plain.choose() == m
        order.append(ARMS3.index(m))
        delayed.update(reward)
        plain.update(reward)
    first, second, third = order
    # mean delay 1: q = 1/2, weights 1, 1/2, 1/4 normalised over the intervals available:
    # update 1 -> first: 1; update 2 -> second 2/3, first 1/3; update 3 (reward 1) -> third 4/7, second 2/7, first 1/7
    credits = np.zeros(3)
    credits[first], credits[second], credits[third] = 1 + 1 / 3 + 1 / 7, 2 / 3 + 2 / 7, 4 / 7
    values = np.zeros(3)
    values[first], values[second], values[third] = (1 / 7) / credits[first], (2 / 7) / credits[second], 1.0
    assert delayed.credits == pytest.approx(credits)
    assert delayed.arm_values() == pytest.approx(values)
    assert delayed.arm_values()[second] == pytest.approx(0.3)  # the earlier arm got part of the late reward
    plain_values = np.zeros(3)
    plain_values[third] = 1.0
    assert plain.arm_values() == pytest.approx(plain_values)  # plain UCB gives it all to the last arm
    # the credit of one reward never reaches further back than max_delay intervals
    assert delayed.delay_weights(10) == pytest.approx(np.array([4, 2, 1]) / 7)


def test_delayed_ucb_without_delay_is_ucb():
    rng = np.random.default_rng(1)
    plain, delayed = UCB(seed=5), DelayedUCB(mean_delay=0.0, seed=5)
    for reward in rng.random(80):
        assert plain.choose() == delayed.choose()
        plain.update(reward)
        delayed.update(reward)
    assert delayed.arm_values() == pytest.approx(plain.arm_values())


def test_delayed_ucb_finds_best_arm_under_geometric_delay():
    # The observed reward mixes the means of the arms of the last intervals with geometric weights
    means = np.array([0.2, 0.4, 0.8])
    for seed in range(3):
        rng = np.random.default_rng(seed)
        delayed = DelayedUCB(arms=ARMS3, c=0.05, mean_delay=1.0, max_delay=4, bonus="ucb1", seed=seed)
        pulled = []
        for _ in range(1500):
            pulled.append(ARMS3.index(delayed.choose()))
            lags = pulled[::-1][:5]
            weights = delayed.delay_weights(len(lags))
            delayed.update(float(np.dot(weights, means[lags]) + 0.05 * rng.standard_normal()))
        assert np.bincount(pulled[500:], minlength=3).argmax() == 2


def test_fixed_and_decreasing():
    fixed = Fixed(0.3)
    assert fixed.choose() == 0.3
    fixed.update(1.0)
    assert fixed.choose(TrainingProgress(500, 1000)) == 0.3
    schedule = Decreasing()
    # the paper's m = max(0.5 * (1 - t/T), 0.1)
    for t in (0, 100, 400, 800, 1000):
        assert schedule.choose(TrainingProgress(t, 1000)) == pytest.approx(max(0.5 * (1 - t / 1000), 0.1))
    assert schedule.choose(0.5) == pytest.approx(0.25)
    assert Decreasing(start=0.2, end=0.6, floor=0.0).choose(0.5) == pytest.approx(0.4)
    fixed_horizon = Decreasing(total_timesteps=200)
    assert fixed_horizon.choose(TrainingProgress(100, 10_000)) == pytest.approx(0.25)
    with pytest.raises(ValueError, match="progress"):
        Decreasing().choose()
    with pytest.raises(ValueError, match="progress"):
        Decreasing().choose(1.5)


def test_uniform_visits_all_arms_and_tracks_values():
    uniform = Uniform(seed=0)
    counts = {arm: 0 for arm in uniform.arms}
    for _ in range(500):
        m = uniform.choose()
        counts[m] += 1
        uniform.update(m)  # reward = the arm itself
    assert min(counts.values()) > 60
    assert uniform.arm_values() == pytest.approx(list(uniform.arms))
    assert sum(uniform.arm_counts()) == 500


ALL_STRATEGIES = [
    lambda seed: Fixed(0.2),
    lambda seed: Decreasing(),
    lambda seed: Uniform(seed=seed),
    lambda seed: UCB(seed=seed),
    lambda seed: UCB(bonus="ucb1", c=2.0, seed=seed),
    lambda seed: DiscountedUCB(gamma=0.9, seed=seed),
    lambda seed: SlidingWindowUCB(window=7, seed=seed),
    lambda seed: DelayedUCB(mean_delay=2.0, max_delay=3, seed=seed),
]


@pytest.mark.parametrize("make", ALL_STRATEGIES)
def test_resume_makes_the_same_choices(make):
    rng = np.random.default_rng(0)
    rewards = rng.random(60)
    uninterrupted = make(1)
    first_run = make(1)
    choices = []
    for i, reward in enumerate(rewards):
        choices.append(uninterrupted.choose(TrainingProgress(i, 60)))
        uninterrupted.update(reward)
    for i, reward in enumerate(rewards[:25]):
        first_run.choose(TrainingProgress(i, 60))
        first_run.update(reward)
    saved = json.loads(json.dumps(first_run.state_dict()))
    resumed = make(12345)  # a different seed: everything must come from the state
    resumed.load_state_dict(saved)
    resumed_choices = []
    for i, reward in enumerate(rewards[25:], start=25):
        resumed_choices.append(resumed.choose(TrainingProgress(i, 60)))
        resumed.update(reward)
    assert resumed_choices == choices[25:]
    assert resumed.history == uninterrupted.history
    assert len(resumed.history) == 60


def test_load_state_of_another_strategy_fails():
    state = UCB(seed=0).state_dict()
    with pytest.raises(ValueError, match="strategy"):
        Uniform(seed=0).load_state_dict(state)
    with pytest.raises(ValueError, match="arms"):
        UCB(arms=ARMS3).load_state_dict(state)


def test_load_state_with_other_settings_fails():
    # a window of 50 continued as one of 7 would keep 50 rounds in its window; c and the bonus change every index
    saved = SlidingWindowUCB(window=50, seed=0)
    for _ in range(60):
        saved.choose()
        saved.update(1.0)
    state = json.loads(json.dumps(saved.state_dict()))
    with pytest.raises(ValueError, match=r"with window=50; this one has window=7"):
        SlidingWindowUCB(window=7).load_state_dict(state)
    with pytest.raises(ValueError, match=r"with bonus='ucb1', c=1.0; this one has bonus='paper', c=2.0"):
        UCB(bonus="paper", c=2).load_state_dict({**state, "strategy": "ucb"})
    SlidingWindowUCB(window=50, seed=3).load_state_dict(state)  # the same settings, another seed: fine
    # Decreasing with a fixed total_timesteps is another schedule than one that reads the run's
    schedule = Decreasing(total_timesteps=1000)
    schedule.choose(TrainingProgress(0, 1000))
    schedule.update(0.5)
    Decreasing(total_timesteps=1000).load_state_dict(schedule.state_dict())
    with pytest.raises(ValueError, match="total_timesteps=1000; this one has total_timesteps=None"):
        Decreasing().load_state_dict(schedule.state_dict())
    with pytest.raises(ValueError, match=r"floor=0.1; this one has floor=0.2"):
        Decreasing(floor=0.2, total_timesteps=1000).load_state_dict(schedule.state_dict())
    # a state saved before the settings were recorded loads as it did
    old = {key: value for key, value in UCB(seed=0).state_dict().items() if key != "settings"}
    UCB(c=2).load_state_dict(old)


def test_registry_and_spec():
    assert set(STRATEGIES) == {
        "fixed",
        "decreasing",
        "uniform",
        "road",
        "ucb",
        "discounted-ucb",
        "sliding-window-ucb",
        "delayed-ucb",
    }
    strategy, mode = parse_mixing_spec("road:c=0.5", seed=3)
    assert isinstance(strategy, UCB) and strategy.c == 0.5 and strategy.seed == 3 and mode == "mixed"
    assert parse_mixing_spec("buffer") == (None, "buffer")
    strategy, _ = parse_mixing_spec("fixed:0.3")
    assert isinstance(strategy, Fixed) and strategy.m == 0.3
    strategy, _ = parse_mixing_spec("sliding-window-ucb:window=20:c=0.1:bonus=ucb1:seed=4")
    assert isinstance(strategy, SlidingWindowUCB) and (strategy.window, strategy.c, strategy.bonus, strategy.seed) == (
        20,
        0.1,
        "ucb1",
        4,
    )
    strategy, _ = parse_mixing_spec("uniform:arms=0.0,0.25,0.5")
    assert strategy.arms == (0.0, 0.25, 0.5)
    strategy, _ = parse_mixing_spec("delayed-ucb:2.0:max_delay=6")
    assert isinstance(strategy, DelayedUCB) and strategy.mean_delay == 2.0 and strategy.max_delay == 6
    assert isinstance(make_strategy("discounted-ucb", gamma=0.5), DiscountedUCB)


@pytest.mark.parametrize("name", ["road", "ucb", "discounted-ucb", "sliding-window-ucb", "delayed-ucb"])
def test_ucb1_bonus_is_the_default_and_the_printed_one_is_named(name):
    # the study's choice (benchmarks/study/README.md): a spec without a bonus gets UCB1's; `bonus=paper` is Eq. 3
    default, _ = parse_mixing_spec(name, seed=0)
    printed, _ = parse_mixing_spec(f"{name}:bonus=paper", seed=0)
    assert default.bonus == "ucb1" and printed.bonus == "paper"
    assert type(default) is type(printed)
    assert repr(printed) == repr(default).replace("bonus='ucb1'", "bonus='paper'")  # nothing else differs


@pytest.mark.parametrize(
    "spec, match",
    [
        ("rode", "Did you mean 'road'"),
        ("road:cc=1", "Did you mean 'c'"),
        ("fixed:0.3:0.4", "bare value"),
        ("buffer:0.3", "no arguments"),
        ("road:c=abc", "`c`"),
        ("road:c=1:c=2", "twice"),
        ("", "spec"),
    ],
)
def test_bad_spec(spec, match):
    with pytest.raises(ValueError, match=match):
        parse_mixing_spec(spec)


def test_make_strategy_bad_input():
    with pytest.raises(ValueError, match="Did you mean 'uniform'"):
        make_strategy("unifrom")
    with pytest.raises(ValueError, match="Did you mean 'window'"):
        make_strategy("sliding-window-ucb", windw=3)


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: UCB(arms=()), "arms"),
        (lambda: Uniform(arms=[]), "arms"),
        (lambda: UCB(arms=(0.1, 1.2)), "arms"),
        (lambda: UCB(arms=(-0.1, 0.2)), "arms"),
        (lambda: UCB(arms=(0.1, 0.1)), "arms"),
        (lambda: UCB(arms="0.1"), "arms"),
        (lambda: UCB(c=-0.1), "`c`"),
        (lambda: UCB(c=float("nan")), "`c`"),
        (lambda: UCB(bonus="ucb2"), "bonus"),
        (lambda: UCB(seed=-1), "seed"),
        (lambda: DiscountedUCB(c=-1.0), "`c`"),
        (lambda: DiscountedUCB(gamma=0.0), "gamma"),
        (lambda: DiscountedUCB(gamma=1.5), "gamma"),
        (lambda: SlidingWindowUCB(window=0), "window"),
        (lambda: SlidingWindowUCB(window=-5), "window"),
        (lambda: SlidingWindowUCB(window=2.5), "window"),
        (lambda: DelayedUCB(mean_delay=-1.0), "mean_delay"),
        (lambda: DelayedUCB(max_delay=-1), "max_delay"),
        (lambda: DelayedUCB(arms=(2.0,)), "arms"),
        (lambda: Fixed(1.5), "`m`"),
        (lambda: Fixed(-0.1), "`m`"),
        (lambda: Decreasing(start=2.0), "start"),
        (lambda: Decreasing(floor=-0.1), "floor"),
        (lambda: Decreasing(total_timesteps=0), "total_timesteps"),
    ],
)
def test_bad_arguments(build, name):
    with pytest.raises(ValueError, match=name):
        build()


def test_bad_update():
    ucb = UCB(seed=0)
    with pytest.raises(ValueError, match="before choose"):
        ucb.update(1.0)
    ucb.choose()
    with pytest.raises(ValueError, match="reward"):
        ucb.update(float("nan"))
