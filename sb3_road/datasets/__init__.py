"""
D4RL-style datasets made here and written in Minari format (``sb3-road collect``).

Outside the core: ``import sb3_road`` never imports this package.
"""

from sb3_road.datasets.writer import Episode, write_minari_dataset

__all__ = ["Episode", "write_minari_dataset"]
