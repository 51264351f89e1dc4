"""sb3_road: offline-to-online reinforcement learning for Stable-Baselines3."""

import os

from sb3_road.calql import CalQL
from sb3_road import mixing
from sb3_road.common.balanced_replay import BalancedReplayBuffer
from sb3_road.common.buffers import MixedReplayBuffer, MixedReplayBufferSamples
from sb3_road.common.callbacks import BalancedReplayCallback, MixingCallback, ROADCallback
from sb3_road.common.datasets import OfflineDataset
from sb3_road.cql import CQL

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = [
    "CQL",
    "BalancedReplayBuffer",
    "BalancedReplayCallback",
    "CalQL",
    "MixedReplayBuffer",
    "MixedReplayBufferSamples",
    "MixingCallback",
    "OfflineDataset",
    "ROADCallback",
    "__version__",
    "mixing",
]
