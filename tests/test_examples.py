"""Every script of examples/ runs at its ``--tiny`` size (each well under a minute on one core)."""

import os
import subprocess
import sys

import pytest

pytest.importorskip("gymnasium_robotics")
pytest.importorskip("minari")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: script -> what its output must show
EXAMPLES = {
    "offline_to_online.py": ["after 200 offline steps: normalized score", "after 900 online steps: normalized score"],
    "custom_strategy.py": ["history [m, reward]: [[", "offline fraction now: 0."],
    "road_with_tqc.py": ["interval ending at step 900", "UCB values per arm"],
    "minari_dataset.py": ["Dict('achieved_goal'", "flattened to 8 entries", "offline gradient steps of Cal-QL"],
}


def test_every_example_is_tested():
    assert sorted(name for name in os.listdir(os.path.join(ROOT, "examples")) if name.endswith(".py")) == sorted(EXAMPLES)


@pytest.mark.parametrize("script", sorted(EXAMPLES))
def test_example_runs_tiny(script, tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    env["MINARI_DATASETS_PATH"] = str(tmp_path / "minari")  # never the user's store
    result = subprocess.run(
        [sys.executable, os.path.join(ROOT, "examples", script), "--tiny"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=env,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    for expected in EXAMPLES[script]:
        assert expected in result.stdout, result.stdout[-3000:]
