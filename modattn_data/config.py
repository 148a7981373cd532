"""Command-line parsing of the commands' dataclass configs, through draccus (as LeRobot does).

Every `modattn-data` command describes its options as a dataclass whose ``validate()`` checks them
(raising `ConfigError` with what is wrong and how to fix it) and parses its ``argv`` with
`parse_config`. On top of draccus:

* ``--some-option`` is accepted for the field ``some_option``;
* a boolean field given alone (``--resume``) means true;
* a list field takes space-separated values (``--cameras a b``, ``--episodes 3``);
* a value draccus cannot decode (``--episodes x``) is a `ConfigError` naming the option.

Unknown options and ``--help`` behave as in argparse (usage on stderr and exit 2; help and exit 0).
"""

from __future__ import annotations

import dataclasses
import types
import typing

import draccus
from draccus.utils import DecodingError, ParsingError

from modattn_data.errors import ConfigError


def _field_types(cls) -> dict[str, object]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name) for f in dataclasses.fields(cls)}


def _is_list(tp) -> bool:
    """list[...] / tuple[...] (optionally `| None`)."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return any(_is_list(a) for a in typing.get_args(tp) if a is not type(None))
    return typing.get_origin(tp) in (list, tuple) or tp in (list, tuple)


def normalise_argv(cls, argv: list[str]) -> list[str]:
    """Rewrite Unix-style options into draccus's ``--field=value`` form for the dataclass `cls`."""
    fields = _field_types(cls)
    bools = {name for name, tp in fields.items() if tp is bool}
    lists = {name for name, tp in fields.items() if _is_list(tp)}
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if not arg.startswith("--") or arg == "--help":
            out.append(arg)
            i += 1
            continue
        key, eq, value = arg[2:].partition("=")
        key = key.replace("-", "_")
        if key in bools and not eq:
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if nxt is not None and nxt.lower() in ("true", "false", "1", "0", "yes", "no"):
                out.append(f"--{key}={nxt}")
                i += 2
            else:
                out.append(f"--{key}=true")
                i += 1
            continue
        if key in fields and not eq:
            values = []
            j = i + 1
            while j < len(argv) and not argv[j].startswith("--"):
                values.append(argv[j])
                j += 1
            if key in lists and values:
                out.append(f"--{key}=[{','.join(values)}]")
            elif len(values) > 1:
                raise ConfigError(f"--{key.replace('_', '-')} takes one value, got {len(values)}: {' '.join(values)}")
            elif values:
                out.append(f"--{key}={values[0]}")
            else:
                out.append(f"--{key}")  # draccus/argparse reports the missing value
            i = j
            continue
        out.append(f"--{key}{eq}{value}")
        i += 1
    return out


def parse_config(cls, argv: list[str] | None, prog: str | None = None):
    """Parse `argv` into an instance of the dataclass `cls` (validation is the caller's: `cfg.validate()`)."""
    args = normalise_argv(cls, list(argv or []))
    try:
        return draccus.parse(config_class=cls, args=args, prog=prog) if prog else draccus.parse(config_class=cls, args=args)
    except (DecodingError, ParsingError) as e:
        raise ConfigError(f"cannot read the options: {e}".strip()) from None
