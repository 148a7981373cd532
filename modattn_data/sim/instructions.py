"""Instruction generator: the paper's verb and noun-phrase templates plus paraphrase variation.

Templates (paper, Tab. noun/verb templates): a verb phrase per task, and for each object an
adjective and a noun; a sentence is "<verb> the <adj> <noun>". Paraphrases vary word order
("pick the can up"), politeness ("please", "could you"), articles, punctuation and casing.

Everything is drawn from a `numpy.random.Generator`, so a seed gives the same sentence. A
*phrasing* is the (verb, adjective, noun) triple; `split_of(phrasing)` assigns every phrasing to
"train" or "eval" by a stable hash, so that some phrasings never appear in training data and can
be used to test generalisation to unseen wordings (`--instructions eval` when recording).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from modattn_data.contract import INSTRUCTION_SPLITS
from modattn_data.phrases import find_phrase, replace_span
from modattn_data.sim.objects import OBJECT_NAMES

VERBS: dict[str, tuple[str, ...]] = {
    "pick": ("pick", "pick up", "raise"),
    "push": ("push", "move"),
    "putdown": ("put down", "place down"),
}

# object -> (adjectives, nouns); "" is an empty adjective.
NOUN_PHRASES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "coke": (("red", "coke", "cocacola"), ("can", "bottle")),
    "pepsi": (("blue", "pepsi", "pepsi coke"), ("can", "bottle")),
    "bottle": (("green", "glass", "", "green glass"), ("bottle",)),
    "milk": (("milk", "white"), ("carton", "box")),
    "cube": (("red", "maroon"), ("object", "cube", "square")),
    "bread": (("",), ("bread", "yellow object", "brown object")),
}

POLITE_PREFIXES = ("", "", "", "please ", "could you ", "can you ", "would you kindly ", "now ")
POLITE_SUFFIXES = ("", "", "", " please", " for me", " now")
ARTICLES = ("the", "the", "the", "a", "that")
PUNCTUATION = ("!", "!", ".", "", "?")
EVAL_FRACTION = 0.2


@dataclass(frozen=True)
class Phrasing:
    verb: str
    adjective: str
    noun: str

    @property
    def key(self) -> str:
        return f"{self.verb}|{self.adjective}|{self.noun}"


def phrasings(task: str, target: str) -> list[Phrasing]:
    if task not in VERBS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(VERBS)}")
    if target not in NOUN_PHRASES:
        raise ValueError(f"unknown object {target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
    adjs, nouns = NOUN_PHRASES[target]
    return [Phrasing(v, a, n) for v in VERBS[task] for a in adjs for n in nouns]


def split_of(phrasing: Phrasing) -> str:
    """'eval' for a stable ~20% of phrasings (by hash), else 'train' (before the guarantee of
    `phrasings_in_split` that each split of a task and object is non-empty)."""
    h = int(hashlib.sha1(phrasing.key.encode()).hexdigest()[:8], 16)
    return "eval" if (h % 1000) < EVAL_FRACTION * 1000 else "train"


def phrasings_in_split(task: str, target: str, split: str) -> list[Phrasing]:
    if split not in INSTRUCTION_SPLITS:
        raise ValueError(f"unknown instruction split {split!r}; valid: {', '.join(INSTRUCTION_SPLITS)}")
    all_ = phrasings(task, target)
    if split == "all":
        return all_
    evals = [p for p in all_ if split_of(p) == "eval"]
    # Every (task, target) keeps at least one phrasing in each split, and the two never overlap.
    if not evals:
        evals = [all_[-1]]
    elif len(evals) == len(all_):
        evals = all_[1:]
    return evals if split == "eval" else [p for p in all_ if p not in evals]


def noun_phrase(phrasing: Phrasing) -> str:
    """The object phrase a sentence of `phrasing` names its object by: "<adj> <noun>"."""
    return " ".join(w for w in (phrasing.adjective, phrasing.noun) if w)


def render(phrasing: Phrasing, rng: np.random.Generator, paraphrase: bool = True, object_phrase: str | None = None) -> str:
    """Turn a phrasing into a sentence, with paraphrase variation when asked. `object_phrase`, when
    given, names the object instead of the phrasing's "<adj> <noun>" (a synonym); the random draws
    are the same either way, so the sentence differs in that phrase alone (casing applied to it too)."""
    obj = object_phrase if object_phrase is not None else noun_phrase(phrasing)
    if not paraphrase:
        return f"{phrasing.verb.capitalize()} the {obj}!"
    article = ARTICLES[rng.integers(len(ARTICLES))]
    verb_words = phrasing.verb.split()
    # Separable particle: "pick up the can" <-> "pick the can up".
    if len(verb_words) == 2 and rng.random() < 0.3:
        core = f"{verb_words[0]} {article} {obj} {verb_words[1]}"
    else:
        core = f"{phrasing.verb} {article} {obj}"
    prefix = POLITE_PREFIXES[rng.integers(len(POLITE_PREFIXES))]
    suffix = POLITE_SUFFIXES[rng.integers(len(POLITE_SUFFIXES))] if not prefix else ""
    sentence = f"{prefix}{core}{suffix}"
    punct = "?" if prefix.startswith(("could", "can", "would")) else PUNCTUATION[rng.integers(len(PUNCTUATION) - 1)]
    sentence += punct
    casing = rng.random()
    if casing < 0.6:
        sentence = sentence[0].upper() + sentence[1:]
    elif casing < 0.9:
        sentence = sentence.lower()
    else:
        sentence = sentence.upper()
    return sentence


def generate(task: str, target: str, rng: np.random.Generator, split: str = "train", paraphrase: bool = True,
             object_phrase: str | None = None) -> str:
    """A random instruction for `task` on `target`, from the phrasings of `split`; `object_phrase`
    replaces the phrasing's object phrase (see `render`)."""
    options = phrasings_in_split(task, target, split)
    return render(options[rng.integers(len(options))], rng, paraphrase, object_phrase)


def rename_object(sentence: str, target: str, object_phrase: str) -> str:
    """`sentence`, a generated instruction about `target`, with its object named by `object_phrase`
    (a synonym) instead of the template's "<adj> <noun>" — what `render(..., object_phrase=...)`
    would have written for the same draws: the longest template phrase of `target` in the sentence
    (whole words, any case) is replaced, in the sentence's casing (all upper, all lower, or as given).
    Raises ValueError when the sentence names `target` by none of its template phrases."""
    if target not in NOUN_PHRASES:
        raise ValueError(f"unknown object {target!r}; valid objects: {', '.join(OBJECT_NAMES)}")
    adjs, nouns = NOUN_PHRASES[target]
    phrases = {noun_phrase(Phrasing("", a, n)) for a in adjs for n in nouns}
    match = find_phrase(sentence, phrases)
    if match is None:
        raise ValueError(f"{sentence!r} names {target} by none of its template phrases "
                         f"({', '.join(sorted(phrases, key=len, reverse=True))})")
    return replace_span(sentence, match, object_phrase)
