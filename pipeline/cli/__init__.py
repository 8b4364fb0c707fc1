"""The ``dfd`` command line: one module per command, the group and exit codes in ``app``."""

from pipeline.cli.app import main

__all__ = ["main"]
