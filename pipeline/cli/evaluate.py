"""``dfd eval STORE --gt FILE``: RMS (Eq. 39), MAE and valid fraction as JSON.

``--array blur`` (single images, CONTRACT §4) adds the blur-map errors of
:func:`kernels.defocus_map.metrics.blur_errors`: at the edges of ``blur_edges``, as shares of
the true σ range, and normalised as for the RTF data set.
"""

from __future__ import annotations

from pathlib import Path

import click

from pipeline.errors import InputError


@click.command(name="eval", short_help="Print RMS (Eq. 39), MAE and valid fraction as JSON.")
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--gt", type=click.Path(path_type=Path), required=True,
              help="Ground-truth depth (.npy).")
@click.option("--array", "name", default="depth", show_default=True)
@click.option("--plot", type=click.Path(path_type=Path), default=None,
              help="Write the Fig. 7 column plot to this PNG.")
def evaluate(store: Path, gt: Path, name: str, plot: Path | None) -> None:
    """Print RMS (Eq. 39), MAE and valid fraction as JSON."""
    import numpy as np

    from pipeline.stages.evaluate import (
        depth_metrics,
        json_metrics,
        load_ground_truth,
        plot_column_profile,
    )
    from pipeline.store.atomic import check_output_file
    from pipeline.store.layout import array_unit, open_store, read_array, require_array

    if plot is not None:
        check_output_file(plot, outside=store)
        if plot.resolve() == gt.resolve():
            raise InputError("--plot", f"{plot} is the ground truth --gt; write the plot "
                                       "elsewhere (inputs are only read)")
    group = open_store(store)
    arr = require_array(group, name)
    if arr.ndim != 2:
        raise InputError("--array", f"{name} is {arr.ndim}-D {tuple(arr.shape)}; eval scores "
                                    "one 2-D map (depth, blur, disparity, ...)")
    crop = arr.attrs.get("dfd", {}).get("crop")
    estimate = np.asarray(read_array(group, name), dtype=np.float64)
    truth = load_ground_truth(gt, estimate.shape, crop, what=name)
    metrics = depth_metrics(estimate, truth)
    metrics["unit"] = array_unit(group, name)
    if name.split("/")[-1] == "blur":
        from kernels.defocus_map.metrics import blur_errors

        sparse_name = name[: -len("blur")] + "blur_edges"
        sparse = np.asarray(group[sparse_name][...]) if sparse_name in group else None
        metrics.update(blur_errors(estimate, truth, sparse))
    if plot is not None:
        plot_column_profile(estimate, truth, metrics["unit"] or "no unit", plot)
    click.echo(json_metrics(metrics))
