"""A grid split into N parts (shards) that run apart: on Slurm jobs, on machines that share nothing, one after
the other or at once, and merge back into one grid in one store.

The partition depends on the spec and N alone, never on the machine it is computed on: every trial is priced at
one fixed CPU kind's measured rates (``PRICE_KIND``, whatever CPU computes it), and the trials are dealt longest
first onto the lightest part (ties: the trial key, then the lower part). That is the LPT rule: no part costs more
than 4/3 of the best possible split, and within about 1.25x of the mean once each part holds several trials.

A shard is a grid in every other respect: its Tune state is a directory of its own (``<name>.shard-K-of-N``, so two
shards on one machine never collide), it has its driver lock, it resumes with ``--resume``. Its MLflow parent run
is a grid run of the whole spec (the spec's digest, its ``spec.yaml``) with the tag ``auxrl.shard`` = ``K/N``, so
the store's counting rule (tracking.counting) pools every shard's runs as one grid.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from orchestrator.rules.costs import RATES, steps_per_sec
from orchestrator.rules.errors import UserError
from workers.config import TrialConfig

PRICE_KIND = RATES[0].kind
"""The CPU kind whose measured rates price a trial for the partition (the same on every machine)."""

_SHARD = re.compile(r"\s*(\d+)\s*/\s*(\d+)\s*")


class ShardError(UserError):
    """A ``--shard`` / ``--shards`` value that names no part of the grid."""


@dataclass(frozen=True, order=True)
class Shard:
    """The K-th of N parts of a grid (K from 1)."""

    index: int
    count: int

    @classmethod
    def parse(cls, text: str, flag: str = "--shard") -> Shard:
        """``"2/4"`` -> Shard(2, 4); anything else is one line naming the flag and the reason."""
        match = _SHARD.fullmatch(text or "")
        if not match:
            raise ShardError(f"{flag} {text!r}: give K/N, the K-th of N parts (e.g. {flag} 1/4)")
        index, count = int(match[1]), int(match[2])
        if count < 1:
            raise ShardError(f"{flag} {text!r}: N must be at least 1")
        if not 1 <= index <= count:
            raise ShardError(f"{flag} {text!r}: K counts from 1 to N={count}")
        return cls(index, count)

    @property
    def label(self) -> str:
        """``K/N``: the value of the ``auxrl.shard`` tag and of ``--shard``."""
        return f"{self.index}/{self.count}"

    def suffix(self) -> str:
        """What the shard's Tune directory and driver lock add to the grid's name: ``.shard-K-of-N``."""
        return f".shard-{self.index}-of-{self.count}"

    def trials(self, trials: Sequence[TrialConfig]) -> list[TrialConfig]:
        """This part's trials, in the grid's order."""
        mine = set(partition(trials, self.count)[self.index - 1])
        return [cfg for cfg in trials if cfg.key in mine]


def tune_name(grid: str, shard: Shard | None) -> str:
    """The name of the grid's Tune directory (and driver lock) under its storage: ``<grid>``, or a part's
    ``<grid>.shard-K-of-N``. The one rule: the driver, the resume checks and long-grid's reading of it."""
    return grid + (shard.suffix() if shard else "")


def fingerprint(trials: Sequence[TrialConfig], count: int) -> str:
    """The partition in N parts as a short digest of its parts' keys: shards of one spec made by auxrl versions
    whose rates differ (the prices come from orchestrator/rules/costs.py) would split the grid otherwise, and are told
    apart by it (tag ``auxrl.partition`` on a shard's grid run)."""
    import hashlib

    parts = [sorted(part) for part in partition(trials, count)]
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:12]


SHARD_DIR = re.compile(r"^(?P<grid>.+)\.shard-(?P<k>\d+)-of-(?P<n>\d+)$")


def shard_of_directory(name: str) -> tuple[str, Shard] | None:
    """The grid and shard a Tune directory's name says (``paper.shard-2-of-8``); None for a whole grid's."""
    match = SHARD_DIR.match(name)
    return None if match is None else (match["grid"], Shard(int(match["k"]), int(match["n"])))


def started_parts(storage: str | os.PathLike, grid: str) -> dict[str, list[Shard | None]]:
    """The Tune directories of ``grid`` under ``storage`` by how it was started: "whole" (None) and its shards."""
    found: list[Shard | None] = []
    try:
        names = os.listdir(storage)
    except OSError:
        names = []
    for name in names:
        if not os.path.exists(os.path.join(storage, name, "tuner.pkl")):
            continue
        if name == grid:
            found.append(None)
        elif (of := shard_of_directory(name)) is not None and of[0] == grid:
            found.append(of[1])
    return {"whole": [s for s in found if s is None], "shards": sorted(s for s in found if s is not None)}


def check_shard_resume(storage: str | os.PathLike, grid: str, shard: Shard | None) -> None:
    """``--resume`` of a part (or the whole) that was never started here, where the grid was started otherwise:
    in another number of parts, or whole. One line that says how it was started and how to resume it."""
    started = started_parts(storage, grid)
    other_n = sorted({s.count for s in started["shards"] if shard is None or s.count != shard.count})
    if other_n:
        listed = ", ".join(s.label for s in started["shards"] if s.count in other_n)
        raise ShardError(f"--resume{f' --shard {shard.label}' if shard else ''}: grid {grid!r} was started in "
                         f"{' and '.join(map(str, other_n))} parts under {storage} ({listed}): resume a part with "
                         f"--shard K/{other_n[0]}; a partition holds only for the N it was made with")
    if shard is not None and started["whole"]:
        raise ShardError(f"--resume --shard {shard.label}: grid {grid!r} was started whole under {storage}: resume it "
                         "without --shard")


def price(cfg: TrialConfig) -> float:
    """A trial's machine-independent price: its steps over ``PRICE_KIND``'s measured rate (seconds there)."""
    return cfg.steps / steps_per_sec(cfg, PRICE_KIND)[0]


def partition(trials: Iterable[TrialConfig], count: int) -> list[list[str]]:
    """The trials' keys in ``count`` parts, longest first onto the lightest part (the module's rule)."""
    loads = [0.0] * count
    parts: list[list[str]] = [[] for _ in range(count)]
    for cost, key in sorted(((price(cfg), cfg.key) for cfg in trials), key=lambda item: (-item[0], item[1])):
        lightest = min(range(count), key=lambda i: (loads[i], i))
        loads[lightest] += cost
        parts[lightest].append(key)
    return parts


def part_prices(trials: Sequence[TrialConfig], count: int) -> list[float]:
    """Each part's price (seconds at ``PRICE_KIND``), in part order."""
    prices = {cfg.key: price(cfg) for cfg in trials}
    return [sum(prices[key] for key in part) for part in partition(trials, count)]
