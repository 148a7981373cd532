"""Object names in instructions: the tab-separated files that list them, and swapping one name in a
sentence for another. Pure text (no simulator): the language tests of `modattn-data eval`
(`modattn_data.eval.language`), the synonym renamer of the module errors
(`modattn_data.sim.instructions.rename_object`) and the policies' training-time name augmentation
(`modattn_train.instruction_augment`) read and rewrite sentences through these functions.
"""

from __future__ import annotations

import re
from pathlib import Path

from modattn_data.errors import ConfigError


def tsv_rows(path: str, option: str, columns: int, layout: str) -> list[tuple[int, list[str]]]:
    """(line number, fields) of each non-blank, non-comment (``#``) line of a UTF-8 tab-separated
    file, each with `columns` non-empty fields; ConfigError naming `option` and the expected `layout`
    (e.g. ``object<TAB>synonym``) otherwise."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{option} {p}: no such file; give a tab-separated file of lines {layout}")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{option} {p} is not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8") from None
    rows = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = [f.strip() for f in raw.rstrip("\r\n").split("\t")]
        if len(fields) != columns or not all(fields):
            got = f"{len(fields)} tab-separated columns" if len(fields) != columns else "an empty column"
            raise ConfigError(f"{option} {p} line {number}: expected {columns} tab-separated columns {layout}, got {got}: {raw!r}")
        rows.append((number, fields))
    return rows


def find_phrase(sentence: str, phrases) -> re.Match | None:
    """Where the longest of `phrases` that occurs in `sentence` as whole words (any case) is, or None
    (of two as long, the first in alphabetical order)."""
    for phrase in sorted(phrases, key=lambda p: (-len(p), p)):
        match = re.search(rf"(?<!\w){re.escape(phrase)}(?!\w)", sentence, flags=re.IGNORECASE)
        if match:
            return match
    return None


def replace_span(sentence: str, match: re.Match, phrase: str) -> str:
    """`sentence` with the `match`ed words replaced by `phrase`, in the sentence's casing: all upper
    or all lower when the sentence is, else as given."""
    if sentence.isupper():
        phrase = phrase.upper()
    elif sentence == sentence.lower():
        phrase = phrase.lower()
    return sentence[:match.start()] + phrase + sentence[match.end():]
