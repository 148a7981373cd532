"""The project's exceptions. Library code raises them; only the command line (`modattn_data.cli`)
turns them into a one-line message and an exit code."""

from __future__ import annotations


class ModAttnError(Exception):
    """Base of every error the project raises on purpose: its message says what is wrong and how
    to fix it."""


class ConfigError(ModAttnError, ValueError):
    """An option or an input file that cannot work (unknown robot, missing --root, ...)."""


class DatasetError(ModAttnError, ValueError):
    """A dataset that lacks what a step needs (a feature, a meta entry); says which command adds it."""
