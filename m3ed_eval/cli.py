"""Command-line interface: parses options and hands them to `pipeline`, `batch` and the readers.

No numerics live here. Errors become one line on stderr and an exit code (DESIGN.md section 9).
"""
from __future__ import annotations

import sys
import traceback

import click

from . import __version__
from .errors import InputError, RunFailed


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="apgame-eval")
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
@click.pass_context
def cli(ctx: click.Context, debug: bool, quiet: bool) -> None:
    """Offline evaluator of expected vs realized LiDAR information gain (M3ED, ROS bags)."""
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    ctx.obj["quiet"] = quiet


# --- info / synth commands (datasets): insert below this line ---


# --- run / batch commands (pipeline): insert below this line ---


# --- convert command (rosbag): insert below this line ---


def _debug_requested(argv: list[str]) -> bool:
    return "--debug" in argv


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the click group, map exceptions to exit codes."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    try:
        cli.main(args=argv, prog_name="apgame-eval", standalone_mode=False)
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except click.ClickException as exc:  # usage errors: click's own message, exit 2
        exc.show()
        sys.exit(2 if exc.exit_code in (None, 1, 2) else exc.exit_code)
    except click.exceptions.Abort:
        click.echo("apgame-eval: interrupted", err=True)
        sys.exit(130)
    except KeyboardInterrupt:
        click.echo("apgame-eval: interrupted", err=True)
        sys.exit(130)
    except (InputError, RunFailed) as exc:
        if debug:
            traceback.print_exc()
        click.echo(f"apgame-eval: error: {exc}", err=True)
        sys.exit(exc.exit_code)
    except Exception as exc:  # an unexpected failure: still one line unless --debug
        if debug:
            traceback.print_exc()
        click.echo(f"apgame-eval: internal error: {type(exc).__name__}: {exc} (rerun with --debug)", err=True)
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    main()
