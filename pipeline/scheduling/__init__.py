"""How a stage's per-pixel work runs: chunk-aligned tiles with halos, on Dask schedulers."""
