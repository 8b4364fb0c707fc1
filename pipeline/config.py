"""TOML presets for optics and pipeline parameters; command-line options override them.

``configs/optics/NAME.toml`` holds an ``[optics]`` table (and optionally a ``depth_range_mm``);
``configs/pipeline/NAME.toml`` holds one table per stage. :func:`load_pipeline_config` merges,
in order: the built-in ``default`` preset, a user file or preset, then explicit overrides.
"""

from __future__ import annotations

import copy
import tomllib
from importlib.resources import files
from pathlib import Path
from typing import Any

from pipeline.errors import InputError

# configs/ ships as the package data ``pipeline.configs`` (setup.py): found in a checkout and in
# an installed wheel alike.
CONFIG_DIR = Path(str(files("pipeline.configs")))


def _resolve(kind: str, name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise InputError(str(path), "config file not found")
        return path
    preset = CONFIG_DIR / kind / f"{name_or_path}.toml"
    if not preset.is_file():
        known = ", ".join(sorted(p.stem for p in (CONFIG_DIR / kind).glob("*.toml")))
        raise InputError(f"--{kind}", f"no preset {name_or_path!r} (known: {known})")
    return preset


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(path), f"not valid TOML ({e})") from None
    except OSError as e:
        raise InputError(str(path), f"cannot read ({e.strerror})") from None


def load_optics_preset(name_or_path: str) -> dict[str, Any]:
    """An optics preset: ``{"optics": {...}, "depth_range_mm": [...], ...}``."""
    return read_toml(_resolve("optics", name_or_path))


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive merge; ``None`` values in ``override`` leave ``base`` alone."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if value is None:
            continue
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def load_pipeline_config(
    name_or_path: str | None = None, overrides: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The default preset, then ``name_or_path`` (a preset name or a TOML file), then overrides."""
    config = read_toml(_resolve("pipeline", "default"))
    if name_or_path:
        config = merge(config, read_toml(_resolve("pipeline", name_or_path)))
    return merge(config, overrides or {})
