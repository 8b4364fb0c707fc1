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
from pipeline.cli.fuse import fuse
from pipeline.cli.ingest import ingest
from pipeline.cli.mesh import mesh
from pipeline.cli.plan import plan
from pipeline.cli.register import register
from pipeline.cli.report import report
from pipeline.cli.run import run
from pipeline.cli.simulate import simulate
from pipeline.errors import InputError, environment_error


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="dfd")
def cli() -> None:
    """Depth from defocus: focus stacks to depth maps and surfaces."""


for command in (ingest, depth, export, simulate, evaluate, demo, mesh, register, aif, backends,
                bench, plan, fuse, run, report):
    cli.add_command(command)


def main(argv: list[str] | None = None) -> int:
    """Entry point: maps errors to the contract's exit codes."""
    try:
        cli.main(args=argv, prog_name="dfd", standalone_mode=False)
        return 0
    except InputError as e:
        error_line(f"{e.where}: {e.message}")
        return 2
    except BackendUnavailable as e:  # stages name the option; this is the fallback
        error_line(f"backend: {e}")
        return 2
    except OSError as e:
        known = environment_error(e)
        if known is None:
            report_internal_error(e)
            return 1
        error_line(f"{known.where}: {known.message}")
        return 2
    except click.exceptions.ClickException as e:
        error_line(e.format_message().splitlines()[0])
        return 2
    except click.exceptions.Abort:
        print("dfd: interrupted", file=sys.stderr)
        return 130
    except click.exceptions.Exit as e:
        return int(e.exit_code)
    except Exception as e:
        report_internal_error(e)
        return 1


def error_line(text: str) -> None:
    """One line on stderr, whatever the user typed: control characters are escaped."""
    line = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    print(f"dfd: error: {line}", file=sys.stderr)


def report_internal_error(e: BaseException) -> None:
    """Report a bug: the traceback, to be reported."""
    print("dfd: internal error (please report):", file=sys.stderr)
    traceback.print_exception(e)


if __name__ == "__main__":
    sys.exit(main())
