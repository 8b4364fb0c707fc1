"""The steps of one dataset run, each with the key of what it depends on.

:func:`plan_run` turns a :class:`~pipeline.runs.descriptor.Descriptor` into the ordered
:class:`Step` list that ``dfd run`` executes: ``simulate`` (for a recipe), ``ingest``, then the
descriptor's steps, with ``eval`` after ``depth`` where there is a ground truth. Each step's key
(:func:`~pipeline.runs.fingerprint.step_key`) hashes its parameters and the keys of the steps it
reads, so a change reaches exactly the steps downstream of it:

========  ==================================================  ===========================
step      parameters                                          reads
========  ==================================================  ===========================
simulate  the recipe                                          nothing
ingest    the bytes of every dump file, the merged manifest   simulate (for a recipe)
register  ``[register]``                                      ingest
depth     ``[depth]`` (input resolved) and the method tables  register if it runs, else ingest
eval      the ground truths (bytes, or the recipe's key)      depth
aif       ``[aif]``, ``[dff]``, the input                     register if it runs, else ingest
mesh      ``[mesh]``                                          depth, aif (its texture)
export    the file list                                       the arrays it writes
========  ==================================================  ===========================

``[schedule]`` is in no key: the tiled result equals the whole-image one (tested).
"""

from __future__ import annotations

import copy
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zarr

from pipeline.config import PipelineConfig, config_dict, with_overrides
from pipeline.errors import InputError
from pipeline.runs.descriptor import TRUTH_FILES, Descriptor
from pipeline.runs.fingerprint import digest, dump_files, file_digest, files_digest, step_key
from pipeline.store.dump import MANIFEST, Acquisition, open_dump
from pipeline.store.layout import TILE
from pipeline.store.manifest import Manifest, parse_manifest

STORE = "store.zarr"
RENDERED_DUMP = "dump"
EXPORT_DIR = "export"
DEPTH_SECTIONS = ("depth", "geometric", "mrf", "fusion", "calibration", "dff")


@dataclass
class Step:
    """One step: what its key covers, which steps it reads, and what it leaves behind."""

    name: str
    parameters: dict[str, Any]
    inputs: tuple[str, ...] = ()
    files: tuple[str, ...] = ()
    arrays: tuple[str, ...] = ()
    key: str = ""


@dataclass
class RunPlan:
    descriptor: Descriptor
    out: Path
    config: PipelineConfig
    dump: Path
    steps: list[Step]
    manifest: Manifest | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def store(self) -> Path:
        return self.out / STORE

    def step(self, name: str) -> Step | None:
        return next((s for s in self.steps if s.name == name), None)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.steps]


def _fill(base: dict[str, Any], extra: Mapping[str, Any], replace: bool, path: str,
          notes: list[str]) -> None:
    """Merge ``extra`` into ``base`` key by key (tables recursively)."""
    for key, value in extra.items():
        name = f"{path}{key}"
        if isinstance(value, Mapping) and isinstance(base.get(key), dict):
            _fill(base[key], value, replace, f"{name}.", notes)
        elif key not in base or replace:
            if base.get(key) != value:
                notes.append(f"acquisition.{name} = {json.dumps(value)} from the descriptor")
            base[key] = copy.deepcopy(value)
        elif base[key] != value:
            notes.append(f"acquisition.{name}: the dump's {json.dumps(base[key])} kept "
                         f"(the descriptor says {json.dumps(value)})")


def merge_acquisition(acq: Acquisition, extra: Mapping[str, Any], where: str
                      ) -> tuple[Manifest, list[str]]:
    """The dump's manifest with the descriptor's ``[acquisition]`` keys.

    A dump's ``acquisition.json`` keeps every key it states; the descriptor fills in the
    others. Without one, the manifest was derived (frame order, the z spacing of a TIFF's
    metadata) and the descriptor's keys replace what was guessed.
    """
    notes: list[str] = []
    own = acq.source / MANIFEST if acq.source.is_dir() else None
    if own is not None and own.is_file():
        base = json.loads(own.read_text())
        replace = False
    else:
        base = acq.manifest.to_json()
        replace = True
    _fill(base, extra, replace, "", notes)
    return parse_manifest(base, where), notes


def truth_folder(dump: Path) -> Path:
    """Ground truths lie beside the frames: in the dump folder, or beside a multi-page TIFF."""
    return dump if dump.is_dir() else dump.parent


def truth_files(desc: Descriptor, dump: Path) -> dict[str, Path]:
    """The ground truths a run scores against: the descriptor's ``[truth]``, else whichever
    of CONTRACT §7's files lie beside the dump. A named one that is missing is an error."""
    folder = truth_folder(dump)
    if desc.truth:
        out = {}
        for array, name in desc.truth.items():
            path = folder / name
            if not path.is_file():
                raise InputError(desc.where(f"truth.{array}"), f"{path} not found")
            out[array] = path
        return out
    return {a: folder / f for a, f in TRUTH_FILES.items() if (folder / f).is_file()}


def resolved_config(desc: Descriptor) -> PipelineConfig:
    """The descriptor's configuration with ``depth.input = "auto"`` made explicit: the
    registered frames when ``register`` is one of the steps, else the frames, whatever an
    earlier run left in the store."""
    if desc.config.depth.input != "auto":
        return desc.config
    chosen = "registered" if "register" in desc.steps else "frames"
    return with_overrides(desc.config, {"depth": {"input": chosen}})


def _source(desc: Descriptor, out: Path) -> tuple[Path, dict[str, Any], Manifest | None,
                                                  list[str]]:
    """The dump ingest reads, the ingest step's parameters, and the merged manifest."""
    if desc.recipe is not None:
        return out / RENDERED_DUMP, {"acquisition": dict(desc.acquisition), "tile": TILE}, \
            None, []
    assert desc.dump is not None
    try:
        acq = open_dump(desc.dump)
        manifest, notes = merge_acquisition(acq, desc.acquisition, desc.where("acquisition"))
    except InputError as e:
        if e.where.startswith(str(desc.path)):
            raise
        raise InputError(desc.where(f"source.dump: {e.where}"), e.message) from None
    files = files_digest(dump_files(acq), truth_folder(desc.dump))
    return desc.dump, {"files": files, "manifest": manifest.to_json(), "tile": TILE}, \
        manifest, notes


def plan_run(desc: Descriptor, out: Path) -> RunPlan:
    """Every step of ``desc`` in run order, with its key."""
    config = resolved_config(desc)
    tables = config_dict(config)
    dump, ingest_parameters, manifest, notes = _source(desc, out)
    steps = desc.steps
    recipe = desc.recipe is not None
    frames_step = "register" if "register" in steps else "ingest"
    plan: list[Step] = []
    if recipe:
        plan.append(Step("simulate", {"recipe": dict(desc.recipe or {})},
                         files=(f"{RENDERED_DUMP}/{MANIFEST}",)))
    plan.append(Step("ingest", ingest_parameters, ("simulate",) if recipe else ()))
    if "register" in steps:
        plan.append(Step("register", {"register": tables["register"]}, ("ingest",),
                         arrays=("registered",)))
    if "depth" in steps:
        plan.append(Step("depth", {s: tables[s] for s in DEPTH_SECTIONS}, (frames_step,),
                         files=("depth.png", "confidence.png"), arrays=("depth", "confidence")))
        truths = None if recipe else truth_files(desc, dump)
        if recipe:
            plan.append(Step("eval", {"truth": dict(desc.truth) or "beside the dump"},
                             ("depth", "simulate")))
        elif truths:
            plan.append(Step("eval", {"truth": {a: file_digest(p) for a, p in truths.items()}},
                             ("depth",)))
    if "aif" in steps:
        plan.append(Step("aif", {"aif": tables["aif"], "dff": tables["dff"],
                                 "input": config.aif.input or config.depth.input},
                         (frames_step,), files=("aif.png",), arrays=("aif",)))
    if "mesh" in steps:
        plan.append(Step("mesh", {"mesh": tables["mesh"]},
                         ("depth",) + (("aif",) if "aif" in steps else ()),
                         files=("surface.ply", "surface.png")))
    if "export" in steps:
        made = [s for s in ("register", "depth", "aif") if s in steps]
        plan.append(Step("export", {"files": list(desc.exports)}, tuple(made),
                         files=tuple(f"{EXPORT_DIR}/{f}" for f in desc.exports)))
    keys: dict[str, str] = {}
    for step in plan:
        step.key = step_key(step.name, step.parameters, [keys[i] for i in step.inputs])
        keys[step.name] = step.key
    return RunPlan(desc, out, config, dump, plan, manifest, notes)


def open_output_store(plan: RunPlan) -> zarr.Group | None:
    """The run's store if it is complete, else ``None``."""
    from pipeline.store.layout import open_store

    if not plan.store.exists():
        return None
    try:
        return open_store(plan.store)
    except InputError:
        return None


def step_status(step: Step, recorded: Mapping[str, Any], out: Path,
                group: zarr.Group | None) -> str | None:
    """Why ``step`` must run (``None``: it is up to date).

    ``recorded`` is the step's entry in the last ``metrics.json``.
    """
    if not recorded.get("key"):
        return "not run yet"
    if recorded["key"] != step.key:
        return "its inputs or parameters changed"
    if step.name == "ingest" and group is None:
        return "the store is missing"
    missing = [f for f in step.files if not (out / f).is_file()]
    missing += [f"{STORE}/{a}" for a in step.arrays if group is None or a not in group]
    if missing:
        return f"missing {', '.join(missing)}"
    return None


def descriptor_digest(desc: Descriptor) -> str:
    return digest(desc.text)
