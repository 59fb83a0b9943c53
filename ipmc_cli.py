"""The ``ipmc`` command line: one entry point, one subcommand per use.

Each package contributes its subcommands through ``register(subparsers)``; a
subcommand's handler takes the parsed arguments and returns the exit status.
Bad input (`ValueError`, `OSError` on a named file) ends with status 2, a
numerical failure (`NumericalError`) with 1, anything unexpected with 3 -- each
with a one-line message, never a traceback unless ``--debug`` is given.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
import traceback

from ipmc_opt.errors import NumericalError, one_line as _one_line

__all__ = ["build_parser", "main"]

# Packages that contribute subcommands, in help order. A package whose CLI is not
# there yet is skipped, so the entry point works while the toolkit grows.
_CLI_MODULES = ("ipmc_opt.cli", "ipmc_opt.linear_cli", "identification.cli", "identification.batch_cli",
                "identification.html_report", "design.cli", "tuning.cli", "ipmc_opt.cache_cli")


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
    # consumed by main() wherever it stands; declared here for --help
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error (also IPMC_DEBUG=1)")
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
    _plain_help(parser)
    return parser


def _plain_help(parser: argparse.ArgumentParser) -> None:
    """Strip rST markup from every help text of ``parser`` and its subparsers (argparse prints them raw)."""
    from ipmc_opt.clihelp import plain

    parser.description = plain(parser.description)
    parser.epilog = plain(parser.epilog)
    for action in parser._actions:
        if action.help not in (None, argparse.SUPPRESS):
            action.help = plain(action.help)
        if isinstance(action, argparse._SubParsersAction):
            for choice in action._choices_actions:
                choice.help = plain(choice.help)
            for sub in set(action.choices.values()):
                _plain_help(sub)


def _debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """``--debug`` anywhere on the line (or IPMC_DEBUG=1); the arguments without it."""
    rest = [a for a in argv if a != "--debug"]
    env = os.environ.get("IPMC_DEBUG", "").strip().lower() not in ("", "0", "no", "false")
    return env or len(rest) != len(argv), rest


def _memory_message(exc: MemoryError) -> str:
    # NumPy's MemoryError says what it tried to allocate ("Unable to allocate 47.7 GiB for an array
    # with shape (80000, 80000) ..."); a bare MemoryError does not.
    text = str(exc).strip()
    asked = f" ({text})" if text else ""
    return (f"out of memory{asked}; the problem is too large for this machine - use shorter or fewer records, "
            "fewer segments or a coarser sampling")


def main(argv: list[str] | None = None) -> int:
    """Run the command line; return the exit status.

    Exit statuses: 0 success, 1 numerical failure or non-convergence, 2 bad
    input, 3 internal error (one line; ``--debug`` or ``IPMC_DEBUG=1`` prints
    the traceback), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM); an
    interrupted or terminated run writes no output.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
    """
    debug, argv = _debug_requested(list(sys.argv[1:] if argv is None else argv))
    previous = _on_sigterm(_raise_terminated)
    try:
        return _main(debug, argv)
    except _Terminated:
        print("ipmc: terminated", file=sys.stderr)
        return 143
    finally:
        _on_sigterm(previous)


class _Terminated(BaseException):
    """SIGTERM as an exception, so the output plan discards its staged files on the way out."""


def _raise_terminated(signum: int, frame: object) -> None:
    raise _Terminated()


def _on_sigterm(handler: object) -> object:
    """Install ``handler`` for SIGTERM (main thread only); return the previous one."""
    if handler is None or threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, handler)


def _main(debug: bool, argv: list[str]) -> int:
    try:
        parser = build_parser()
    except KeyboardInterrupt:
        print("ipmc: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a subcommand module that does not import is an internal error too
        if debug:
            traceback.print_exc()
        print(f"ipmc: internal error: {type(exc).__name__}: {_one_line(exc)} - rerun with --debug for the traceback",
              file=sys.stderr)
        return 3
    args = parser.parse_args(argv)
    name = f"ipmc {args.command}"

    def fail(status: int, message: str) -> int:
        if debug:
            traceback.print_exc()
        print(f"{name}: {message}", file=sys.stderr)
        return status

    try:
        try:
            status = args.func(args)
            return int(0 if status is None else status)
        except BaseException:
            # a failed command writes nothing: its staged outputs go now, not when its frames are collected
            from ipmc_opt.fileio import discard_uncommitted

            discard_uncommitted()
            raise
    except KeyboardInterrupt:
        print("ipmc: interrupted", file=sys.stderr)
        return 130
    except NumericalError as exc:
        return fail(1, f"numerical failure: {_one_line(exc)}")
    except (ValueError, OSError) as exc:  # InputError is a ValueError; OSError: a named file
        return fail(2, f"error: {_one_line(exc)}")
    except OverflowError as exc:
        # float(10**400) or exp() of a huge input value; the input is out of any physical range
        return fail(2, f"error: a number in the input is too large to compute with ({_one_line(exc)}); "
                       "check the units of the values")
    except RecursionError:
        return fail(2, "error: the input is nested too deeply to read; check the file's structure")
    except MemoryError as exc:
        return fail(3, f"error: {_memory_message(exc)}")
    except Exception as exc:  # the last line of defence: never a traceback by default
        return fail(3, f"internal error: {type(exc).__name__}: {_one_line(exc)} - rerun with --debug for the traceback")


if __name__ == "__main__":
    sys.exit(main())
