"""The ``dfd`` command line (CONTRACT.md §3): the command group and the exit codes.

Exit codes: 0 success; 2 bad input or usage, with one line on stderr naming the file or field;
1 an internal error. Progress goes to stderr, machine-readable output to stdout. Each command
lives in a module of its own in this package.
"""

from __future__ import annotations

import sys
import traceback

import click

from kernels.runtime import BackendUnavailable
from pipeline.cli.aif import aif
from pipeline.cli.backends import backends
from pipeline.cli.bench import bench
from pipeline.cli.demo import demo
from pipeline.cli.depth import depth
from pipeline.cli.evaluate import evaluate
from pipeline.cli.export import export
from pipeline.cli.ingest import ingest
from pipeline.cli.mesh import mesh
from pipeline.cli.register import register
from pipeline.cli.simulate import simulate
from pipeline.errors import InputError


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="dfd")
def cli() -> None:
    """Depth from defocus: focus stacks to depth maps and surfaces."""


for command in (ingest, depth, export, simulate, evaluate, demo, mesh, register, aif, backends,
                bench):
    cli.add_command(command)


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps errors to the contract's exit codes."""
    try:
        cli.main(args=argv, prog_name="dfd", standalone_mode=False)
        return 0
    except InputError as e:
        print(f"dfd: error: {e.where}: {e.message}", file=sys.stderr)
        return 2
    except BackendUnavailable as e:
        print(f"dfd: error: --backend: {e}", file=sys.stderr)
        return 2
    except click.exceptions.ClickException as e:
        print(f"dfd: error: {e.format_message().splitlines()[0]}", file=sys.stderr)
        return 2
    except click.exceptions.Abort:
        print("dfd: interrupted", file=sys.stderr)
        return 130
    except click.exceptions.Exit as e:
        return int(e.exit_code)
    except Exception:
        print("dfd: internal error (please report):", file=sys.stderr)
        traceback.print_exc()
        return 1


if __name__ == "__main__":
    sys.exit(main())
