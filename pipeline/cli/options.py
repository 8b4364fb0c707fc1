"""What the commands share: ``--config``/``--set`` and building the configuration from options."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any, TypeVar

import click

from pipeline.config import PipelineConfig, load_config

F = TypeVar("F", bound=Callable[..., Any])


def config_options(example: str) -> Callable[[F], F]:
    """``--config PRESET_OR_TOML`` and ``--set SECTION.KEY=VALUE`` (repeatable)."""
    def decorate(f: F) -> F:
        f = click.option("--set", "settings", multiple=True, metavar="SECTION.KEY=VALUE",
                         help=f"Override any config value, e.g. {example}.")(f)
        return click.option("--config", "config_file", default=None,
                            help="Pipeline preset or TOML file.")(f)
    return decorate


def cli_config(config_file: str | None, settings: tuple[str, ...],
               flagged: Iterable[tuple[str, str, str, Any]] = ()) -> PipelineConfig:
    """The configuration of one command: presets, ``--set``, then the options that were given.

    ``flagged``: ``(section, key, option, value)`` for each command-line option that maps to a
    config key; ``None`` values (options not given) leave the key alone. Errors name the option.
    """
    options: dict[str, dict[str, Any]] = {}
    flags: dict[tuple[str, str], str] = {}
    for section, key, flag, value in flagged:
        if value is not None:
            options.setdefault(section, {})[key] = value
            flags[section, key] = flag
    return load_config(config_file, settings, options, flags)
