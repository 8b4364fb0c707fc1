"""Presets shipped with dfd: ``optics/*.toml`` and ``pipeline/*.toml`` (package
``pipeline.configs``)."""
