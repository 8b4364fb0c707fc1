"""``dfd export STORE --array NAME --out FILE``: one array to .npy, .tif or .png."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.errors import InputError


@click.command()
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--array", "name", default="depth", show_default=True)
@click.option("--out", type=click.Path(path_type=Path), required=True)
@click.option("--index", type=int, default=None, help="Plane of a 3-D array (e.g. a pair).")
def export(store: Path, name: str, out: Path, index: int | None) -> None:
    """Write one array to .npy, .tif or .png (depth PNGs get a colour map and legend)."""

    from pipeline.stages.export import check_export_path, write_array
    from pipeline.store.layout import (
        DEPTH_ARRAYS,
        PIXEL_ARRAYS,
        array_unit,
        open_store,
        read_array,
        require_array,
    )

    check_export_path(out, store)
    group = open_store(store)
    arr = require_array(group, name)
    data = read_array(group, name, Ellipsis if index is None else _plane(arr, index, name))
    leaf = name.split("/")[-1]
    depth_like = leaf in DEPTH_ARRAYS + PIXEL_ARRAYS + ("aif_index",)
    unit = array_unit(group, name)
    cmap = "turbo" if depth_like else (
        "magma" if leaf in ("confidence", "confidence_propagated") else None)
    write_array(data, out, leaf, unit, cmap)
    click.echo(f"export: {name} → {out}", err=True)


def _plane(arr: Any, index: int, name: str) -> int:
    if arr.ndim != 3:
        raise InputError("--index", f"{name} is {arr.ndim}-D; --index needs a 3-D array")
    if not 0 <= index < arr.shape[0]:
        raise InputError("--index", f"must be in [0, {arr.shape[0] - 1}]")
    return index
