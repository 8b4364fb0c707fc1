"""Option parsing shared by the commands: ``--set`` overrides and the backend choice."""

from __future__ import annotations

import os
from typing import Any

from pipeline.errors import InputError


def parse_set(values: tuple[str, ...]) -> dict[str, Any]:
    """``--set geometric.window_radius=4`` → ``{"geometric": {"window_radius": 4}}``."""
    import tomllib

    out: dict[str, Any] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise InputError("--set", f"expected SECTION.KEY=VALUE, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out


def backend_name(cli_value: str | None, config: dict[str, Any]) -> str:
    """The one place a backend name is chosen: ``--backend``, then ``DFD_BACKEND``, then config.

    ``auto`` is resolved by the depth stage to the backend that starts, so stores record what
    ran.
    """
    return cli_value or os.environ.get("DFD_BACKEND") or config["depth"].get("backend", "auto")
