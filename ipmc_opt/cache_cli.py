"""``ipmc cache``: where the compiled model lives, how big it is, and pruning or clearing it.

The cache itself is `ipmc_opt.compile`; this module only reports and removes.
Nothing here is needed for normal use: the cache keeps itself below
``$IPMC_CACHE_MAX_MB`` on its own.
"""

from __future__ import annotations

import argparse
import os
import time

from .errors import InputError, check_real

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``cache`` subcommand to the ``ipmc`` parser."""
    p = subparsers.add_parser(
        "cache", help="show, prune or clear the cache of compiled model code",
        description="The compiled model functions are kept in a per-user cache folder ($IPMC_CACHE_DIR overrides) "
                    "so a second process loads them in milliseconds. 'info' shows the folder, its size and limit; "
                    "'prune' removes least recently used entries; 'clear' removes all (the next run compiles again).")
    p.add_argument("action", choices=("info", "prune", "clear"), help="what to do")
    p.add_argument("--max-size", type=float, default=None, metavar="MB",
                   help="prune: keep at most this many megabytes (default: the limit, $IPMC_CACHE_MAX_MB or 1024)")
    p.add_argument("--older-than", type=float, default=None, metavar="DAYS",
                   help="prune: also remove entries not used for this many days")
    p.set_defaults(func=run)


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"


def _age(seconds: float) -> str:
    if seconds >= 86400.0:
        return f"{seconds / 86400.0:.1f} days"
    return f"{seconds / 3600.0:.1f} h" if seconds >= 3600.0 else f"{seconds / 60.0:.0f} min"


def run(args: argparse.Namespace) -> int:
    """Run ``ipmc cache``; return the exit status."""
    from . import compile as cmp

    folder = cmp.cache_dir()
    if args.action != "prune" and (args.max_size is not None or args.older_than is not None):
        raise InputError("--max-size and --older-than go with 'ipmc cache prune'")
    if args.action == "info":
        entries = cmp.cache_entries(folder)
        limit = cmp.cache_max_bytes()
        cc = cmp.find_compiler()
        jit_off = os.environ.get("IPMC_JIT", "").strip().lower() in ("0", "false", "no", "off")
        print(f"folder      : {folder}{'' if folder.exists() else ' (not created yet)'}")
        print(f"compiler    : {cc or 'none found (the model runs in CasADi virtual machine)'}"
              f"{'; IPMC_JIT=0 turns compiling off' if jit_off else ''}")
        print(f"entries     : {len(entries)}, {_mb(sum(e.size_bytes for e in entries))}"
              f" (limit {'none' if limit is None else _mb(limit)})")
        if entries:
            now = time.time()
            print(f"last used   : newest {_age(now - entries[-1].last_used)} ago, oldest {_age(now - entries[0].last_used)} ago")
        return 0
    if args.action == "clear":
        res = cmp.clear_cache(folder)
    else:
        max_bytes = None
        if args.max_size is not None:
            mb = check_real("--max-size", args.max_size, "MB")
            if mb < 0:
                raise InputError(f"--max-size {mb:g} MB is negative; give a size of at least 0")
            max_bytes = int(mb * 2**20)
        else:
            max_bytes = cmp.cache_max_bytes()
        older = None
        if args.older_than is not None:
            days = check_real("--older-than", args.older_than, "days")
            if days < 0:
                raise InputError(f"--older-than {days:g} days is negative; give an age of at least 0")
            older = days * 86400.0
        res = cmp.prune_cache(max_bytes=max_bytes, older_than_s=older, folder=folder)
    print(f"removed {res.removed} entries ({_mb(res.freed_bytes)} freed); {res.remaining} left, {_mb(res.remaining_bytes)}")
    return 0
