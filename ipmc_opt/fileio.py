"""File primitives shared by every writer in the toolkit: atomic writes and the CSV table.

The CSV layout is the one of docs/data-formats.md: ``# key: value`` comment lines,
one header row whose names carry their unit after the last underscore, then
numbers. Readers live with the data layer (``identification.data``); writing
is here so that the model's own ``ipmc simulate`` and the data layer produce
the same files.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import stat
import tempfile
import weakref
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, NumericalError, parse_number

__all__ = ["COLUMNS", "OUTPUT_CHANNELS", "UNITS", "parse_column", "read_waveform_csv", "atomic_write",
           "write_text_atomic", "write_json_atomic", "one_line", "csv_table_text", "save_figure_atomic", "jsonable",
           "json_text", "JSONResultMixin", "JSON_SUFFIXES", "CSV_SUFFIXES", "FIGURE", "figure_suffixes", "OutputPlan"]

#: Canonical (SI) column name of each quantity.
COLUMNS = {"time": "time_s", "voltage": "voltage_V", "current": "current_A", "displacement": "displacement_m", "force": "force_N"}
#: Measured output channels, in the order files are written.
OUTPUT_CHANNELS = ("current_A", "displacement_m", "force_N")
#: Accepted unit suffixes and their factor to SI, per quantity.
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "current": {"A": 1.0, "mA": 1e-3, "uA": 1e-6},
    "displacement": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "force": {"N": 1.0, "mN": 1e-3, "uN": 1e-6},
}


def parse_column(name: str) -> tuple[str, str, float]:
    """Split a column name into quantity, unit and factor to SI.

    Parameters
    ----------
    name : str
        Column name such as ``"current_mA"``.

    Returns
    -------
    (quantity, unit, factor) : tuple
        e.g. ``("current", "mA", 1e-3)``; the canonical SI name is
        ``COLUMNS[quantity]``.

    Raises
    ------
    ipmc_opt.InputError
        Unknown quantity (``unknown column``) or unit (``unknown unit``);
        the message has no file name (callers add it).
    """
    quantity, sep, unit = name.strip().rpartition("_")
    if not sep:
        quantity, unit = name.strip(), ""
    quantity = quantity.lower()
    if quantity not in UNITS:
        raise InputError(f"unknown column {name!r}; allowed columns are time, voltage, current, displacement, force "
                         f"with a unit suffix (e.g. {', '.join(COLUMNS.values())})")
    unit = unit.replace("\u00b5", "u").replace("\u03bc", "u")
    if unit not in UNITS[quantity]:
        why = "has no unit suffix" if not unit else f"has unknown unit {unit!r}"
        raise InputError(f"unknown unit: column {name!r} {why}; allowed for {quantity}: {', '.join(UNITS[quantity])}")
    return quantity, unit, UNITS[quantity][unit]


def csv_header_and_rows(path: str | os.PathLike) -> tuple[int, list[str], list[tuple[int, str]]]:
    """Header and data lines of a CSV in the measured-data layout (``#`` lines and blank lines skipped).

    Parameters
    ----------
    path : str or PathLike
        The file.

    Returns
    -------
    (header_line, names, body) : tuple
        Line number of the header row, its stripped column names, and
        ``(line number, text)`` of every line after it, header included first.
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise InputError(f"{path}: file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot be read as UTF-8 text ({exc})") from None
    body = [(k + 1, ln) for k, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]
    if not body:
        raise InputError(f"{path}: file is empty (no header row)")
    header_line, header = body[0]
    return header_line, [h.strip() for h in header.split(",")], body


def read_waveform_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a drive waveform (``time_*`` and ``voltage_*`` columns) from a CSV file.

    The file is in the measured-data layout; other columns are ignored.
    Returns ``(t [s], voltage [V])``. Errors name the file and line.
    """
    path = Path(path)
    header_line, names, body = csv_header_and_rows(path)
    found = {}
    for j, name in enumerate(names):
        try:
            quantity, _, factor = parse_column(name)
        except InputError as exc:
            raise InputError(f"{path}, line {header_line}: {exc}") from None
        if quantity in found:
            raise InputError(f"{path}, line {header_line}: columns {names[found[quantity][0]]!r} and {name!r} are both "
                             f"{quantity}; keep one")
        found[quantity] = (j, factor)
    for need in ("time", "voltage"):
        if need not in found:
            raise InputError(f"{path}, line {header_line}: missing column {COLUMNS[need]!r} (a unit such as {need}_"
                             f"{list(UNITS[need])[-1]} is accepted)")
    t, v = [], []
    for line_no, ln in body[1:]:
        cells = ln.split(",")
        if len(cells) != len(names):
            raise InputError(f"{path}, line {line_no}: {len(cells)} values for {len(names)} columns")
        where = f"{path}, line {line_no}"
        j_t, j_v = found["time"][0], found["voltage"][0]
        t.append(parse_number(cells[j_t], names[j_t], where) * found["time"][1])
        v.append(parse_number(cells[j_v], names[j_v], where) * found["voltage"][1])
    if len(t) < 2:
        raise InputError(f"{path}: needs at least 2 samples, found {len(t)}")
    return np.array(t), np.array(v)


def read_json(path: str | os.PathLike, what: str = "file", label: str | None = None) -> Any:
    """Parse a JSON file, turning every way it can fail into one `InputError` that names the file.

    Parameters
    ----------
    path : path-like
        The file.
    what : str, optional
        What the file should be, for the messages ("parameter file", "result file", ...).
    label : str, optional
        How to name the file in messages (default: the path; e.g. ``"--yield FILE"``).

    Returns
    -------
    object
        The parsed value.

    Raises
    ------
    InputError
        Missing, a folder, unreadable, not UTF-8, not valid JSON (with its line) or nested
        too deeply to be one of the project's files.
    """
    name = str(path) if label is None else label
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{name}: {what} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"{name}: is a folder, not a {what}") from None
    except UnicodeDecodeError:
        raise InputError(f"{name}: not UTF-8 text; a {what} is JSON") from None
    except OSError as exc:
        raise InputError(f"{name}: cannot be read ({exc.strerror or exc})") from None
    return parse_json_text(text, name, what)


def parse_json_text(text: str, name: str, what: str = "file") -> Any:
    """`json.loads` with the errors of `read_json` (``name`` says where the text came from)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{name}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise InputError(f"{name}: nested too deeply to be a {what}") from None


def read_json_object(path: str | os.PathLike, what: str = "file", label: str | None = None) -> dict:
    """`read_json` for files whose top level must be a JSON object (all of the project's files).

    Parameters
    ----------
    path : path-like
        The file.
    what : str, optional
        What the file should be, for the messages.
    label : str, optional
        How to name the file in messages (default: the path).

    Returns
    -------
    dict

    Raises
    ------
    InputError
        As `read_json`, and when the top level is not an object.
    """
    data = read_json(path, what, label)
    if not isinstance(data, dict):
        raise InputError(f"{str(path) if label is None else label}: the top level must be an object "
                         f"({{...}}), not {type(data).__name__}; give a {what}")
    return data


def atomic_write(path: str | os.PathLike, write: Callable[[str], None], suffix: str = "") -> None:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then rename it over ``path``.

    A reader never sees a half-written file, and a failed write leaves any
    existing file untouched.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{target}: the folder {folder} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix + ".tmp", dir=folder)
    os.close(fd)
    try:
        write(tmp)
        # mkstemp creates the file private (0600); keep the mode of a file being replaced,
        # else give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, stat.S_IMODE(os.stat(target).st_mode) if target.is_file() else 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _write_utf8(tmp: str, text: str) -> None:
    with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write(path, lambda tmp: _write_utf8(tmp, text), Path(path).suffix)


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented strict JSON (`json_text`) to ``path`` atomically."""
    write_text_atomic(path, json_text(data))


def one_line(value: Any) -> str:
    """``value`` as text on a single line (for ``# key: value`` comments)."""
    return " ".join(str(value).splitlines())


def csv_table_text(columns: Mapping[str, np.ndarray], metadata: Iterable[tuple[str, Any]] = (),
                   comments: Iterable[str] = (), precision: int = 17) -> str:
    """CSV text in the docs/data-formats.md layout.

    Parameters
    ----------
    columns : mapping
        Column name (with unit suffix, e.g. ``time_s``) -> 1-D array, all of one length.
    metadata : iterable of (key, value)
        Written as ``# key: value`` lines; floats with full precision.
    comments : iterable of str
        Free comment lines written first (``# text``).
    precision : int
        Significant digits of the numbers; 17 (default) writes the shortest text
        that reads back to exactly the same float.
    """
    if not 1 <= int(precision) <= 17:
        raise InputError(f"precision = {precision!r} must be between 1 and 17 significant digits")
    lengths = {name: np.asarray(col).shape for name, col in columns.items()}
    if len(set(lengths.values())) != 1:
        raise InputError(f"columns differ in length: {lengths}")
    buf = io.StringIO()
    for c in comments:
        buf.write(f"# {one_line(c)}\n")
    for k, v in metadata:
        value = repr(float(v)) if isinstance(v, (float, np.floating)) else one_line(v)
        buf.write(f"# {one_line(k)}: {value}\n")
    buf.write(",".join(columns) + "\n")
    table = np.column_stack([np.asarray(c, dtype=float) for c in columns.values()])
    if int(precision) == 17:
        # shortest text that reads back to the same float (Python's repr)
        buf.write("\n".join(",".join(map(repr, row)) for row in table.tolist()) + "\n")
    else:
        np.savetxt(buf, table, fmt=f"%.{int(precision)}g", delimiter=",")
    return buf.getvalue()


def save_figure_atomic(fig: Any, path: str | os.PathLike, dpi: int = 120) -> None:
    """Save a matplotlib figure to ``path`` atomically; the format follows the extension (PNG default)."""
    suffix = Path(path).suffix or ".png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=suffix.lstrip(".")), suffix)


# ----------------------------------------------------------------------------------
# Strict JSON: one converter and one writer for every result file
# ----------------------------------------------------------------------------------
def jsonable(value: Any, path: str = "result") -> Any:
    """``value`` as plain JSON data (dict, list, str, int, float, bool, None), refusing non-finite numbers.

    NumPy arrays and scalars become lists and Python numbers, tuples and sets
    lists, paths strings, and objects with a ``to_dict()`` method their dict.

    Parameters
    ----------
    value : object
        The data.
    path : str
        Name of ``value`` in messages; nested keys are appended (``result.fit.nrmse``).

    Returns
    -------
    object
        Data that ``json.dumps(..., allow_nan=False)`` accepts.

    Raises
    ------
    ipmc_opt.errors.NumericalError
        A NaN or infinite number, naming its key path: a result holding one is not a result.
    TypeError
        A value of a type JSON cannot represent (a programming error).
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not np.isfinite(v):
            raise NumericalError(f"{path} = {v!r} is not finite; a result file never holds NaN or Inf")
        return v
    if isinstance(value, (complex, np.complexfloating)):
        raise TypeError(f"{path} = {value!r} is complex; JSON results hold real numbers only")
    if isinstance(value, Mapping):
        return {str(k): jsonable(v, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return [jsonable(v, f"{path}[{k}]") for k, v in enumerate(value.tolist())] if value.ndim else \
            jsonable(value.item(), path)
    if isinstance(value, (list, tuple, set, frozenset)):
        return [jsonable(v, f"{path}[{k}]") for k, v in enumerate(value)]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "to_dict") and callable(value.to_dict):
        return jsonable(value.to_dict(), path)
    raise TypeError(f"{path}: a {type(value).__name__} cannot be written as JSON")


def json_text(data: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``data`` (via `jsonable`, ``allow_nan=False``) with a final newline.

    Parameters
    ----------
    data : object
        The result data.
    indent : int or None
        Indentation (None for one line).

    Returns
    -------
    str
    """
    return json.dumps(jsonable(data), indent=indent, allow_nan=False) + "\n"


class JSONResultMixin:
    """``to_json(path=None, indent=2)`` for a result class that defines ``to_dict()``; strict JSON."""

    def to_json(self, path: str | os.PathLike | None = None, indent: int = 2) -> str:
        """Strict JSON text of ``to_dict()``; also written atomically to ``path`` when given.

        Parameters
        ----------
        path : path-like, optional
            File to write.
        indent : int
            Indentation.

        Returns
        -------
        str
        """
        if isinstance(path, int) and not isinstance(path, bool):
            # the older to_json(indent) of the tuners and cases: a number is an indent, not a file name
            import warnings

            warnings.warn("to_json(INDENT) is deprecated; write to_json(indent=INDENT) (the first argument is the path)",
                          DeprecationWarning, stacklevel=2)
            path, indent = None, path
        text = json_text(self.to_dict(), indent)  # type: ignore[attr-defined]
        if path is not None:
            write_text_atomic(path, text)
        return text


# ----------------------------------------------------------------------------------
# The output policy of every command
# ----------------------------------------------------------------------------------
#: Suffix sets of the usual kinds of output; "figure" means any format matplotlib writes.
JSON_SUFFIXES = (".json",)
CSV_SUFFIXES = (".csv",)
FIGURE = "figure"
_FIGURE_FALLBACK = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".eps", ".ps", ".tif", ".tiff", ".webp", ".pgf")


def figure_suffixes() -> tuple[str, ...]:
    """File suffixes matplotlib can write (``.png``, ``.pdf``, ...), without switching the backend."""
    try:
        from matplotlib.figure import Figure
    except ImportError:  # matplotlib is a dependency; keep the policy usable without it
        return _FIGURE_FALLBACK
    return tuple(sorted("." + k for k in Figure().canvas.get_supported_filetypes()))


class _Output:
    __slots__ = ("path", "option", "suffixes", "tmp", "created")

    def __init__(self, path: Path, option: str, suffixes: Any) -> None:
        self.path = path
        self.option = option
        self.suffixes = suffixes
        self.tmp: str | None = None
        self.created = False


def _remove_quietly(path: str | os.PathLike | None) -> None:
    if path is None:
        return
    try:
        os.unlink(path)
    except OSError:
        pass


#: Plans not yet committed or discarded. A command that fails is unwound by the entry point, which then
#: discards them (`discard_uncommitted`): the garbage collector alone may keep a failed command's frames,
#: and with them its staged files, alive for as long as the exception's traceback is referenced.
_OPEN_PLANS: "weakref.WeakSet[OutputPlan]" = weakref.WeakSet()


def discard_uncommitted() -> None:
    """Discard the staged files of every `OutputPlan` that was neither committed nor discarded."""
    for plan in list(_OPEN_PLANS):
        if not plan._committed:
            plan.discard()


class OutputPlan:
    """Every file a command writes: registered and checked before work, written together at the end.

    The policy (one for every command):

    - refuse an existing path without ``force``, a path that is an input or
      another output, a folder that is missing or not writable, a directory
      or special file, an unknown suffix -- all before any work starts;
    - stage each output in a hidden temporary file beside its target
      (`write`, `write_text`, `write_json`) and move them all into place only
      in `commit`; when the command fails before `commit` (or `discard`
      is called, or the plan is garbage collected) no output is written;
    - without ``force`` an output is claimed exclusively (a hard link, or
      ``O_EXCL``): if another run created the path meanwhile, `commit` fails
      and removes what this plan created, so two concurrent runs cannot both
      succeed; with ``force`` a replaced file keeps its permission bits.

    Parameters
    ----------
    force : bool
        Allow replacing existing files.

    Examples
    --------
    >>> plan = OutputPlan(force=False)                       # doctest: +SKIP
    >>> plan.add(args.out, "--out", JSON_SUFFIXES)           # doctest: +SKIP
    >>> plan.add(args.plot, "--plot", FIGURE)                # doctest: +SKIP
    >>> plan.check(inputs=args.data)                         # doctest: +SKIP
    >>> ...  # work; then plan.write_json(args.out, data); plan.write(args.plot, draw)
    >>> plan.commit()                                        # doctest: +SKIP
    """

    def __init__(self, force: bool = False) -> None:
        self.force = bool(force)
        self._outputs: dict[str, _Output] = {}
        self._checked = False
        self._committed = False
        self._finalizer = weakref.finalize(self, OutputPlan._cleanup, self._outputs)
        _OPEN_PLANS.add(self)

    # ---- registration and checks ------------------------------------------------------
    def add(self, path: str | os.PathLike | None, option: str = "--out", suffixes: Any = None) -> Path | None:
        """Register one output path (None is ignored, for an optional output).

        Parameters
        ----------
        path : path-like or None
            The output file.
        option : str
            The option that named it, for messages (``--out``, ``--plot``).
        suffixes : tuple of str, `FIGURE` or None
            Allowed suffixes (case-insensitive); None allows any.

        Returns
        -------
        pathlib.Path or None
        """
        if path is None:
            return None
        p = Path(path)
        if not str(path).strip():
            raise InputError(f"{option}: the file name is empty")
        key = os.path.realpath(p)
        if key in self._outputs:
            other = self._outputs[key]
            raise InputError(f"{option} {path}: is the same file as {other.option} {other.path}; give each output its own name")
        self._outputs[key] = _Output(p, option, suffixes)
        self._checked = False
        return p

    @property
    def paths(self) -> list[Path]:
        """The registered output paths, in registration order."""
        return [o.path for o in self._outputs.values()]

    def check(self, inputs: Iterable[str | os.PathLike | None] = ()) -> None:
        """Check every registered output before any work; raise `InputError` on the first problem.

        Parameters
        ----------
        inputs : iterable of path-like
            Files the command reads (None entries are skipped); no output may be one of them.
        """
        ins = [Path(p) for p in inputs if p is not None]
        in_keys = {os.path.realpath(p): p for p in ins}
        figure_formats: tuple[str, ...] | None = None
        for key, out in self._outputs.items():
            p, opt = out.path, out.option
            if key in in_keys or any(_same_file(p, q) for q in ins):
                raise InputError(f"{opt} {p}: is also an input of this command; writing it would destroy the input")
            allowed = out.suffixes
            if allowed == FIGURE:
                if figure_formats is None:
                    figure_formats = figure_suffixes()
                allowed = figure_formats
            if allowed is not None and p.suffix.lower() not in allowed:
                what = f"suffix {p.suffix!r}" if p.suffix else "no suffix"
                kind = "unknown image format" if out.suffixes == FIGURE else "unknown file type"
                raise InputError(f"{opt} {p}: {kind} ({what}); use one of {', '.join(allowed)}")
            folder = p.parent if str(p.parent) else Path(".")
            if not folder.is_dir():
                raise InputError(f"{opt} {p}: folder {folder} does not exist")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise InputError(f"{opt} {p}: folder {folder} is not writable")
            if p.is_dir():
                raise InputError(f"{opt} {p}: is a folder; give a file name")
            if os.path.lexists(p):
                if not self.force:
                    raise InputError(f"{opt} {p}: file exists; use --force to overwrite it")
                if p.exists() and not p.is_file():
                    raise InputError(f"{opt} {p}: is not a regular file; it cannot be replaced")
        self._checked = True

    # ---- staging ------------------------------------------------------------------
    def _entry(self, path: str | os.PathLike) -> _Output:
        out = self._outputs.get(os.path.realpath(Path(path)))
        if out is None:
            raise RuntimeError(f"output {path} was not registered with OutputPlan.add before the work started")
        if self._committed:
            raise RuntimeError("this OutputPlan was already committed")
        return out

    def write(self, path: str | os.PathLike, writer: Callable[[str], Any]) -> None:
        """Stage ``path``: call ``writer(tmp)`` on a temporary file that ends in the target's suffix.

        Parameters
        ----------
        path : path-like
            A registered output.
        writer : callable
            Writes the complete content to the path it is given (e.g. ``fig.savefig``).
        """
        out = self._entry(path)
        target = out.path
        folder = target.parent if str(target.parent) else Path(".")
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix or ".tmp", dir=folder)
        os.close(fd)
        try:
            writer(tmp)
            if not os.path.isfile(tmp):
                raise RuntimeError(f"the writer of {target} did not produce a file")
        except BaseException:
            _remove_quietly(tmp)
            raise
        _remove_quietly(out.tmp)
        out.tmp = tmp

    def write_text(self, path: str | os.PathLike, text: str) -> None:
        """Stage UTF-8 ``text`` for ``path``.

        Parameters
        ----------
        path : path-like
            A registered output.
        text : str
            The content.
        """
        self.write(path, lambda tmp: _write_utf8(tmp, text))

    def write_bytes(self, path: str | os.PathLike, content: bytes) -> None:
        """Stage binary ``content`` (an encoded figure, an ``.npz`` or ``.mat`` file) for ``path``.

        Parameters
        ----------
        path : path-like
            A registered output.
        content : bytes
            The complete file content.
        """
        def _write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                fh.write(content)
                fh.flush()
                os.fsync(fh.fileno())

        self.write(path, _write)

    def write_json(self, path: str | os.PathLike, data: Any) -> None:
        """Stage strict JSON of ``data`` (`json_text`) for ``path``; NaN raises `NumericalError`.

        Parameters
        ----------
        path : path-like
            A registered output.
        data : object
            The result data.
        """
        self.write_text(path, json_text(data))

    # ---- commit / discard -----------------------------------------------------------
    def commit(self) -> list[Path]:
        """Move every staged output into place; return the paths written.

        Registered outputs that were never staged are skipped (an optional
        figure a command decided not to draw). If any exclusive claim fails,
        the files this plan created are removed again and `InputError` is raised.

        Returns
        -------
        list of pathlib.Path
        """
        if not self._checked:
            self.check()
        staged = [o for o in self._outputs.values() if o.tmp is not None]
        umask = os.umask(0)
        os.umask(umask)
        try:
            for out in staged:
                mode = 0o666 & ~umask
                if self.force and os.path.isfile(out.path):
                    mode = stat.S_IMODE(os.stat(out.path).st_mode)
                os.chmod(out.tmp, mode)
            for out in staged:
                if self.force:
                    os.replace(out.tmp, out.path)
                    out.tmp = None
                else:
                    _claim(out)
                    out.created = True
                    _remove_quietly(out.tmp)
                    out.tmp = None
        except BaseException:
            for out in staged:
                if out.created:
                    _remove_quietly(out.path)
                    out.created = False
            self.discard()
            raise
        self._committed = True
        _OPEN_PLANS.discard(self)
        return [o.path for o in staged]

    def discard(self) -> None:
        """Remove every staged temporary file; nothing of this plan is written."""
        OutputPlan._cleanup(self._outputs)
        _OPEN_PLANS.discard(self)

    @staticmethod
    def _cleanup(outputs: dict[str, _Output]) -> None:
        for out in outputs.values():
            _remove_quietly(out.tmp)
            out.tmp = None

    def __enter__(self) -> "OutputPlan":
        return self

    def __exit__(self, *exc: Any) -> None:
        if not self._committed:
            self.discard()


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _claim(out: _Output) -> None:
    """Create ``out.path`` from its staged file without replacing anything (hard link, else O_EXCL copy)."""
    try:
        os.link(out.tmp, out.path)
        return
    except FileExistsError:
        raise InputError(f"{out.option} {out.path}: the file appeared while this command ran (another run?); "
                         "nothing was written - use --force to overwrite it") from None
    except OSError:
        pass  # a file system without hard links: exclusive creation and a copy
    try:
        fd = os.open(out.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, stat.S_IMODE(os.stat(out.tmp).st_mode))
    except FileExistsError:
        raise InputError(f"{out.option} {out.path}: the file appeared while this command ran (another run?); "
                         "nothing was written - use --force to overwrite it") from None
    try:
        with os.fdopen(fd, "wb") as dst, open(out.tmp, "rb") as src:
            shutil.copyfileobj(src, dst)
            dst.flush()
            os.fsync(dst.fileno())
    except BaseException:
        _remove_quietly(out.path)
        raise
