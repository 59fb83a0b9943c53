"""The ``ipmc`` command line: one entry point, one subcommand per use.

Each package contributes its subcommands through ``register(subparsers)``; a
subcommand's handler takes the parsed arguments and returns the exit status.
Bad input (`ValueError`, `OSError` on a named file) ends with status 2 and a
one-line message, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Packages that contribute subcommands, in help order. A package whose CLI is not
# there yet is skipped, so the entry point works while the toolkit grows.
_CLI_MODULES = ("ipmc_opt.cli", "ipmc_opt.linear_cli", "identification.cli", "identification.html_report", "design.cli", "tuning.cli")


def _version() -> str:
    """Installed version of the ipmc-opt distribution (pyproject.toml), or a note when not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ipmc-opt")
    except PackageNotFoundError:  # run from a source tree without `pip install -e .`
        return "(not installed: run pip install -e . in the repository)"


def build_parser() -> argparse.ArgumentParser:
    """Return the ``ipmc`` argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(prog="ipmc", description="IPMC actuator modelling, identification, design and tuning.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _CLI_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, OSError) as exc:
        print(f"ipmc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("ipmc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
