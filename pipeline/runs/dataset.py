"""``dfd run DESCRIPTOR --out DIR``: reconstruct one dataset, redoing only what changed.

The output folder (CONTRACT §8):

- ``store.zarr``: the stack and every array the steps made;
- ``depth.png`` (colour map and legend), ``confidence.png``, ``aif.png``, ``surface.ply`` and
  its preview ``surface.png``, ``columns.png`` (Fig. 7, where there is a ground truth);
- ``export/``: the arrays of ``steps.export`` as files (``depth.tif``, ...);
- ``dump/``: the rendered dump, for a ``simulate`` recipe;
- ``metrics.json``: per step ``seconds``, ``peak_rss_mb``, its key and parameters; the depth
  method and its parameters; ``eval`` with the ``dfd eval`` fields where there is a truth;
  ``last_run``: what the latest invocation ran and skipped;
- ``run.log``: every invocation, with the stages' own progress lines.

A step runs when its key (:mod:`pipeline.runs.plan`) differs from the one recorded, or its
outputs are gone; ``force`` runs all. ``metrics.json`` is rewritten after each step, so an
interrupted run keeps what it finished. One run per folder at a time (a lock file), and the
stages' own per-store locks, make ``make -j datasets`` safe.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import numpy as np

from pipeline import __version__
from pipeline.errors import InputError
from pipeline.runs.descriptor import Descriptor, simulate_options
from pipeline.runs.memory import PeakMemory
from pipeline.runs.plan import (
    EXPORT_DIR,
    RunPlan,
    Step,
    open_output_store,
    plan_run,
    step_status,
    truth_files,
)

METRICS = "metrics.json"
LOG = "run.log"
LOCK = ".dfd-run.lock"
FORMAT = "dfd-run/1"
# What a step leaves behind when it drops out of the descriptor (its arrays go from the store:
# a stale `aif` would texture the mesh, a stale `registered` would feed depth).
STEP_ARRAYS = {"register": ("registered", "registered_color"), "aif": ("aif", "aif_index")}


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


class RunLog:
    """``run.log`` (appended) and one short console line per step on stderr."""

    def __init__(self, path: Path, name: str, quiet: bool, verbose: bool) -> None:
        self.name, self.quiet, self.verbose = name, quiet, verbose
        self.file: IO[str] = open(path, "a", encoding="utf-8")  # noqa: SIM115

    def say(self, text: str) -> None:
        self.file.write(f"{now()} {text}\n")
        self.file.flush()
        if not self.quiet:
            print(f"[{self.name}] {text}", file=sys.stderr, flush=True)

    @contextlib.contextmanager
    def capture(self) -> Iterator[None]:
        """The stages' stdout and stderr into the log (and the console with ``verbose``)."""
        tee = _Tee(self.file, sys.__stderr__ if self.verbose else None)
        with contextlib.redirect_stdout(tee), contextlib.redirect_stderr(tee):
            yield
        self.file.flush()

    def close(self) -> None:
        self.file.close()


class _Tee:
    def __init__(self, *streams: IO[str] | None) -> None:
        self.streams = [s for s in streams if s is not None]

    def write(self, text: str) -> int:
        for s in self.streams:
            s.write(text)
        return len(text)

    def flush(self) -> None:
        for s in self.streams:
            s.flush()

    def isatty(self) -> bool:
        return False


@contextlib.contextmanager
def folder_lock(out: Path) -> Iterator[None]:
    """One ``dfd run`` per output folder at a time (an advisory lock, released if killed)."""
    with open(out / LOCK, "w") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError(str(out), "another `dfd run` is writing this folder; wait for it "
                                       "or stop it") from None
        yield


def read_metrics(out: Path) -> dict[str, Any]:
    path = out / METRICS
    if not path.is_file():
        return {}
    try:
        metrics = json.loads(path.read_text())
    except (OSError, ValueError):  # unreadable, not JSON, not UTF-8
        return {}
    if not isinstance(metrics, dict) or metrics.get("format") != FORMAT:
        return {}
    # A hand-edited or damaged record counts as none, rather than crashing the report.
    for key in ("steps", "last_run"):
        if not isinstance(metrics.get(key, {}), dict):
            return {}
    if not all(isinstance(v, dict) for v in metrics.get("steps", {}).values()):
        return {}
    if not isinstance(metrics.get("eval"), dict | None):
        return {}
    return metrics


def is_run_folder(out: Path) -> bool:
    """Whether ``out`` is a folder a ``dfd run`` wrote (its lock, or its log and metrics)."""
    return (out / LOCK).is_file() or ((out / LOG).is_file() and (out / METRICS).is_file())


def check_run_folder(desc: Descriptor, out: Path, where: str = "--out") -> None:
    """``--out`` must be absent, an empty folder or a folder an earlier ``dfd run`` wrote;
    never a file, a symbolic link, a store, the dump (or a folder around or inside it), nor
    any other folder of the user's. Checked before anything is written."""
    if out.is_symlink():
        raise InputError(where, f"{out} is a symbolic link; give the real path of the run "
                                "folder")
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise InputError(where, f"{parent} is a file, not a folder"
                                + ("" if parent == out else f" (in {out})"))
    if desc.dump is not None:
        real, dump = out.resolve(), Path(desc.dump).resolve()
        if real == dump or real.is_relative_to(dump) or dump.is_relative_to(real):
            raise InputError(where, f"{out} is, holds or lies inside the dump {desc.dump}; "
                                    "write the run elsewhere (inputs are only read)")
    if not out.is_dir() or not any(out.iterdir()):
        return
    if (out / "zarr.json").exists():
        raise InputError(where, f"{out} is a store, not a run folder; give another folder")
    if not is_run_folder(out):
        raise InputError(where, f"{out} exists and is not a `dfd run` folder (no {LOG}, "
                                f"{METRICS}); give a new or empty folder")


def write_metrics(out: Path, metrics: dict[str, Any]) -> None:
    tmp = out / f".{METRICS}.partial"
    tmp.write_text(json.dumps(metrics, indent=2, default=_json_default) + "\n")
    os.replace(tmp, out / METRICS)


def _json_default(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, tuple):
        return list(x)
    raise TypeError(f"not JSON: {type(x).__name__}")


def _finite(x: Any) -> Any:
    """NaN and infinity as ``null`` (JSON has neither)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


# --- the steps ----------------------------------------------------------------------------

class StepContext:
    """What the step functions share: the plan, the log, and the metrics being written."""

    def __init__(self, plan: RunPlan, log: RunLog, metrics: dict[str, Any]) -> None:
        self.plan, self.log, self.metrics = plan, log, metrics

    @property
    def desc(self) -> Descriptor:
        return self.plan.descriptor

    @property
    def out(self) -> Path:
        return self.plan.out

    def wrap(self, step: str, error: InputError) -> InputError:
        if error.where.startswith(str(self.desc.path)):
            return error
        return InputError(f"{self.desc.path}: {step}: {error.where}", error.message)


def simulate_args(recipe: dict[str, Any]) -> list[str]:
    """A recipe as ``dfd simulate`` arguments."""
    options = simulate_options()
    args: list[str] = []
    for name, value in recipe.items():
        option = options[name]
        if option.is_flag:
            if value:
                args.append(option.opts[0])
            elif option.secondary_opts:
                args.append(option.secondary_opts[0])
        elif option.multiple:
            for v in value:
                args += [option.opts[0], str(v)]
        else:
            args.append(option.opts[0])
            args += [str(v) for v in value] if option.nargs > 1 else [str(value)]
    return args


def run_simulate(ctx: StepContext) -> dict[str, Any]:
    import click

    from pipeline.cli.simulate import simulate

    args = simulate_args(dict(ctx.desc.recipe or {}))
    try:
        simulate.main(args=[*args, "--out", str(ctx.plan.dump), "--overwrite", "-q"],
                      prog_name="dfd simulate", standalone_mode=False)
    except InputError as e:
        key = e.where.lstrip("-").replace("-", "_")
        raise InputError(ctx.desc.where(f"source.simulate.{key}"), e.message) from None
    except click.ClickException as e:
        raise InputError(ctx.desc.where("source.simulate"), e.format_message()) from None
    return {"dump": str(ctx.plan.dump), "args": args}


def run_ingest(ctx: StepContext) -> dict[str, Any]:
    from pipeline.runs.plan import merge_acquisition
    from pipeline.store.dump import open_dump
    from pipeline.store.ingest import ingest

    plan = ctx.plan
    manifest = plan.manifest
    if manifest is None:  # a rendered dump: merge now that it exists
        manifest, notes = merge_acquisition(open_dump(plan.dump), ctx.desc.acquisition,
                                            ctx.desc.where("acquisition"))
        plan.notes += notes
    for note in plan.notes:
        ctx.log.say(f"ingest: {note}")
    ingest(plan.dump, plan.store, overwrite=True, manifest=manifest)
    from pipeline.store.layout import open_store

    group = open_store(plan.store)
    frames = group["frames"]
    size = {"frames": list(frames.shape), "dtype": str(frames.dtype), "color": "color" in group,
            "megapixels": round(frames.shape[1] * frames.shape[2] / 1e6, 3),
            "bytes": int(frames.nbytes) * (4 if "color" in group else 1)}
    ctx.metrics["size"] = size
    ctx.metrics["depth_unit"] = group.attrs["dfd"]["depth_unit"]
    ctx.metrics["sweep"] = manifest.sweep_kind
    return {"size": size, "manifest_notes": plan.notes}


def run_register_step(ctx: StepContext) -> dict[str, Any]:
    from pipeline.stages.register import run_register

    summary = run_register(ctx.plan.store, ctx.plan.config)
    return {k: summary[k] for k in ("shape", "crop", "max_pair_residual")}


def run_depth_step(ctx: StepContext) -> dict[str, Any]:
    from pipeline.stages.depth import run_depth
    from pipeline.stages.export import write_array
    from pipeline.store.layout import open_store

    summary = run_depth(ctx.plan.store, ctx.plan.config)
    group = open_store(ctx.plan.store)
    made = dict(group["depth"].attrs["dfd"])
    depth = np.asarray(group["depth"][...])
    write_array(depth, ctx.out / "depth.png", "depth", made.get("depth_unit"), "turbo")
    write_array(np.asarray(group["confidence"][...]), ctx.out / "confidence.png",
                "confidence", None, "magma")
    finite = np.isfinite(depth)
    ctx.metrics.update(method=made["method"], backend=made["backend"],
                       parameters=made.get("parameters", {}), depth_unit=made.get("depth_unit"))
    return {"method": made["method"], "backend": made["backend"], "tiles": summary["tiles"],
            "shape": list(depth.shape), "estimated_fraction": round(float(finite.mean()), 4)}


def run_eval(ctx: StepContext) -> dict[str, Any]:
    from pipeline.stages.evaluate import depth_metrics, load_ground_truth, plot_column_profile
    from pipeline.store.layout import dfd_attrs, open_store

    group = open_store(ctx.plan.store)
    unit = dfd_attrs(group).get("depth_unit")
    truths = truth_files(ctx.desc, ctx.plan.dump)
    if not truths:
        ctx.log.say("eval: no ground truth beside the dump; nothing to score")
    scored = {}
    for array, path in truths.items():
        if array not in group:
            ctx.log.say(f"eval: the store has no {array!r} to score against {path.name}")
            continue
        arr = group[array]
        estimate = np.asarray(arr[...], np.float64)
        truth = load_ground_truth(path, estimate.shape, arr.attrs.get("dfd", {}).get("crop"))
        figures = {**depth_metrics(estimate, truth), "unit": unit if array == "depth" else "px",
                   "truth": str(path)}
        scored[array] = _finite(figures)
        if array == "depth":
            plot_column_profile(estimate, truth, unit, ctx.out / "columns.png",
                                title=f"{ctx.desc.name}: mean depth per column (cf. Fig. 7)")
    for array, figures in scored.items():
        ctx.metrics["eval" if array == "depth" else f"eval_{array}"] = figures
    return {"scored": sorted(scored)}


def run_aif_step(ctx: StepContext) -> dict[str, Any]:
    from pipeline.stages.aif import run_aif
    from pipeline.stages.export import write_array
    from pipeline.store.layout import open_store

    summary = run_aif(ctx.plan.store, ctx.plan.config)
    group = open_store(ctx.plan.store)
    write_array(np.asarray(group["aif"][...]), ctx.out / "aif.png", "aif", None, None)
    ctx.metrics["aif_method"] = summary["method"]
    return {"method": summary["method"], "shape": summary["shape"], "input": summary["input"]}


def run_mesh_step(ctx: StepContext) -> dict[str, Any]:
    from pipeline.surface.mesh import run_mesh

    summary = run_mesh(ctx.plan.store, ctx.out / "surface.ply", ctx.plan.config.mesh,
                       preview=ctx.out / "surface.png")
    return {k: summary.get(k) for k in ("kind", "mode", "vertices", "faces", "step", "units",
                                        "texture", "z_exaggeration")}


def run_export(ctx: StepContext) -> dict[str, Any]:
    from pipeline.stages.export import write_array
    from pipeline.store.layout import dfd_attrs, open_store, require_array

    group = open_store(ctx.plan.store)
    folder = ctx.out / EXPORT_DIR
    if folder.exists():
        shutil.rmtree(folder)  # files of an earlier export list go too
    written = []
    for name in ctx.desc.exports:
        array = Path(name).stem
        arr = require_array(group, array)
        unit = dfd_attrs(group).get("depth_unit") if array == "depth" else None
        cmap = {"depth": "turbo", "confidence": "magma"}.get(array)
        write_array(np.asarray(arr[...]), folder / name, array, unit, cmap)
        written.append(f"{EXPORT_DIR}/{name}")
    return {"files": written}


ACTIONS: dict[str, Callable[[StepContext], dict[str, Any]]] = {
    "simulate": run_simulate, "ingest": run_ingest, "register": run_register_step,
    "depth": run_depth_step, "eval": run_eval, "aif": run_aif_step, "mesh": run_mesh_step,
    "export": run_export,
}


# --- the run ------------------------------------------------------------------------------

def drop_stale(plan: RunPlan, metrics: dict[str, Any], log: RunLog) -> None:
    """Remove what steps that left the descriptor made, so no later step reads it."""
    steps = metrics.get("steps", {})
    for name in [n for n in steps if plan.step(n) is None]:
        entry = steps.pop(name)
        for f in entry.get("files", []):
            (plan.out / f).unlink(missing_ok=True)
        if name == "eval":
            for key in [k for k in metrics if k == "eval" or k.startswith("eval_")]:
                metrics.pop(key)
        if name == "aif":
            metrics.pop("aif_method", None)
        group = open_output_store(plan)
        stale = [a for a in STEP_ARRAYS.get(name, ()) if group is not None and a in group]
        if stale:
            from pipeline.store.layout import writing
            from pipeline.store.publish import withdraw

            with writing(plan.store, "dfd run"):
                withdraw(plan.store, stale)
        log.say(f"{name}: no longer a step; removed what it made")


def dry_run(desc: Descriptor, out: Path) -> list[tuple[str, str | None]]:
    """``(step, why it would run)`` for each step; ``None``: up to date."""
    check_run_folder(desc, Path(out))
    plan = plan_run(desc, out)
    recorded = read_metrics(out).get("steps", {})
    group = open_output_store(plan)
    return [(s.name, step_status(s, recorded.get(s.name, {}), out, group)) for s in plan.steps]


def _new_metrics(plan: RunPlan, previous: dict[str, Any]) -> dict[str, Any]:
    desc = plan.descriptor
    metrics = {k: v for k, v in previous.items() if k not in ("format", "last_run")}
    metrics.update({
        "format": FORMAT, "version": __version__, "name": desc.name,
        "description": desc.description, "descriptor": str(desc.path.resolve()),
        "source": ({"simulate": dict(desc.recipe)} if desc.recipe is not None
                   else {"dump": str(desc.dump)}),
        "steps_run": plan.names,
    })
    metrics.setdefault("steps", {})
    return metrics


def run_dataset(desc: Descriptor, out: str | Path, force: bool = False, quiet: bool = False,
                verbose: bool = False) -> dict[str, Any]:
    """Run the steps of ``desc`` into ``out`` that changed (all with ``force``)."""
    out = Path(out)
    check_run_folder(desc, out)
    plan = plan_run(desc, out)  # every descriptor error surfaces here, before any writing
    out.mkdir(parents=True, exist_ok=True)
    with folder_lock(out):
        log = RunLog(out / LOG, desc.name, quiet, verbose)
        try:
            return _run_locked(plan, force, log)
        finally:
            log.close()


def _run_locked(plan: RunPlan, force: bool, log: RunLog) -> dict[str, Any]:
    desc, out = plan.descriptor, plan.out
    log.file.write(f"\n== {now()} dfd run {desc.path} --out {out}"
                   f"{' --force' if force else ''} (dfd {__version__})\n")
    metrics = _new_metrics(plan, read_metrics(out))
    drop_stale(plan, metrics, log)
    ctx = StepContext(plan, log, metrics)
    started, wall = now(), time.perf_counter()
    ran: list[str] = []
    skipped: list[str] = []
    metrics["last_run"] = {"started": started, "forced": force, "status": "running",
                           "ran": ran, "skipped": skipped}
    for step in plan.steps:
        recorded = metrics["steps"].get(step.name, {})
        why = "forced" if force else step_status(step, recorded, out, open_output_store(plan))
        if why is None:
            skipped.append(step.name)
            continue
        log.say(f"{step.name}: running ({why})")
        summary = _run_step(ctx, step, metrics)
        ran.append(step.name)
        entry = metrics["steps"][step.name]
        log.say(f"{step.name}: {entry['seconds']:.1f} s, peak {entry['peak_rss_mb']:.0f} MiB"
                + _describe(step.name, summary))
        write_metrics(out, metrics)
    seconds = time.perf_counter() - wall
    metrics["last_run"].update(status="ok", finished=now(), seconds=round(seconds, 3))
    write_metrics(out, metrics)
    if ran:
        log.say(f"done in {seconds:.1f} s: ran {', '.join(ran)}"
                + (f"; unchanged: {', '.join(skipped)}" if skipped else ""))
    else:
        log.say(f"up to date, nothing to do ({', '.join(skipped)} unchanged)")
    return metrics


def _run_step(ctx: StepContext, step: Step, metrics: dict[str, Any]) -> dict[str, Any]:
    metrics["steps"].pop(step.name, None)  # a failed step leaves no key: it runs next time
    start = time.perf_counter()
    try:
        with PeakMemory() as peak, ctx.log.capture():
            summary = ACTIONS[step.name](ctx)
    except BaseException as e:
        error = ctx.wrap(step.name, e) if isinstance(e, InputError) else e
        metrics["last_run"].update(status="failed", failed_step=step.name, finished=now(),
                                   error=str(error) or type(error).__name__)
        write_metrics(ctx.out, metrics)
        ctx.log.say(f"{step.name}: failed: {error}")
        if error is e:
            raise
        raise error from None
    metrics["steps"][step.name] = {
        "seconds": round(time.perf_counter() - start, 3), "peak_rss_mb": peak.mb,
        "key": step.key, "computed": now(), "parameters": step.parameters,
        "files": list(step.files) if step.name != "export" else summary["files"],
        "summary": summary,
    }
    return summary


def _describe(step: str, summary: dict[str, Any]) -> str:
    if step == "depth":
        return f"; {summary['method']} on {summary['backend']}, " \
               f"{100 * summary['estimated_fraction']:.0f} % of pixels with an estimate"
    if step == "mesh":
        return f"; {summary['vertices']:,} vertices, {summary['faces']:,} triangles"
    if step == "ingest":
        n, h, w = summary["size"]["frames"]
        return f"; {n} × {h} × {w} {summary['size']['dtype']}"
    return ""
