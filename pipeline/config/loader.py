"""The one strict loader of the pipeline configuration, and the optics presets.

A configuration is built from layers, later ones winning key by key:

1. the shipped ``default`` preset (``configs/pipeline/default.toml``);
2. a user preset name or TOML file (``--config``);
3. ``--set SECTION.KEY=VALUE`` overrides;
4. for the command line, the ``DFD_BACKEND`` environment variable (``depth.backend``);
5. command-line options (``--k``, ``--backend``, ...), or a program's own overrides.

Every layer is checked for unknown sections and keys before anything is merged, and every value
is converted to its field's type; a bad one is an :class:`~pipeline.errors.InputError` that
names where it came from: ``my.toml: geometrik``, ``--set geometric.window_radius``,
``--k (depth.k)``. ``configs/`` ships as the package data ``pipeline.configs``, so presets are
found the same way in a checkout and in an installed wheel.
"""

from __future__ import annotations

import math
import os
import tomllib
import types
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from importlib.resources import files
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

from pipeline.config.sections import ConfigValueError, PipelineConfig, key_of
from pipeline.errors import InputError

CONFIG_DIR = Path(str(files("pipeline.configs")))
SECTIONS: dict[str, type] = {f.name: get_type_hints(PipelineConfig)[f.name]
                             for f in fields(PipelineConfig)}


@dataclass(frozen=True)
class Layer:
    """One source of configuration values: ``{section: {key: value}}``.

    ``label`` names the source in errors: a file path, ``--set``, or ``options``. ``flags``
    maps ``(section, key)`` to the command-line option that set it, for option layers.
    """

    label: str
    values: Mapping[str, Mapping[str, Any]]
    flags: Mapping[tuple[str, str], str] | None = None

    def where(self, section: str, key: str | None = None) -> str:
        name = section if key is None else f"{section}.{key}"
        if self.flags and key is not None and (section, key) in self.flags:
            return f"{self.flags[section, key]} ({name})"
        if self.label in ("--set", "DFD_BACKEND"):
            return f"{self.label} ({name})" if self.label == "DFD_BACKEND" else f"--set {name}"
        return f"{self.label}: {name}"


def _resolve(kind: str, name_or_path: str, option: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise InputError(str(path), "config file not found")
        return path
    preset = CONFIG_DIR / kind / f"{name_or_path}.toml"
    if not preset.is_file():
        known = ", ".join(sorted(p.stem for p in (CONFIG_DIR / kind).glob("*.toml")))
        raise InputError(option, f"no preset {name_or_path!r} (known: {known})")
    return preset


MAX_TOML_BYTES = 1 << 20  # a config, preset or descriptor is a few kB; /dev/zero is not one


def read_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_TOML_BYTES + 1)
    except IsADirectoryError:
        raise InputError(str(path), "is a directory, not a TOML file") from None
    except OSError as e:
        raise InputError(str(path), f"cannot read ({e.strerror})") from None
    if len(data) > MAX_TOML_BYTES:
        raise InputError(str(path), f"larger than {MAX_TOML_BYTES >> 20} MiB; not a TOML file")
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as e:
        raise InputError(str(path), f"not valid TOML (not UTF-8 text: byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(path), f"not valid TOML ({e})") from None


def load_optics_preset(name_or_path: str, option: str = "--optics") -> dict[str, Any]:
    """An optics preset: ``{"optics": {...}, "depth_range_mm": [...], ...}``."""
    return read_toml(_resolve("optics", name_or_path, option))


def preset_layer(name_or_path: str, option: str = "--config") -> Layer:
    """The layer of a pipeline preset name or TOML file."""
    path = _resolve("pipeline", name_or_path, option)
    return Layer(str(path), read_toml(path))


def parse_set(values: Sequence[str]) -> Layer:
    """``--set geometric.window_radius=4`` items as a layer (values parsed as TOML, else text)."""
    out: dict[str, dict[str, Any]] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        section, dot, leaf = key.strip().partition(".")
        if not sep or not dot or not section or not leaf or "." in leaf:
            raise InputError("--set", f"expected SECTION.KEY=VALUE, got {item!r}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out.setdefault(section, {})[leaf] = value
    return Layer("--set", out)


def _field_names(section_type: type) -> dict[str, str]:
    """TOML key → field name of a section."""
    return {key_of(section_type, f.name): f.name for f in fields(section_type)}


def _check_known(layer: Layer) -> None:
    if not isinstance(layer.values, Mapping):
        raise InputError(layer.label, "must be a table of sections")
    for section, table in layer.values.items():
        if section not in SECTIONS:
            raise InputError(layer.where(section), f"unknown section (known: "
                                                   f"{', '.join(SECTIONS)})")
        if not isinstance(table, Mapping):
            raise InputError(layer.where(section), "must be a table of keys")
        known = _field_names(SECTIONS[section])
        for key in table:
            if key not in known:
                raise InputError(layer.where(section, key), f"unknown key in [{section}]")


def _describe(hint: Any) -> str:
    if get_origin(hint) in (Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(hint) if a is not type(None))
    if get_origin(hint) is tuple:
        return "a list"
    return {int: "an integer", float: "a number", bool: "true or false",
            str: "a string"}.get(hint, str(hint))


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` as the field type ``hint`` (TOML ints are numbers; no other conversion)."""
    origin, args = get_origin(hint), get_args(hint)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, where)
            except InputError:
                continue
    elif origin is tuple:
        if isinstance(value, list | tuple):
            items = args[:1] * len(value) if len(args) == 2 and args[1] is Ellipsis else args
            if len(items) == len(value):
                return tuple(_coerce(v, a, f"{where}[{i}]")
                             for i, (v, a) in enumerate(zip(value, items, strict=True)))
    elif hint is bool:
        if isinstance(value, bool):
            return value
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool) \
                and math.isfinite(value):
            return float(value)
    elif hint is str:
        if isinstance(value, str):
            return value
    raise InputError(where, f"expected {_describe(hint)}, got {value!r}")


def _key_of_error(error: ValueError, section_type: type) -> str:
    """The TOML key a section's ``ValueError`` is about: a :class:`ConfigValueError` says it;
    a kernel's check names its field first ("window_radius must be ...")."""
    if isinstance(error, ConfigValueError):
        return error.key
    names = [f.name for f in fields(section_type)]
    first = str(error).split()[0] if str(error) else ""
    return key_of(section_type, first if first in names else names[0])


def build_config(layers: Sequence[Layer]) -> PipelineConfig:
    """The configuration of ``layers`` (later ones win), strictly checked."""
    for layer in layers:
        _check_known(layer)
    sections = {}
    sources: dict[tuple[str, str], str] = {}
    for section, section_type in SECTIONS.items():
        names = _field_names(section_type)
        hints = get_type_hints(section_type)
        values: dict[str, Any] = {}
        origin: dict[str, Layer] = {}
        for layer in layers:
            for key, value in layer.values.get(section, {}).items():
                if value is None:
                    continue
                values[names[key]] = _coerce(value, hints[names[key]], layer.where(section, key))
                origin[key] = layer
        try:
            sections[section] = section_type(**values)
        except ValueError as e:
            key = _key_of_error(e, section_type)
            where = origin[key].where(section, key) if key in origin else f"{section}.{key}"
            raise InputError(where, getattr(e, "message", str(e))) from None
        sources.update({(section, key): layer.where(section, key)
                        for key, layer in origin.items() if layer.label != DEFAULT_PRESET})
    config = PipelineConfig(**sections)
    object.__setattr__(config, "_sources", sources)  # read by PipelineConfig.source_of
    return config


DEFAULT_PRESET = str(CONFIG_DIR / "pipeline" / "default.toml")


def default_layer() -> Layer:
    return preset_layer("default")


def load_config(preset: str | None = None, settings: Sequence[str] = (),
                options: Mapping[str, Mapping[str, Any]] | None = None,
                flags: Mapping[tuple[str, str], str] | None = None) -> PipelineConfig:
    """The command line's configuration: defaults, ``--config``, ``--set``, ``DFD_BACKEND``,
    then options (``flags`` names the option of each ``(section, key)``)."""
    layers = [default_layer()]
    if preset:
        layers.append(preset_layer(preset))
    layers.append(parse_set(settings))
    if os.environ.get("DFD_BACKEND"):
        layers.append(Layer("DFD_BACKEND", {"depth": {"backend": os.environ["DFD_BACKEND"]}}))
    if options:
        layers.append(Layer("options", options, flags))
    return build_config(layers)


def load_pipeline_config(preset: str | None = None,
                         overrides: Mapping[str, Mapping[str, Any]] | None = None
                         ) -> PipelineConfig:
    """For programs: the defaults, an optional preset, then ``overrides`` (same rules)."""
    layers = [default_layer()] + ([preset_layer(preset)] if preset else [])
    return build_config(layers + [Layer("overrides", overrides or {})])


def config_dict(config: PipelineConfig) -> dict[str, dict[str, Any]]:
    """The configuration as TOML-like tables (keys as in the files; ``None`` left out)."""
    out = {}
    for section, section_type in SECTIONS.items():
        table = asdict(getattr(config, section))
        out[section] = {key_of(section_type, k): list(v) if isinstance(v, tuple) else v
                        for k, v in table.items() if v is not None}
    return out


def with_overrides(config: PipelineConfig, overrides: Mapping[str, Mapping[str, Any]]
                   ) -> PipelineConfig:
    """``config`` with some values changed, checked like any other layer."""
    return build_config([Layer("config", config_dict(config)), Layer("overrides", overrides)])
