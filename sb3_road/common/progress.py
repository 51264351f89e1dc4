"""The progress bars of pre-training and fine-tuning: one style, SB3's ``progress_bar=True`` look (``tqdm.rich``)."""

import warnings
from typing import Any


def progress_bar(total: int, description: str, initial: int = 0) -> Any:
    """
    A rich progress bar, as SB3's ``ProgressBarCallback`` draws it.

    :param total: the number of steps of the phase
    :param description: the text before the bar (:func:`describe` adds the mixing ratio and the score)
    :param initial: steps already done (a resumed run)
    :return: the ``tqdm.rich`` bar
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tqdm marks its rich front end as experimental
        from tqdm.rich import tqdm

        return tqdm(total=total, initial=initial, desc=description)


def describe(phase: str, mixing_ratio: float | None = None, score: float | None = None) -> str:
    """
    :param phase: ``"offline pre-training"`` or ``"online fine-tuning"``
    :param mixing_ratio: the offline fraction m of the batches (1.0 while pre-training), or None (Buffer mode)
    :param score: the last normalized score, or None before the first evaluation
    :return: the bar's text, e.g. ``online fine-tuning  m 0.30  score 0.950``
    """
    parts = [phase]
    if mixing_ratio is not None:
        parts.append(f"m {mixing_ratio:.2f}")
    if score is not None:
        parts.append(f"score {score:.3f}")
    return "  ".join(parts)
