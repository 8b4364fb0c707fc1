"""Dataset descriptors, ``datasets/NAME.toml`` (CONTRACT.md §8), read and checked in one place.

A descriptor says, once, how one dataset is reconstructed::

    name = "pcb-7"
    description = "PCB macro focus stack, 7 frames"
    [source]
    dump = "../../shared/data/real/pcb-7"   # a dump folder or multi-page TIFF
    # simulate = { scene = "staircase", texture = "gravel", size = "640x480", frames = 13 }
    [acquisition]                            # merged into the manifest where the dump lacks them
    sweep = "stage"
    [steps]
    run = ["ingest", "register", "depth", "aif", "mesh"]
    [depth]                                  # any pipeline config section and key
    method = "dff"
    [truth]
    depth = "ground_truth_depth.npy"         # relative to the dump

Every other top-level table is a pipeline configuration section, read by the one strict loader
as a :class:`~pipeline.config.Layer` labelled with the descriptor's path, so a bad key or value
names the file and the key. Everything a run needs to know is checked here, before any work:
an unknown key or step, a missing source or truth, a bad override or simulate option.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import click

from pipeline.config import Layer, PipelineConfig, build_config, parse_set
from pipeline.config.loader import SECTIONS, default_layer, preset_layer, read_toml
from pipeline.errors import InputError
from pipeline.stages.export import SUFFIXES

# The steps a descriptor may run, in the order they run.
STEPS = ("ingest", "register", "depth", "aif", "mesh", "export")
NEEDS = {"register": "ingest", "depth": "ingest", "aif": "ingest", "mesh": "depth"}
DEFAULT_STEPS = ("ingest", "depth", "mesh")
DEFAULT_EXPORTS = ("depth.tif", "confidence.tif")
# Ground truths a dump may hold beside it (CONTRACT §7), by the store array they score.
TRUTH_FILES = {"depth": "ground_truth_depth.npy", "blur": "ground_truth_blur.npy",
               "disparity": "ground_truth_disparity.npy"}
TOP_KEYS = ("name", "description", "source", "acquisition", "steps", "truth")
SOURCE_KEYS = ("dump", "simulate")
STEP_KEYS = ("run", "preset", "export")
# `dfd simulate` options a recipe may not set: `dfd run` chooses them.
RUN_OWNED_OPTIONS = ("out", "overwrite", "quiet")


@dataclass(frozen=True)
class Descriptor:
    """A checked descriptor. ``dump`` is resolved (``None`` for a ``simulate`` recipe, whose
    dump ``dfd run`` renders into its output folder); ``recipe`` holds ``dfd simulate``
    options by their parameter names."""

    path: Path
    name: str
    description: str
    dump: Path | None
    recipe: Mapping[str, Any] | None
    acquisition: Mapping[str, Any]
    steps: tuple[str, ...]
    exports: tuple[str, ...]
    truth: Mapping[str, str]
    config: PipelineConfig
    text: str = field(repr=False, default="")

    def where(self, key: str) -> str:
        """How errors name a key of this descriptor: ``datasets/x.toml: steps.run``."""
        return f"{self.path}: {key}"


def _table(raw: Mapping[str, Any], key: str, path: Path) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise InputError(f"{path}: {key}", "must be a table")
    return value


def _known(table: Mapping[str, Any], known: Sequence[str], prefix: str, path: Path) -> None:
    for key in table:
        if key not in known:
            raise InputError(f"{path}: {prefix}{key}", f"unknown key (known: {', '.join(known)})")


def _string(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise InputError(where, f"must be a non-empty string, got {value!r}")
    return value


def resolve_source(path: Path, value: str, where: str) -> Path:
    """A source path relative to the descriptor's folder.

    The CONTRACT's own example names ``../shared/data/...`` as seen from the repository root,
    so a relative path that is not there is also tried from the current directory.
    """
    given = Path(os.path.expanduser(value))
    if given.is_absolute():
        candidates = [given]
    else:
        candidates = [path.parent / given, Path.cwd() / given]
    for candidate in candidates:
        if candidate.exists():
            return Path(os.path.normpath(candidate.absolute()))
    raise InputError(where, f"{value!r} not found (looked in {candidates[0].parent}"
                            + (f" and {candidates[1].parent})" if len(candidates) > 1 else ")"))


def simulate_options() -> dict[str, click.Option]:
    """The options of ``dfd simulate`` a recipe may use, by parameter name and by long option
    name (``focus`` and ``focus_mm`` both name ``--focus``).

    Read from the command itself, so an option added to ``dfd simulate`` (``--kind``, …) is a
    recipe key with no change here.
    """
    from pipeline.cli.simulate import simulate

    options: dict[str, click.Option] = {}
    for p in simulate.params:
        if isinstance(p, click.Option) and p.name and p.name not in RUN_OWNED_OPTIONS:
            options[p.name] = p
            for opt in p.opts:
                if opt.startswith("--"):
                    options.setdefault(opt[2:].replace("-", "_"), p)
    return options


def check_recipe(recipe: Any, where: str) -> dict[str, Any]:
    """A ``simulate`` recipe with every key a ``dfd simulate`` option and every value of its
    type (``frames = 13``, ``size = "640x480"``, ``color = true``)."""
    if not isinstance(recipe, dict):
        raise InputError(where, "must be a table of `dfd simulate` options")
    options = simulate_options()
    out = {}
    for key, value in recipe.items():
        name = key.replace("-", "_")
        if name not in options:
            raise InputError(f"{where}.{key}", "not an option of `dfd simulate` (known: "
                                               f"{', '.join(sorted(options))})")
        option = options[name]
        name = option.name or name
        try:
            if option.is_flag:
                if not isinstance(value, bool):
                    raise click.BadParameter(f"expected true or false, got {value!r}")
            elif option.multiple:
                if not isinstance(value, list):
                    raise click.BadParameter("expected a list (the option may be repeated)")
                value = [option.type.convert(v, option, None) for v in value]
            elif option.nargs > 1:
                if not isinstance(value, list) or len(value) != option.nargs:
                    raise click.BadParameter(f"expected a list of {option.nargs} values")
                value = [option.type.convert(v, option, None) for v in value]
            else:
                value = option.type.convert(value, option, None)
        except click.BadParameter as e:
            raise InputError(f"{where}.{key}", e.format_message()) from None
        out[name] = value
    return out


def _steps(table: Mapping[str, Any], path: Path) -> tuple[str, ...]:
    where = f"{path}: steps.run"
    run = table.get("run", list(DEFAULT_STEPS))
    if not isinstance(run, list) or not all(isinstance(s, str) for s in run):
        raise InputError(where, f"must be a list of step names, got {run!r}")
    for step in run:
        if step not in STEPS:
            raise InputError(where, f"unknown step {step!r} (known: {', '.join(STEPS)})")
    if len(set(run)) != len(run):
        raise InputError(where, "names a step twice")
    steps = run if "ingest" in run else ["ingest", *run]  # a run always starts from its source
    if steps != sorted(steps, key=STEPS.index):
        raise InputError(where, f"steps run in the order {', '.join(STEPS)}; got {run}")
    for step in steps:
        need = NEEDS.get(step)
        if need and need not in steps:
            raise InputError(where, f"{step!r} needs {need!r}")
    if "export" in steps and not {"depth", "aif", "register"} & set(steps):
        raise InputError(where, "'export' needs a step that makes an array to export")
    return tuple(steps)


def _exports(table: Mapping[str, Any], path: Path) -> tuple[str, ...]:
    where = f"{path}: steps.export"
    files = table.get("export", list(DEFAULT_EXPORTS))
    if not isinstance(files, list) or not files or not all(isinstance(f, str) for f in files):
        raise InputError(where, f"must be a list of file names like 'depth.tif', got {files!r}")
    for name in files:
        p = Path(name)
        if p.name != name or p.suffix.lower() not in SUFFIXES or not p.stem:
            raise InputError(where, f"{name!r}: expected ARRAY.SUFFIX with a suffix of "
                                    f"{', '.join(SUFFIXES)} (no folders)")
    return tuple(files)


def _preset_layers(table: Mapping[str, Any], path: Path) -> list[Layer]:
    if "preset" not in table:
        return []
    where = f"{path}: steps.preset"
    value = _string(table["preset"], where)
    local = path.parent / value
    return [preset_layer(str(local) if local.suffix == ".toml" else value, where)]


def _truth(table: Mapping[str, Any], path: Path) -> dict[str, str]:
    _known(table, tuple(TRUTH_FILES), "truth.", path)
    return {k: _string(v, f"{path}: truth.{k}") for k, v in table.items()}


def check_method(config: PipelineConfig, where: str) -> None:
    """``depth.method`` must name a registered method (or ``auto``)."""
    from pipeline.methods import METHODS

    method = config.depth.method
    if method != "auto" and method not in METHODS:
        raise InputError(where, f"unknown method {method!r} (known: auto, {', '.join(METHODS)})")


def load_descriptor(path: str | Path, settings: Sequence[str] = (),
                    environment: Mapping[str, str] | None = None) -> Descriptor:
    """Read and check ``path``; ``settings`` are ``--set`` overrides on top of it.

    The run's configuration is built from the layers: the defaults, ``steps.preset``, the
    descriptor's own sections, ``--set``, then ``DFD_BACKEND`` (as for every command).
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(str(path), "is a directory; give a descriptor file (NAME.toml)")
    if not path.is_file():
        raise InputError(str(path), "descriptor not found")
    raw = read_toml(path)
    for key in raw:
        if key not in TOP_KEYS and key not in SECTIONS:
            raise InputError(f"{path}: {key}", "unknown key (descriptor keys: "
                                               f"{', '.join(TOP_KEYS)}; config sections: "
                                               f"{', '.join(SECTIONS)})")
    name = _string(raw.get("name", path.stem), f"{path}: name")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise InputError(f"{path}: description", "must be a string")

    source = _table(raw, "source", path)
    _known(source, SOURCE_KEYS, "source.", path)
    given = [k for k in SOURCE_KEYS if k in source]
    if len(given) != 1:
        raise InputError(f"{path}: source", "give exactly one of dump (a folder or multi-page "
                                            "TIFF) and simulate (a `dfd simulate` recipe)")
    dump = recipe = None
    if "dump" in source:
        dump = resolve_source(path, _string(source["dump"], f"{path}: source.dump"),
                              f"{path}: source.dump")
    else:
        recipe = check_recipe(source["simulate"], f"{path}: source.simulate")

    acquisition = _table(raw, "acquisition", path)
    if "frames" in acquisition:
        raise InputError(f"{path}: acquisition.frames", "the frames come from the dump; "
                                                        "write an acquisition.json beside them")
    steps_table = _table(raw, "steps", path)
    _known(steps_table, STEP_KEYS, "steps.", path)
    steps, exports = _steps(steps_table, path), _exports(steps_table, path)
    truth = _truth(_table(raw, "truth", path), path)

    sections = {k: v for k, v in raw.items() if k in SECTIONS}
    layers = [default_layer(), *_preset_layers(steps_table, path), Layer(str(path), sections),
              parse_set(settings)]
    env = os.environ if environment is None else environment
    if env.get("DFD_BACKEND"):
        layers.append(Layer("DFD_BACKEND", {"depth": {"backend": env["DFD_BACKEND"]}}))
    config = build_config(layers)
    origin = next((la for la in reversed(layers) if "method" in la.values.get("depth", {})),
                  None)
    if origin is not None:
        check_method(config, origin.where("depth", "method"))
    return Descriptor(path=path, name=name, description=description, dump=dump, recipe=recipe,
                      acquisition=acquisition, steps=steps, exports=exports, truth=truth,
                      config=config, text=path.read_text())
