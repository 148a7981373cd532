"""Training-time instruction augmentation: an object's name in the sentence swapped for another name
of the same object.

The names come from a tab-separated file of ``object<TAB>name`` lines (UTF-8; blank lines and ``#``
comments skipped; the object column is a free group key, one group per object): every name a
sentence may call that object by, including those the dataset's sentences use, since those are what
is found and replaced (``coke<TAB>red can``, ``coke<TAB>coke can``, ``coke<TAB>cherry can``, ...).
In a training batch each sentence is searched for the longest name of any group (whole words, any
case); with probability ``prob`` it is replaced by another name of that group, drawn uniformly, in
the sentence's casing (`modattn_data.phrases`). Sentences that name no listed object stay as they
are. The target does not change, so ``label.target_index`` and every other label still hold; the
group is the caller's promise that its names mean the same object.

A policy that only ever saw one or two names per object can place its target well with those and
badly with a synonym, even when it still knows which object is meant: the synonym moves the
sentence embedding, and everything downstream of it with it. Training on more names per object is
the remedy this module gives; test on names it never saw (keep the test's synonyms out of the file).
"""

from __future__ import annotations

import torch

from modattn_data.errors import ConfigError
from modattn_data.phrases import find_phrase, replace_span, tsv_rows

LAYOUT = "object<TAB>name"


def read_names_file(path: str, option: str = "--policy.augment_names_file") -> dict[str, list[str]]:
    """{object: its names in file order, duplicates dropped} of a names file (see the module doc);
    ConfigError for a missing or malformed file, an object with fewer than two names, or a name
    given to two objects."""
    groups: dict[str, list[str]] = {}
    for _, (obj, name) in tsv_rows(path, option, 2, LAYOUT):
        names = groups.setdefault(obj, [])
        if name not in names:
            names.append(name)
    check_names(groups, f"{option} {path}")
    return groups


def check_names(groups: dict[str, list[str]], where: str) -> None:
    """ConfigError when `groups` is empty, or gives an object fewer than two names (case aside), or one
    name to two objects."""
    if not groups:
        raise ConfigError(f"{where} has no names ({LAYOUT} lines); add at least two names of one object")
    few = [obj for obj, names in groups.items() if len({n.lower() for n in names}) < 2]
    if few:
        raise ConfigError(f"{where}: {', '.join(few)} {'has' if len(few) == 1 else 'have'} fewer than two names; "
                          "a name can only be swapped for another name of the same object")
    owner: dict[str, str] = {}
    for obj, names in groups.items():
        for name in names:
            other = owner.setdefault(name.lower(), obj)
            if other != obj:
                raise ConfigError(f"{where}: {name!r} names both {other} and {obj}; give each name to one object")


class NameSwap:
    """Swaps object names in training sentences (see the module doc). Draws from torch's generator,
    so a seeded training (``lerobot-train --seed``) swaps the same way every time."""

    def __init__(self, groups: dict[str, list[str]], prob: float):
        check_names(groups, "augment_names")
        if not 0.0 <= prob <= 1.0:
            raise ConfigError(f"augment_names_prob must be in [0, 1]; got {prob}")
        self.prob = prob
        self.groups = {obj: list(dict.fromkeys(names)) for obj, names in groups.items()}
        self._owner = {name.lower(): obj for obj, names in self.groups.items() for name in names}

    def swap(self, sentence: str, draw: float, pick: float) -> str:
        """`sentence` with its object's name replaced when `draw` < prob, by the other name at
        position ``floor(pick * count)`` of its group's other names (`draw`, `pick` in [0, 1))."""
        if draw >= self.prob:
            return sentence
        match = find_phrase(sentence, self._owner)
        if match is None:
            return sentence
        found = match.group(0).lower()
        others = [n for n in self.groups[self._owner[found]] if n.lower() != found]
        return replace_span(sentence, match, others[min(int(pick * len(others)), len(others) - 1)])

    def __call__(self, sentences: list[str]) -> list[str]:
        """The batch's sentences, each maybe with its object renamed."""
        draws = torch.rand(len(sentences), 2).tolist()
        return [self.swap(s, d, p) for s, (d, p) in zip(sentences, draws, strict=True)]
