"""Acquisition dumps in, zarr stores out: dump reading, the manifest, ingest, the store layout."""
