"""File primitives shared by every writer in the toolkit: atomic writes and the CSV table.

The CSV layout is the one of interfaces.md: ``# key: value`` comment lines,
one header row whose names carry their unit after the last underscore, then
numbers. Readers live with the data layer (``identification.data``); writing
is here so that the model's own ``ipmc simulate`` and the data layer produce
the same files.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError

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


def read_waveform_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a drive waveform (``time_*`` and ``voltage_*`` columns) from a CSV file.

    The file is in the measured-data layout; other columns are ignored.
    Returns ``(t [s], voltage [V])``. Errors name the file and line.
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
    names = [h.strip() for h in header.split(",")]
    found = {}
    for j, name in enumerate(names):
        try:
            quantity, _, factor = parse_column(name)
        except InputError as exc:
            raise InputError(f"{path}, line {header_line}: {exc}") from None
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
        try:
            t.append(float(cells[found["time"][0]]) * found["time"][1])
            v.append(float(cells[found["voltage"][0]]) * found["voltage"][1])
        except ValueError:
            raise InputError(f"{path}, line {line_no}: non-numeric value in {ln.strip()!r}") from None
    if len(t) < 2:
        raise InputError(f"{path}: needs at least 2 samples, found {len(t)}")
    return np.array(t), np.array(v)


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
        _give_default_mode(tmp)
        os.replace(tmp, target)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def _give_default_mode(tmp: str) -> None:
    # mkstemp creates the file private (0600); give it the mode a plain open() would.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())

    atomic_write(path, write, Path(path).suffix)


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def one_line(value: Any) -> str:
    """``value`` as text on a single line (for ``# key: value`` comments)."""
    return " ".join(str(value).splitlines())


def csv_table_text(columns: Mapping[str, np.ndarray], metadata: Iterable[tuple[str, Any]] = (),
                   comments: Iterable[str] = (), precision: int = 17) -> str:
    """CSV text in the interfaces.md layout.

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


def check_output_path(path: str | os.PathLike, force: bool, option: str = "--out") -> Path:
    """Check, before any work, that a command may write ``path``; return it.

    Parameters
    ----------
    path : str or path-like
        The output file.
    force : bool
        Whether an existing file may be replaced (``--force``).
    option : str, optional
        The option that named the file, for the message.

    Raises
    ------
    ipmc_opt.InputError
        The path is a folder, its folder does not exist, or it exists without ``force``.
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} {path}: is a folder; give a file name")
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{option} {path}: the folder {folder} does not exist")
    if p.exists() and not force:
        raise InputError(f"{option} {path}: file exists; use --force to overwrite it")
    return p


def write_outputs_atomic(payloads: Mapping[str | os.PathLike, bytes]) -> None:
    """Write several files all or nothing: every content is staged first, then renamed into place.

    A command that produces several outputs (a table, a figure, a model file)
    renders each to bytes and hands them here together, so a failure while
    staging leaves no output (and no existing file) changed.

    Parameters
    ----------
    payloads : mapping
        Target path -> file content (bytes).
    """
    staged: list[tuple[str, Path]] = []
    try:
        for path, content in payloads.items():
            target = Path(path)
            folder = target.parent if str(target.parent) else Path(".")
            if not folder.is_dir():
                raise InputError(f"{target}: the folder {folder} does not exist")
            fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix + ".tmp", dir=folder)
            staged.append((tmp, target))
            with os.fdopen(fd, "wb") as fh:
                fh.write(content)
                fh.flush()
                os.fsync(fh.fileno())
            _give_default_mode(tmp)
        for tmp, target in staged:
            os.replace(tmp, target)
    except BaseException:
        for tmp, _ in staged:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        raise
