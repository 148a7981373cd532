"""The language tests of `modattn-data eval`: instructions a person wrote, and object synonyms.

Two tab-separated files, UTF-8; blank lines and lines starting with ``#`` are skipped:

* ``--instructions-file``: ``task<TAB>target<TAB>sentence`` per episode. ``task`` is one of
  TASK_NAMES; ``target`` names the object the sentence means, by its short name (OBJECT_NAMES:
  ``coke``) or its display name (`OBJECT_INFO` ``description``: ``Coke can (red)``, also without
  the part in brackets: ``Coke can``), case-insensitive; the sentence is free text and reaches the
  policy unchanged. Episode ``i`` plays line ``i`` (`file_episode`) in the layout of evaluation
  episode ``i`` of the seed (`draw_eval_episode(seed, i, ...)`).
* ``--synonyms``: ``object<TAB>synonym``, as many lines per object as it has synonyms. The
  generated instructions then name the target by one of its synonyms instead of the template's
  "<adjective> <noun>" phrase (`draw_eval_episode(..., synonyms=...)`); an object without a
  synonym keeps its template phrase.

`file_record` describes a file for the results (path, SHA-256 of its bytes, number of entries).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

from modattn_data.errors import ConfigError
from modattn_data.phrases import tsv_rows
from modattn_data.sim.objects import OBJECT_INFO, OBJECT_NAMES
from modattn_data.sim.tasks import TASK_NAMES

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class InstructionLine:
    task: str
    target: str  # short name (OBJECT_NAMES)
    sentence: str
    line: int  # 1-based line number in the file


def _object_aliases() -> dict[str, str]:
    """lower-case name -> short name: short names, display names, display names without brackets."""
    aliases = {}
    for name in OBJECT_NAMES:
        desc = OBJECT_INFO[name].description
        for alias in (name, desc, desc.split("(")[0]):
            aliases[" ".join(alias.lower().split())] = name
    return aliases


def valid_object_names() -> str:
    return ", ".join(f"{n} ({OBJECT_INFO[n].description})" for n in OBJECT_NAMES)


def resolve_object(name: str, where: str) -> str:
    """The short name of the object `name` names (see the module doc); `where` ("FILE line N")
    goes into the error."""
    short = _object_aliases().get(" ".join(name.lower().split()))
    if short is None:
        raise ConfigError(f"{where}: unknown object {name!r}; valid objects: {valid_object_names()}")
    return short


def read_instructions_file(path: str) -> list[InstructionLine]:
    """The episodes of an instructions file, in file order (see the module doc)."""
    layout = "task<TAB>target object<TAB>sentence"
    out = []
    for number, (task, target, sentence) in tsv_rows(path, "--instructions-file", 3, layout):
        where = f"--instructions-file {path} line {number}"
        if task not in TASK_NAMES:
            raise ConfigError(f"{where}: unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
        out.append(InstructionLine(task, resolve_object(target, where), sentence, number))
    if not out:
        raise ConfigError(f"--instructions-file {path} has no instruction lines ({layout}); add at least one")
    return out


def read_synonyms_file(path: str) -> dict[str, tuple[str, ...]]:
    """{short object name: its synonyms, in file order, duplicates dropped} for every object;
    warns (logging) for the objects the file gives no synonym, which keep their template phrase."""
    found: dict[str, list[str]] = {n: [] for n in OBJECT_NAMES}
    for number, (obj, synonym) in tsv_rows(path, "--synonyms", 2, "object<TAB>synonym"):
        name = resolve_object(obj, f"--synonyms {path} line {number}")
        if synonym not in found[name]:
            found[name].append(synonym)
    missing = [n for n, syns in found.items() if not syns]
    if len(missing) == len(OBJECT_NAMES):
        raise ConfigError(f"--synonyms {path} has no synonym lines (object<TAB>synonym); add at least one")
    if missing:
        logger.warning("--synonyms %s gives no synonym for %s: their instructions keep the template's name",
                       path, ", ".join(missing))
    return {n: tuple(s) for n, s in found.items()}


def file_record(path: str, entries: int) -> dict:
    """{path, sha256, entries} of an input file, for the results."""
    p = Path(path)
    return {"path": str(p.resolve()), "sha256": hashlib.sha256(p.read_bytes()).hexdigest(), "entries": entries}
