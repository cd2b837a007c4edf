"""The record protocol between a trial and everything that reads its record, on the bottom floor: a trial's
cell as the tags its run carries, written and read back here and nowhere else.

A run's cell is five tags, ``env``, ``algo``, ``aux``, ``seed`` (a whole number) and ``her`` (``"true"`` or
``"false"``; a run recorded before HER was a field has none and is not HER). What a store holds may have been
written by another version, another tool or a hand in MLflow's UI, so reading a cell back checks every tag and
says which one does not parse (``TagError``); the reader then leaves that run out with that line and goes on.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

CELL_TAGS = ("env", "algo", "aux", "seed", "her")
"""The tags that name a run's trial (its cell and seed)."""
REQUIRED_TAGS = CELL_TAGS[:4]
"""The tags a trial run must have (``her`` may be missing: an older run, not HER)."""


class TagError(ValueError):
    """A run's tag that does not parse; the message names the tag, its value and what it should be."""


def her_text(her: bool) -> str:
    """``her`` as its tag (and every table and CSV) spells it."""
    return "true" if her else "false"


def her_of(text: str | None) -> bool:
    """A ``her`` tag read back (missing: False); anything but true/false is a TagError."""
    if text is None or text == "false":
        return False
    if text == "true":
        return True
    raise TagError(f"tag her {str(text)[:40]!r} is not true or false")


def seed_of(text: str | None) -> int:
    """A ``seed`` tag read back: a whole number >= 0, else a TagError."""
    value = str(text).strip()
    if not value.isascii() or not value.isdigit():
        raise TagError(f"tag seed {str(text)[:40]!r} is not a whole number")
    return int(value)


class CellKey(NamedTuple):
    """A grid's cell: the trials that differ only in their seed (SE80's unit is (env, algo, her); a cell adds
    the task). The one key readback, analysis, status and tuning group by."""

    env: str
    algo: str
    her: bool
    aux: str

    def tags(self, seed: int | str) -> dict[str, str]:
        """The run's tags for this cell's trial of ``seed`` (a tuning trial's seeds: ``"0,1"``)."""
        return {"env": self.env, "algo": self.algo, "aux": self.aux, "seed": str(seed), "her": her_text(self.her)}

    @classmethod
    def from_tags(cls, tags: Mapping[str, str]) -> tuple[CellKey, int]:
        """The (cell, seed) a trial run's tags name; a TagError where one is missing or does not parse."""
        missing = [name for name in REQUIRED_TAGS if not tags.get(name)]
        if missing:
            raise TagError(f"tag {missing[0]} is missing")
        return cls(tags["env"], tags["algo"], her_of(tags.get("her")), tags["aux"]), seed_of(tags["seed"])

    @classmethod
    def group_filter(cls, env: str, algo: str, her: bool) -> dict[str, str]:
        """The tags every run of an (env, algo, her) group carries."""
        return {"env": env, "algo": algo, "her": her_text(her)}


def cell_problem(tags: Mapping[str, str]) -> str | None:
    """Why a trial run's tags name no trial (its TagError's line), or None where they do."""
    try:
        CellKey.from_tags(tags)
    except TagError as err:
        return str(err)
    return None
