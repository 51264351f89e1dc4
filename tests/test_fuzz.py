"""
Fuzz tests (hypothesis): the config parser, the mixing-spec parser, ``OfflineDataset.from_arrays`` and the
Monte-Carlo returns. Bad input may only end in a ValueError (the clear, one-line error of the CLI); the returns
are checked against their definition. The example counts add up to FUZZ_EXAMPLES (reported in
docs/reliability.md); ``derandomize`` keeps every run of the suite on the same examples.
"""

import inspect
import math

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from tests.conftest import POINT_ENV_ID

from sb3_road import OfflineDataset
from sb3_road.common.returns import discounted_returns_to_go, episode_returns_to_go
from sb3_road.config import RUN_DEFAULTS, load_config_file, mixing_from_spec, parse_overrides, parse_value, resolve_config
from sb3_road.mixing import STRATEGIES, parse_mixing_spec

EXAMPLES = {
    "parse_value": 2000,
    "parse_overrides": 1000,
    "config_file": 400,
    "resolve_config": 1000,
    "mixing_spec_text": 1500,
    "mixing_spec_fields": 1000,
    "from_arrays": 1200,
    "returns_bounded": 1200,
    "returns_exact": 1000,
    "returns_concatenation": 700,
}
FUZZ_EXAMPLES = sum(EXAMPLES.values())


def fuzz(name):
    return settings(max_examples=EXAMPLES[name], deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------------- configs
yaml_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
yaml_values = st.recursive(
    yaml_scalars,
    lambda children: st.one_of(st.lists(children, max_size=4), st.dictionaries(st.text(max_size=8), children, max_size=4)),
    max_leaves=8,
)
CONFIG_KEYS = [
    *RUN_DEFAULTS,
    "batch_size", "buffer_size", "learning_rate", "actor_learning_rate", "gamma", "tau", "train_freq",
    "gradient_steps", "learning_starts", "cql_n_actions", "cql_min_q_weight", "cql_lagrange", "policy_kwargs",
    "replay_buffer_kwargs", "n_timesteps", "callback", "replay_buffer_class", "ent_coef", "not_a_key",
]  # fmt: skip


@fuzz("parse_value")
@given(st.text(max_size=40))
def test_parse_value_never_crashes(text):
    try:
        parse_value(text)
        event("accepted")
    except ValueError:
        event("refused")


@fuzz("parse_overrides")
@given(
    st.lists(st.one_of(st.text(max_size=20), st.tuples(st.text(max_size=8), st.text(max_size=12)).map("=".join)), max_size=4)
)
def test_parse_overrides_never_crashes(items):
    try:
        overrides = parse_overrides(items)
    except ValueError:
        event("refused")
        return
    event("accepted")
    assert all(isinstance(key, str) for key in overrides)


@fuzz("config_file")
@given(st.one_of(st.text(max_size=200), st.dictionaries(st.sampled_from(CONFIG_KEYS), yaml_values, max_size=6).map(yaml.dump)))
def test_config_files_never_crash(tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz.yml"
    path.write_text(text)
    try:
        config = load_config_file(path, env_id=POINT_ENV_ID)
    except ValueError:
        event("refused")
        return
    event("accepted")
    assert isinstance(config, dict)


# values of the right kind, mostly: the accepted configurations get their share of examples
plausible_values = st.one_of(
    st.integers(-2, 300),
    st.floats(-0.5, 1.5),
    st.sampled_from(["auto", "road", "fixed:0.3", "calql", "cql", "cpu"]),
    st.booleans(),
)


@fuzz("resolve_config")
@given(
    st.dictionaries(st.sampled_from(CONFIG_KEYS), st.one_of(plausible_values, plausible_values, yaml_values), max_size=3),
    st.booleans(),
)
def test_resolve_config_never_crashes(config, with_env):
    try:
        resolved = resolve_config(config, env_id=POINT_ENV_ID if with_env else None)
    except ValueError:
        event("refused")
        return
    event("accepted")
    # what passes is a complete, typed run configuration
    for key in ("offline_steps", "online_steps", "eval_every", "eval_episodes", "checkpoint_every", "seed"):
        assert isinstance(resolved[key], int) and not isinstance(resolved[key], bool) and resolved[key] >= 0
    if "batch_size" in resolved:
        assert isinstance(resolved["batch_size"], int) and resolved["batch_size"] >= 1


# ---------------------------------------------------------------------------------------------- mixing specs
spec_alphabet = st.sampled_from([*"abcdefghijklmnopqrstuvwxyz-_:=,.0123456789 +eE", "nan", "inf", "-1"])


@fuzz("mixing_spec_text")
@given(st.lists(spec_alphabet, max_size=30).map("".join))
def test_mixing_spec_text_never_crashes(spec):
    for parse in (parse_mixing_spec, mixing_from_spec):
        try:
            parse(spec)
            event(f"{parse.__name__} accepted")
        except ValueError:
            event(f"{parse.__name__} refused")


def strategy_parameters(name):
    cls = STRATEGIES.get(name.lower())
    if cls is None:
        return ["c", "x"]
    return [p for p in inspect.signature(cls.__init__).parameters if p != "self"] + ["x"]


good_fraction = st.floats(0.0, 1.0).map(lambda v: f"{v:.2f}")
spec_values = st.one_of(
    good_fraction,
    good_fraction,
    st.integers(1, 50).map(str),
    st.lists(good_fraction, min_size=1, max_size=4).map(",".join),
    st.floats(-0.5, 1.5).map(lambda v: f"{v:.2f}"),
    st.sampled_from(["nan", "inf", "-1", "paper", "ucb1", "", "abc"]),
)


@st.composite
def mixing_specs(draw):
    name = draw(st.sampled_from([*STRATEGIES, "buffer", "Road", "ucb"]))
    fields = []
    if draw(st.booleans()):
        fields.append(draw(spec_values))  # the positional main argument
    for _ in range(draw(st.integers(0, 2))):
        fields.append(f"{draw(st.sampled_from(strategy_parameters(name)))}={draw(spec_values)}")
    return ":".join([name, *fields])


@fuzz("mixing_spec_fields")
@given(mixing_specs())
def test_mixing_specs_with_parameters_never_crash(spec):
    try:
        strategy, mode = parse_mixing_spec(spec, seed=0)
    except ValueError:
        event("refused")
        return
    event("accepted")
    assert mode in ("mixed", "buffer")
    if strategy is not None:
        m = strategy.choose(0.5)
        assert 0.0 <= m <= 1.0


# ---------------------------------------------------------------------------------------------- datasets
dtypes = st.sampled_from([np.float32, np.float64, np.float16, np.int64, np.int8, np.bool_])


@st.composite
def dataset_arrays(draw):
    n = draw(st.integers(0, 12))
    obs_dim, act_dim = draw(st.integers(0, 3)), draw(st.integers(1, 3))
    lengths = {name: n + draw(st.sampled_from([0, 0, 0, 0, -1, 1])) for name in ("actions", "rewards", "terminals")}
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))

    def array(shape, dtype):
        values = rng.normal(size=shape) * draw(st.sampled_from([1.0, 1e3]))
        if np.issubdtype(dtype, np.floating) and draw(st.booleans()) and values.size:
            values.flat[rng.integers(values.size)] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        return values.astype(dtype) if dtype is not np.bool_ else values > 0

    arrays = {
        "observations": array((n, obs_dim) if draw(st.booleans()) else (n,), draw(dtypes)),
        "actions": array((max(lengths["actions"], 0), act_dim), draw(dtypes)),
        "rewards": array((max(lengths["rewards"], 0),), draw(dtypes)),
        "terminals": rng.random(max(lengths["terminals"], 0)) < draw(st.sampled_from([0.0, 0.2, 1.0])),
    }
    if draw(st.booleans()):
        arrays["timeouts"] = rng.random(n) < 0.2
    if draw(st.booleans()):
        arrays["next_observations"] = array(arrays["observations"].shape, draw(dtypes))
    return arrays


@fuzz("from_arrays")
@given(dataset_arrays())
def test_from_arrays_accepts_or_refuses_clearly(arrays):
    try:
        dataset = OfflineDataset.from_arrays(**arrays)
    except ValueError:
        event("refused")
        return
    event("accepted")
    n = len(dataset)
    assert n > 0 and dataset.observations.dtype == np.float32
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        value = getattr(dataset, name)
        assert len(value) == n, name
        if np.issubdtype(value.dtype, np.floating):
            assert np.isfinite(value).all(), name
    assert dataset.episode_ends[-1] == n and np.all(np.diff(dataset.episode_ends) > 0)


# ---------------------------------------------------------------------------------------------- returns
rewards_strategy = st.lists(st.floats(-100, 100, allow_nan=False, width=32), min_size=0, max_size=30)
gammas = st.floats(0.0, 0.995)
failure = st.one_of(st.none(), st.sampled_from([0.0, -1.0, -5.0]))


@fuzz("returns_bounded")
@given(rewards_strategy, st.booleans(), gammas, failure, st.booleans())
def test_returns_are_bounded(rewards, terminated, gamma, failure_reward, bootstrap):
    returns = discounted_returns_to_go(np.array(rewards), terminated, gamma, failure_reward, bootstrap)
    assert returns.shape == (len(rewards),) and returns.dtype == np.float32
    if rewards:
        bound = max(abs(r) for r in rewards) / (1.0 - gamma)
        assert np.all(np.abs(returns) <= bound * (1 + 1e-5) + 1e-5)


def direct_returns(rewards, terminated, gamma, failure_reward, bootstrap):
    """The definition, one sum per step (no recursion)."""
    length = len(rewards)
    if length and failure_reward is not None and all(r == failure_reward for r in rewards):
        return [failure_reward / (1.0 - gamma)] * length
    out = []
    for t in range(length):
        value = sum(gamma ** (k - t) * rewards[k] for k in range(t, length))
        if bootstrap and not terminated:
            value += gamma ** (length - t) * rewards[-1] / (1.0 - gamma)
        out.append(value)
    return out


@fuzz("returns_exact")
@given(rewards_strategy, st.booleans(), gammas, failure, st.booleans())
def test_returns_match_the_definition(rewards, terminated, gamma, failure_reward, bootstrap):
    returns = discounted_returns_to_go(np.array(rewards), terminated, gamma, failure_reward, bootstrap)
    expected = direct_returns(rewards, terminated, gamma, failure_reward, bootstrap)
    scale = max([abs(r) for r in rewards] + [1.0]) / (1.0 - gamma)
    np.testing.assert_allclose(returns, np.array(expected, dtype=np.float64), rtol=1e-5, atol=1e-6 * scale)


@fuzz("returns_concatenation")
@given(
    st.lists(st.tuples(rewards_strategy.filter(len), st.booleans()), min_size=1, max_size=6),
    gammas,
    failure,
    st.booleans(),
    st.randoms(use_true_random=False),
)
def test_returns_do_not_depend_on_how_episodes_are_concatenated(episodes, gamma, failure_reward, bootstrap, random):
    def flat(order):
        rewards = np.concatenate([np.array(episodes[i][0], dtype=np.float32) for i in order])
        ends = np.cumsum([len(episodes[i][0]) for i in order])
        terminals = np.zeros(len(rewards), dtype=bool)
        terminals[ends - 1] = [episodes[i][1] for i in order]
        return episode_returns_to_go(rewards, ends, terminals, gamma, failure_reward, bootstrap), ends

    order = list(range(len(episodes)))
    shuffled = order.copy()
    random.shuffle(shuffled)
    base, base_ends = flat(order)
    other, other_ends = flat(shuffled)
    pieces = dict(zip(shuffled, np.split(other, other_ends[:-1]), strict=True))
    for i, piece in zip(order, np.split(base, base_ends[:-1]), strict=True):
        np.testing.assert_array_equal(piece, pieces[i])
        alone = discounted_returns_to_go(
            np.array(episodes[i][0], dtype=np.float32), episodes[i][1], gamma, failure_reward, bootstrap
        )
        np.testing.assert_array_equal(piece, alone)


def test_the_fuzz_budget():
    assert FUZZ_EXAMPLES >= 10_000
    assert math.isclose(FUZZ_EXAMPLES, sum(EXAMPLES.values()))


pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
