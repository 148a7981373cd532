"""Command-line parsing of the commands' dataclass configs, through draccus (as LeRobot does).

On top of draccus: `--some-option` is accepted for the field `some_option`, and a boolean field
given alone (`--resume`) means true, so the commands read like ordinary Unix tools.
"""

from __future__ import annotations

import dataclasses
import typing

import draccus


def _bool_fields(cls) -> set[str]:
    hints = typing.get_type_hints(cls)
    return {f.name for f in dataclasses.fields(cls) if hints.get(f.name) is bool}


def normalise_argv(cls, argv: list[str]) -> list[str]:
    names = {f.name for f in dataclasses.fields(cls)}
    bools = _bool_fields(cls)
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("--") and arg not in ("--help",):
            key, eq, value = arg[2:].partition("=")
            key = key.replace("-", "_")
            if key in bools and not eq:
                nxt = argv[i + 1] if i + 1 < len(argv) else None
                if nxt is not None and nxt.lower() in ("true", "false", "1", "0", "yes", "no"):
                    out.append(f"--{key}={nxt}")
                    i += 2
                    continue
                out.append(f"--{key}=true")
                i += 1
                continue
            if key in names and not eq and i + 1 < len(argv):
                # Gather list values: --cameras a b c
                values = []
                j = i + 1
                while j < len(argv) and not argv[j].startswith("--"):
                    values.append(argv[j])
                    j += 1
                if len(values) > 1:
                    out.append(f"--{key}=[{','.join(values)}]")
                elif values:
                    out.append(f"--{key}={values[0]}")
                else:
                    out.append(f"--{key}")
                i = j
                continue
            out.append(f"--{key}{eq}{value}")
        else:
            out.append(arg)
        i += 1
    return out


def parse_config(cls, argv: list[str] | None, prog: str | None = None):
    """Parse `argv` into an instance of the dataclass `cls`."""
    args = normalise_argv(cls, list(argv or []))
    return draccus.parse(config_class=cls, args=args, prog=prog) if prog else draccus.parse(config_class=cls, args=args)
