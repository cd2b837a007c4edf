"""The random streams one trial seed feeds, each derived apart so that none shifts another."""

from __future__ import annotations

import enum

import numpy as np


class SeedStream(enum.IntEnum):
    """The independent random streams one ``seed`` feeds (``reset_seed(seed, stream, ...)``)."""

    TRAIN_RESET = 0  # training episode resets (and the episode index)
    EVAL_RESET = 1  # evaluation resets: apart from training, so evaluation never shifts training
    WARMUP_ACTIONS = 2  # the random policy of the warm-up
    REPLAY = 3  # replay sampling (and HER's relabelling)


def reset_seed(seed: int, *stream: int) -> int:
    """The seed of one stream (and, e.g., one episode index within it) of trial seed ``seed``."""
    return int(np.random.SeedSequence([seed, *stream]).generate_state(1)[0])
