"""What importing sb3_road prints: gymnasium-robotics' Adroit dense-reward notice is silenced, nothing else is."""

import subprocess
import sys

import pytest

pytest.importorskip("gymnasium_robotics")

from sb3_road.envs import ADROIT_DENSE_REWARD_NOTICE


def _stderr(code: str) -> str:
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    return result.stderr


def test_the_notice_is_there_without_sb3_road():
    # the control: with this gymnasium-robotics, a bare import prints the notice (else there is nothing to silence)
    if ADROIT_DENSE_REWARD_NOTICE not in _stderr("import gymnasium_robotics"):
        pytest.skip("this gymnasium-robotics version prints no Adroit dense-reward notice")


def test_sb3_road_envs_silence_exactly_that_notice():
    made = "import gymnasium as gym, sb3_road.envs; gym.make('sb3_road/PointMaze-UMaze-Eval-v0').reset(seed=0)"
    assert ADROIT_DENSE_REWARD_NOTICE not in _stderr(made)
    # another notice for the installed version is still printed, and Python warnings are not filtered
    other = (
        "from importlib.metadata import version; from farama_notifications import notifications; "
        "notifications['gymnasium_robotics'][version('gymnasium-robotics')] = 'another notice'; "
        "import warnings, sb3_road.envs, gymnasium_robotics; warnings.warn('a warning of the user')"
    )
    stderr = _stderr(other)
    assert "another notice" in stderr and "a warning of the user" in stderr
