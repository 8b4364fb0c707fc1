"""``dfd ingest DUMP STORE``: an acquisition dump into a zarr store (CONTRACT §3)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command()
@click.argument("dump", type=click.Path(path_type=Path))
@click.argument("store", type=click.Path(path_type=Path))
@click.option("--overwrite", is_flag=True,
              help="Replace an existing store (only a dfd store; never the dump).")
@click.option("--tile", default=512, show_default=True, help="y/x chunk size of the store.")
@click.option("--watch", is_flag=True,
              help="Follow an acquisition in progress until the manifest's frames are all in.")
@click.option("--settle", type=float, default=1.0, show_default=True,
              help="--watch: seconds a file's size must stay unchanged to count as arrived.")
@click.option("--timeout", type=float, default=None,
              help="--watch: give up after this many seconds without a new frame.")
@click.option("--allow-outside-dump", is_flag=True,
              help="Accept manifest frames outside the dump folder (../, absolute, symlinks).")
@click.option("-q", "--quiet", is_flag=True)
def ingest(dump: Path, store: Path, overwrite: bool, tile: int, watch: bool, settle: float,
           timeout: float | None, allow_outside_dump: bool, quiet: bool) -> None:
    """Write an acquisition dump (folder or multi-page TIFF) into a zarr store."""
    from pipeline.store.ingest import ingest as run
    from pipeline.store.ingest import ingest_watch

    if watch:
        ingest_watch(dump, store, overwrite=overwrite, tile=tile, settle=settle,
                     timeout=timeout, quiet=quiet, allow_outside_dump=allow_outside_dump)
    else:
        run(dump, store, overwrite=overwrite, tile=tile, quiet=quiet,
            allow_outside_dump=allow_outside_dump)
    if not quiet:
        click.echo(f"ingest: wrote {store}", err=True)
