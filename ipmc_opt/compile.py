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
from pathlib import Path
from typing import Callable, Iterable, Literal, Union

import casadi as ca

__all__ = ["compiled", "compiled_recipe", "cache_dir", "find_compiler", "JitMode", "COMPILE_FLAGS", "check_jit",
           "last_compile_stats"]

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
        return ca.Function.deserialize(payload.decode())
    except Exception:  # noqa: BLE001 - any loader failure means "rebuild"
        return None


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
