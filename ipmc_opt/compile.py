"""Compiled CasADi functions with a persistent on-disk cache (``jit="auto"``).

`compiled` turns a CasADi `Function` into one backed by machine code: CasADi
generates C for the function, the system C compiler builds a shared library
in a per-user cache folder, and the function, linked to that library
(``jit_serialize="link"``), is serialised next to it. A later process deserialises it in
milliseconds instead of compiling again (a direct ``casadi.external`` load
would be as fast but loses the expression graph, and with it every
derivative; the deserialised function keeps it). The cache key is a hash of
the generated source, the compiler, its flags, the CasADi version and the
platform, so any change of the graph or the flags gets a new entry; each entry
carries a SHA-256 of its payload, so a damaged one is detected and rebuilt.

Whatever goes wrong on the compiled route (no compiler, a cache folder that
cannot be written, a failed compile, a library that does not load) the
function falls back to CasADi's virtual machine, which gives the same results
more slowly, and one line on stderr says why and how to mend it. It is never
an error.

Cache folder: ``$IPMC_CACHE_DIR`` when set, else the platform's per-user cache
location (``$XDG_CACHE_HOME/ipmc-opt`` or ``~/.cache/ipmc-opt`` on Linux,
``~/Library/Caches/ipmc-opt`` on macOS, ``%LOCALAPPDATA%\\ipmc-opt\\Cache`` on
Windows), the folders platformdirs would choose, in a subfolder ``jit``.
Compiler: ``$CC`` when set, else the first of ``cc``, ``gcc``, ``clang`` on the
``PATH``. ``IPMC_JIT=0`` turns compilation off for the whole process (as
``jit=False`` everywhere).

Concurrent processes filling the cache never see a partial entry: each
compiles in a private temporary folder inside the cache folder and renames the
finished entry into place (``os.replace`` is atomic), so the loser of a race simply replaces one
complete library with an identical one.

Size: every edit of the model's source makes new entries, so the cache is
kept below ``$IPMC_CACHE_MAX_MB`` (default `DEFAULT_CACHE_MAX_MB`): after
each new entry the least recently used ones are removed until it is back
under 80 % of the limit (a disk hit marks an entry as used). `cache_entries`,
`prune_cache` and `clear_cache` (and ``ipmc cache info|prune|clear``) do
the same by hand. Removing an entry that another process has loaded is
harmless: the library stays mapped there, and a process that meets a
missing entry rebuilds it.
"""

from __future__ import annotations

import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Literal, Union

import casadi as ca

__all__ = ["compiled", "compiled_recipe", "cache_dir", "find_compiler", "JitMode", "COMPILE_FLAGS", "check_jit",
           "last_compile_stats", "CacheEntry", "PruneResult", "cache_entries", "cache_max_bytes", "prune_cache",
           "clear_cache", "DEFAULT_CACHE_MAX_MB"]

#: Accepted values of every ``jit`` argument.
JitMode = Union[bool, Literal["auto"]]

#: Compiler flags. No -ffast-math or FMA contraction, so the compiled function rounds
#: exactly as CasADi's virtual machine does (the tests compare the two to rounding).
#: -O1: measured on the n = 10, 4-sub-step sensitivity step (60 000 instructions of
#: straight-line code), -O2 compiles 4.5x longer (72 s against 16 s on the loaded
#: 2-core machine) for 5 % faster evaluation; -O0 evaluates 2.3x slower.
COMPILE_FLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off")

_lock = threading.Lock()
#: Libraries loaded in this process, by cache key.
_loaded: dict[str, ca.Function] = {}
#: Reasons already reported on stderr (one line per reason and process).
_reported: set[str] = set()
#: Functions found by recipe in this process, by recipe key.
_by_recipe: dict[str, ca.Function] = {}
#: SHA-256 of source files named in recipes (read once per process).
_file_hashes: dict[str, str] = {}
#: Timing of the most recent `compiled` call (for benchmarks and tests).
_stats: dict[str, float | str] = {}


def check_jit(jit: object) -> JitMode:
    """Validate a ``jit`` argument: True, False or ``"auto"``.

    Parameters
    ----------
    jit : object
        The value given by the user.

    Returns
    -------
    bool or "auto"
        The value, with numpy booleans turned into ``bool``.

    Raises
    ------
    ValueError
        Any other value (an `ipmc_opt.InputError` when that module is present).
    """
    if isinstance(jit, str):
        if jit == "auto":
            return "auto"
    elif jit in (True, False):
        return bool(jit)
    from .errors import InputError

    raise InputError(f"jit = {jit!r}; use 'auto' (compile when a C compiler is found, the default), True or False")


def cache_dir() -> Path:
    """Folder of the compiled libraries (``$IPMC_CACHE_DIR`` or the per-user cache).

    Returns
    -------
    pathlib.Path
        The folder (not created here).
    """
    env = os.environ.get("IPMC_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local") / "ipmc-opt" / "Cache"
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches" / "ipmc-opt"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ipmc-opt"
    return base / "jit"


def find_compiler() -> str | None:
    """Path of the C compiler to use, or None when there is none.

    Returns
    -------
    str or None
        ``$CC`` (resolved on the ``PATH``) when set, else the first of
        ``cc``, ``gcc``, ``clang`` found.
    """
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def last_compile_stats() -> dict[str, float | str]:
    """Timing of the most recent `compiled` call in this process.

    Returns
    -------
    dict
        ``route`` (``"memory"``, ``"disk"``, ``"compiled"``, ``"vm"``),
        ``codegen_s``, ``compile_s``, ``load_s`` [s] and ``path``.
    """
    return dict(_stats)


def _fallback(reason: str, fn: ca.Function) -> ca.Function:
    """Report ``reason`` once per process on stderr and return the VM function."""
    _stats["route"] = "vm"
    with _lock:
        if reason not in _reported:
            _reported.add(reason)
            print(f"ipmc-opt: {reason}; using CasADi's virtual machine instead (same results, slower)",
                  file=sys.stderr, flush=True)
    return fn


#: First bytes of a cache entry; the rest of the line is the SHA-256 of the payload.
_MAGIC = b"ipmc-opt-jit 1 "


def _read_entry(path: Path) -> ca.Function | None:
    """The cached Function at ``path``, or None when it is missing, corrupt or does not load."""
    try:
        data = path.read_bytes()
    except OSError:
        return None
    head, sep, payload = data.partition(b"\n")
    # The checksum catches truncated or damaged entries before CasADi parses them.
    if not sep or not head.startswith(_MAGIC) or head[len(_MAGIC):].decode(errors="replace") != hashlib.sha256(payload).hexdigest():
        return None
    try:
        fn = ca.Function.deserialize(payload.decode())
    except Exception:  # noqa: BLE001 - any loader failure means "rebuild"
        return None
    try:
        os.utime(path)  # last use, for the least-recently-used pruning
    except OSError:
        pass  # a read-only cache is still a cache
    return fn


def _jit_build(fn: ca.Function, cc: str, workdir: str) -> ca.Function:
    """``fn`` rebuilt with CasADi's JIT, its library kept in ``workdir``.

    The rebuilt function keeps ``fn``'s expression graph, so CasADi still
    differentiates it symbolically (derivatives run in the virtual machine);
    only its own evaluation is machine code. Serialised with
    ``jit_serialize="link"``, it refers to the library in ``workdir``, which
    therefore stays in the cache as the entry's folder (a deserialised copy
    loads it in place and writes nothing else but a scratch source file that
    CasADi removes when the function is freed).
    """
    opts = {"jit": True, "compiler": "shell", "jit_serialize": "link", "jit_temp_suffix": True, "jit_cleanup": True,
            "jit_name": fn.name(),  # CasADi puts it in the "directory" below
            "jit_options": {"compiler": cc, "linker": cc, "flags": list(COMPILE_FLAGS), "verbose": False,
                            "directory": workdir + os.sep, "cleanup": False},
            # Derivative functions would otherwise inherit the JIT and compile (uncached)
            # graphs many times larger in every process that differentiates.
            "der_options": {"jit": False}}
    sym = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
    return ca.Function(fn.name(), sym, fn.call(sym), fn.name_in(), fn.name_out(), opts)


#: Below this many instructions ``jit="auto"`` keeps the virtual machine: a compile costs
#: about a second, and small graphs (an LTI plant and its controller) already evaluate in
#: microseconds there.
MIN_INSTRUCTIONS = 2000


def compiled(fn: ca.Function, jit: JitMode = "auto") -> ca.Function:
    """Return ``fn`` backed by a compiled, cached shared library.

    Parameters
    ----------
    fn : casadi.Function
        Any CasADi function that supports code generation (SX functions, and
        MX functions whose nodes all generate code).
    jit : {"auto", True, False}, optional
        ``"auto"`` (default) and True compile when a C compiler is found and
        fall back to ``fn`` with one line on stderr otherwise; False returns
        ``fn`` unchanged (CasADi's virtual machine). ``IPMC_JIT=0`` in the
        environment makes every call behave as False. With ``"auto"``, SX
        functions of fewer than `MIN_INSTRUCTIONS` instructions stay in the
        virtual machine (True compiles them too).

    Returns
    -------
    casadi.Function
        A function with the same name, inputs, outputs and sparsity as ``fn``
        and the same values to rounding; input and output names are kept,
        and it stays differentiable (its derivatives are built from ``fn``'s
        graph and run in the virtual machine).
    """
    jit = check_jit(jit)
    t0 = time.perf_counter()
    _stats.clear()
    _stats.update(route="vm", codegen_s=0.0, compile_s=0.0, load_s=0.0, path="")
    if _disabled(jit):
        return fn
    if jit == "auto" and fn.is_a("SXFunction") and fn.n_instructions() < MIN_INSTRUCTIONS:
        return fn
    name = fn.name()
    try:
        cg = ca.CodeGenerator(f"{name}.c")
        cg.add(fn)
        source = cg.dump()
    except Exception as exc:  # noqa: BLE001 - a graph without C code runs in the VM
        return _fallback(f"{name} cannot be generated as C ({str(exc).splitlines()[0][:120]})", fn)
    cc = find_compiler()
    key_text = "\n".join([source, str(cc and Path(cc).name), " ".join(COMPILE_FLAGS), ca.__version__,
                          platform.machine(), platform.system(), sys.platform])
    key = hashlib.sha256(key_text.encode()).hexdigest()[:32]
    _stats["codegen_s"] = time.perf_counter() - t0
    with _lock:
        hit = _loaded.get(key)
    if hit is not None:
        _stats["route"] = "memory"
        return hit
    folder = cache_dir()
    path = folder / f"{name}-{key}.casadi"
    t1 = time.perf_counter()
    hit = _read_entry(path)
    if hit is not None:
        _stats.update(route="disk", load_s=time.perf_counter() - t1, path=str(path))
        with _lock:
            _loaded[key] = hit
        return hit
    if cc is None:
        hint = f"CC={os.environ['CC']!r} is not on the PATH" if os.environ.get("CC") else "no C compiler (cc, gcc, clang) on the PATH"
        return _fallback(f"{hint}, so the model is not compiled (install one or set CC)", fn)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        # The entry's own folder: the library stays here, the serialised function points at it.
        workdir = tempfile.mkdtemp(prefix=f"{name}-{key}.", dir=folder)
    except OSError as exc:
        return _fallback(f"cannot write the compile cache {folder} ({exc.strerror or exc}; set IPMC_CACHE_DIR "
                         f"to a writable folder)", fn)
    done = False
    try:
        t2 = time.perf_counter()
        try:
            fast = _jit_build(fn, cc, workdir)
        except Exception as exc:  # noqa: BLE001 - a failed compile runs in the VM
            first = (str(exc).strip().splitlines() or ["no message"])[-1][:160]
            return _fallback(f"compiling {name} with {cc} failed ({first})", fn)
        _stats["compile_s"] = time.perf_counter() - t2
        for obj in Path(workdir).glob("*.o"):
            obj.unlink()
        payload = fast.serialize().encode()
        fd, tmp = tempfile.mkstemp(prefix=f".{name}-", dir=folder)
        with os.fdopen(fd, "wb") as fh:
            fh.write(_MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
        # Atomic: another process sees either no entry or a complete one.
        os.replace(tmp, path)
        done = True
    except OSError as exc:
        return _fallback(f"cannot write the compile cache {folder} ({exc.strerror or exc}; set IPMC_CACHE_DIR "
                         f"to a writable folder)", fn)
    finally:
        if not done:
            shutil.rmtree(workdir, ignore_errors=True)
    _stats.update(route="compiled", path=str(path))
    with _lock:
        _loaded[key] = fast
    _auto_prune(folder, keep=path)
    return fast


def _disabled(jit: JitMode) -> bool:
    return jit is False or os.environ.get("IPMC_JIT", "").strip().lower() in ("0", "false", "no", "off")


def compiled_recipe(recipe: Iterable[object], build: Callable[[], ca.Function], jit: JitMode = "auto",
                    sources: Iterable[str | os.PathLike] = ()) -> ca.Function:
    """`compiled` for a graph named by how it is built, skipping the build on a cache hit.

    Building a large SX graph in Python (and generating its C code, which
    `compiled` hashes) takes about a second per graph, which a process that
    finds the library in the cache should not pay. ``recipe`` (the builder's
    arguments) together with the SHA-256 of the ``sources`` files that build
    the graph, the CasADi version, compiler and flags names an alias file in
    the cache that points at the entry `compiled` wrote; when both exist the
    function is loaded without calling ``build``. Editing any source file
    changes the key, so a stale graph is never loaded.

    Parameters
    ----------
    recipe : iterable
        Values whose ``repr`` identifies the graph (name and builder arguments).
    build : callable
        Returns the VM function; called only on a cache miss.
    jit : {"auto", True, False}, optional
        As in `compiled`; False calls ``build`` and returns its result.
    sources : iterable of path-like, optional
        Python files whose contents determine the graph.

    Returns
    -------
    casadi.Function
        The compiled function (or the VM one on any fallback).
    """
    jit = check_jit(jit)
    if _disabled(jit):
        _stats.clear()
        _stats.update(route="vm", codegen_s=0.0, compile_s=0.0, load_s=0.0, path="")
        return build()
    parts = [repr(tuple(recipe)), ca.__version__, " ".join(COMPILE_FLAGS), str(find_compiler()), platform.machine(),
             sys.platform]
    for src in sources:
        src = str(src)
        if src not in _file_hashes:
            try:
                _file_hashes[src] = hashlib.sha256(Path(src).read_bytes()).hexdigest()
            except OSError:
                _file_hashes[src] = "unreadable"
        parts.append(_file_hashes[src])
    rkey = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]
    with _lock:
        hit = _by_recipe.get(rkey)
    if hit is not None:
        _stats.update(route="memory", codegen_s=0.0, compile_s=0.0, load_s=0.0, path="")
        return hit
    alias = cache_dir() / f"recipe-{rkey}.txt"
    t0 = time.perf_counter()
    try:
        target = alias.read_text(encoding="utf-8").strip()
    except OSError:
        target = ""
    if target and "/" not in target and "\\" not in target:
        fn = _read_entry(alias.parent / target)
        if fn is not None:
            _stats.update(route="disk", codegen_s=0.0, compile_s=0.0, load_s=time.perf_counter() - t0,
                          path=str(alias.parent / target))
            with _lock:
                _by_recipe[rkey] = fn
            return fn
    out = compiled(build(), jit)
    stats = dict(_stats)
    if stats.get("path"):
        try:
            fd, tmp = tempfile.mkstemp(prefix=".recipe-", dir=alias.parent)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(Path(str(stats["path"])).name + "\n")
            os.replace(tmp, alias)
        except OSError:
            pass  # without the alias the next process rebuilds the graph, then hits the entry
    if stats.get("route") != "vm":
        with _lock:
            _by_recipe[rkey] = out
    return out


# --------------------------------------------------------------------------- size


#: Default size limit of the cache folder [MB] (``IPMC_CACHE_MAX_MB`` overrides).
DEFAULT_CACHE_MAX_MB = 1024.0
#: A library folder without its entry is a compile in progress until it is this old [s].
_ORPHAN_AGE_S = 6 * 3600.0


@dataclass(frozen=True)
class CacheEntry:
    """One compiled function in the cache.

    Attributes
    ----------
    path : pathlib.Path
        The serialised function (``NAME-KEY.casadi``).
    folders : tuple of pathlib.Path
        Its library folders (normally one).
    aliases : tuple of pathlib.Path
        Recipe files that point at it.
    size_bytes : int
        Disk use of all of these [bytes].
    last_used : float
        Last load or write (POSIX time [s]).
    """

    path: Path
    folders: tuple[Path, ...]
    aliases: tuple[Path, ...]
    size_bytes: int
    last_used: float


@dataclass(frozen=True)
class PruneResult:
    """What `prune_cache` or `clear_cache` removed and left.

    Attributes
    ----------
    removed : int
        Entries removed.
    freed_bytes : int
        Disk space freed [bytes], orphans and dangling aliases included.
    remaining : int
        Entries left.
    remaining_bytes : int
        Disk use of the entries left [bytes].
    """

    removed: int
    freed_bytes: int
    remaining: int
    remaining_bytes: int


def cache_max_bytes() -> int | None:
    """The cache's size limit [bytes] from ``$IPMC_CACHE_MAX_MB``, or None for no limit.

    Returns
    -------
    int or None
        `DEFAULT_CACHE_MAX_MB` when the variable is unset or unreadable (one
        line on stderr then), None when it is ``0`` or ``none`` (never prune).
    """
    text = os.environ.get("IPMC_CACHE_MAX_MB", "").strip().lower()
    if not text:
        return int(DEFAULT_CACHE_MAX_MB * 2**20)
    if text in ("0", "none", "off", "inf"):
        return None
    try:
        mb = float(text)
    except ValueError:
        mb = float("nan")
    if not (mb > 0 and mb < 1e12):
        _report(f"IPMC_CACHE_MAX_MB = {text!r} is not a positive number of megabytes; "
                f"using {DEFAULT_CACHE_MAX_MB:g} MB (0 or 'none' turns pruning off)")
        return int(DEFAULT_CACHE_MAX_MB * 2**20)
    return int(mb * 2**20)


def _report(line: str) -> None:
    with _lock:
        if line in _reported:
            return
        _reported.add(line)
    print(f"ipmc-opt: {line}", file=sys.stderr, flush=True)


def _tree_size(path: Path) -> int:
    try:
        if path.is_dir() and not path.is_symlink():
            return sum(_tree_size(p) for p in path.iterdir())
        return path.lstat().st_size
    except OSError:
        return 0


def _mentions(payload: bytes, name: str) -> bool:
    """Whether a serialised function refers to the folder ``name``.

    CasADi's serialiser writes each byte as two letters, low nibble first;
    the plain text is tried as well in case a later version stops encoding.
    """
    raw = name.encode()
    encoded = "".join(chr(97 + (b & 15)) + chr(97 + (b >> 4)) for b in raw).encode()
    return raw in payload or encoded in payload


def _scan(folder: Path, orphan_age_s: float = _ORPHAN_AGE_S) -> tuple[list[CacheEntry], list[Path]]:
    """Entries of ``folder`` and removable leftovers (orphan folders, dangling aliases, stale temporaries).

    Folders and temporaries younger than ``orphan_age_s`` are left alone: they
    may belong to a compile running in another process.
    """
    try:
        names = sorted(os.listdir(folder))
    except OSError:
        return [], []
    now = time.time()
    entries_by_name: dict[str, Path] = {n: folder / n for n in names if n.endswith(".casadi") and not n.startswith(".")}
    aliases: dict[str, list[Path]] = {}
    junk: list[Path] = []
    for n in names:
        p = folder / n
        if n.startswith("recipe-") and n.endswith(".txt"):
            try:
                target = p.read_text(encoding="utf-8").strip()
            except OSError:
                target = ""
            if target in entries_by_name:
                aliases.setdefault(target, []).append(p)
            else:
                junk.append(p)
        elif n.startswith("."):  # a temporary of an interrupted write
            try:
                if now - p.lstat().st_mtime >= orphan_age_s:
                    junk.append(p)
            except OSError:
                pass
    entries: list[CacheEntry] = []
    claimed: set[str] = set()
    for n, p in entries_by_name.items():
        stem = n[: -len(".casadi")]
        folders = [folder / d for d in names if d.startswith(stem + ".") and d != n and (folder / d).is_dir()]
        if len(folders) > 1:  # two processes raced: keep the folder the entry links to
            try:
                payload = p.read_bytes()
            except OSError:
                payload = b""
            live = [f for f in folders if _mentions(payload, f.name)]
            if live:
                junk.extend(f for f in folders if f not in live)
                folders = live
        claimed.update(f.name for f in folders)
        try:
            last = p.stat().st_mtime
        except OSError:
            continue
        size = _tree_size(p) + sum(_tree_size(f) for f in folders) + sum(_tree_size(a) for a in aliases.get(n, ()))
        entries.append(CacheEntry(p, tuple(folders), tuple(aliases.get(n, ())), size, last))
    for n in names:
        p = folder / n
        if n in claimed or n.startswith(".") or n.endswith((".casadi", ".txt")) or not p.is_dir():
            continue
        try:
            if now - p.stat().st_mtime >= orphan_age_s:  # younger: a compile in progress
                junk.append(p)
        except OSError:
            pass
    return entries, junk


def cache_entries(folder: str | os.PathLike | None = None) -> list[CacheEntry]:
    """The compiled functions in the cache, least recently used first.

    Parameters
    ----------
    folder : path-like, optional
        The cache folder (default `cache_dir`).

    Returns
    -------
    list of CacheEntry
    """
    entries, _ = _scan(Path(folder) if folder is not None else cache_dir())
    return sorted(entries, key=lambda e: e.last_used)


def _remove(path: Path) -> int:
    size = _tree_size(path)
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        return 0
    except OSError:
        return 0  # e.g. a library another process holds open on Windows: left for next time
    return size


def _remove_entry(entry: CacheEntry) -> int:
    # The serialised function first: a reader then sees no entry rather than one without its library.
    freed = _remove(entry.path)
    for p in entry.aliases + entry.folders:
        freed += _remove(p)
    return freed


def prune_cache(max_bytes: int | None = None, older_than_s: float | None = None,
                folder: str | os.PathLike | None = None, keep: Iterable[str | os.PathLike] = (),
                _orphan_age_s: float = _ORPHAN_AGE_S) -> PruneResult:
    """Remove least recently used entries, leftovers of interrupted compiles and dangling aliases.

    Parameters
    ----------
    max_bytes : int, optional
        Remove the least recently used entries until the rest use at most
        this many bytes (default: no size target).
    older_than_s : float, optional
        Also remove every entry not used for this long [s].
    folder : path-like, optional
        The cache folder (default `cache_dir`).
    keep : iterable of path-like, optional
        Entries (``.casadi`` paths) never removed, e.g. the one just written.

    Returns
    -------
    PruneResult
    """
    if max_bytes is not None and not max_bytes >= 0:
        from .errors import InputError

        raise InputError(f"max_bytes = {max_bytes!r}; give a size of at least 0 bytes")
    if older_than_s is not None and not older_than_s >= 0:
        from .errors import InputError

        raise InputError(f"older_than_s = {older_than_s!r}; give an age of at least 0 s")
    entries, junk = _scan(Path(folder) if folder is not None else cache_dir(), _orphan_age_s)
    kept_paths = {os.path.abspath(k) for k in keep}
    freed = sum(_remove(p) for p in junk)
    entries.sort(key=lambda e: e.last_used)
    now = time.time()
    left: list[CacheEntry] = []
    removed = 0
    for e in entries:
        if older_than_s is not None and now - e.last_used > older_than_s and os.path.abspath(e.path) not in kept_paths:
            freed += _remove_entry(e)
            removed += 1
        else:
            left.append(e)
    total = sum(e.size_bytes for e in left)
    if max_bytes is not None:
        rest = []
        for e in left:  # oldest first
            if total > max_bytes and os.path.abspath(e.path) not in kept_paths:
                freed += _remove_entry(e)
                total -= e.size_bytes
                removed += 1
            else:
                rest.append(e)
        left = rest
    return PruneResult(removed, freed, len(left), sum(e.size_bytes for e in left))


def clear_cache(folder: str | os.PathLike | None = None) -> PruneResult:
    """Remove every compiled function from the cache (the next process compiles again).

    Leftovers of compiles are removed whatever their age; a process compiling
    at that moment loses its entry and compiles again next time (never an error).

    Parameters
    ----------
    folder : path-like, optional
        The cache folder (default `cache_dir`).

    Returns
    -------
    PruneResult
    """
    with _lock:
        _loaded.clear()
        _by_recipe.clear()
    return prune_cache(max_bytes=0, folder=folder, _orphan_age_s=0.0)


def _auto_prune(folder: Path, keep: Path) -> None:
    """Keep the cache under its limit after a new entry; never an error."""
    limit = cache_max_bytes()
    if limit is None:
        return
    try:
        entries, _ = _scan(folder)
        if sum(e.size_bytes for e in entries) > limit:
            # down to 80 %, so a steady stream of new entries does not prune on every compile
            prune_cache(max_bytes=int(0.8 * limit), folder=folder, keep=[keep])
    except Exception as exc:  # noqa: BLE001 - a cache that cannot be pruned still works
        _report(f"could not prune the compile cache {folder} ({exc})")
