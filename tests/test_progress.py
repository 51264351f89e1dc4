"""One progress-bar style for both phases of `sb3-road train` (SB3's rich look), with the mixing ratio and the score."""

from tests.test_cli import train_args

import sb3_road.common.progress as progress
import sb3_road.cql.cql as cql_module
import sb3_road.training as training
from sb3_road.cli import main


def test_describe():
    assert progress.describe("online fine-tuning", 0.3, 0.95) == "online fine-tuning  m 0.30  score 0.950"
    assert progress.describe("online fine-tuning", None, None) == "online fine-tuning"
    assert progress.describe("offline pre-training", 1.0) == "offline pre-training  m 1.00"


def test_both_phases_draw_the_same_rich_bar(tmp_path, npz_dataset, monkeypatch):
    bars = []

    def recording(total, description, initial=0):
        bar = progress.progress_bar(total, description, initial)
        bars.append(bar)
        return bar

    monkeypatch.setattr(training, "make_progress_bar", recording)
    monkeypatch.setattr(cql_module, "make_progress_bar", recording)
    args = [arg for arg in train_args(npz_dataset, tmp_path / "run") if arg != "--no-progress"]
    assert main(args) == 0
    from tqdm.rich import tqdm_rich

    assert [type(bar) for bar in bars] == [tqdm_rich, tqdm_rich]
    offline, online = bars
    assert offline.desc == "offline pre-training  m 1.00" and offline.n == 20
    # the online bar ends with the last mixing ratio and the final score in its text
    assert online.desc.startswith("online fine-tuning  m 0.") and "score " in online.desc and online.n == 100
