"""Measured-data layer: one experiment per file, read from CSV, HDF5 or MATLAB.

The file format is the one of docs/data-formats.md: leading ``# key: value`` comment
lines carry the metadata (strip geometry with unit-suffixed keys such as
``length_m`` or ``length_mm``, a free-text ``sample``), then one header row
whose column names carry their unit after the last underscore (``time_s``,
``voltage_mV``, ``current_uA``, ``displacement_um``, ``force_mN``, ...), then
the numbers. Everything is converted to SI on reading; an `Experiment` always
holds SI values under the canonical names ``current_A``, ``displacement_m``,
``force_N``.

HDF5 files hold one dataset per column (same names) at the root and the
metadata as root attributes; MATLAB files hold one variable per column and per
metadata key (v7 through scipy.io, v7.3 -- which is HDF5 -- through h5py).

Every problem with a file raises `ipmc_opt.InputError` with a one-line message
that names the file, the line (CSV) or variable, and what is wrong.
"""

from __future__ import annotations

import bisect
import itertools
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from ipmc_opt import Geometry, InputError
from ipmc_opt.errors import LIMITS, MAX_DRIVE_VOLTAGE, as_real_array, check_length, check_sampling
from ipmc_opt.geometry import GEOMETRY_FIELDS
from ipmc_opt.model import check_time_and_input
from ipmc_opt.fileio import COLUMNS, OUTPUT_CHANNELS, UNITS, atomic_write, csv_table_text, parse_column, write_text_atomic

__all__ = [
    "Experiment",
    "read_experiment",
    "read_csv",
    "read_hdf5",
    "read_mat",
    "write_csv",
    "write_hdf5",
    "write_mat",
    "COLUMNS",
    "OUTPUT_CHANNELS",
    "parse_column",
]

#: Length units accepted in geometry metadata keys.
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
SUFFIXES = (".csv", ".h5", ".hdf5", ".mat")


class SampledRecord:
    """Views every measured record has (an `Experiment`, a sensing record): ``t`` and ``channels``."""

    t: np.ndarray
    channels: dict

    @property
    def dt(self) -> float:
        """Mean sampling interval [s]."""
        return float((self.t[-1] - self.t[0]) / (self.t.size - 1))

    @property
    def n_samples(self) -> int:
        """Number of samples."""
        return int(self.t.size)

    @property
    def measured(self) -> tuple[str, ...]:
        """Names of the measured channels, in stored (canonical) order."""
        return tuple(self.channels)


@dataclass
class Experiment(SampledRecord):
    """One measured record of a strip, in SI units.

    Attributes
    ----------
    geometry : ipmc_opt.Geometry
        Strip geometry and measuring points [m].
    t : ndarray
        Uniform sample times [s].
    voltage : ndarray
        Drive voltage [V] (held over each sampling interval).
    channels : dict of str to ndarray
        Measured outputs keyed ``current_A`` [A], ``displacement_m`` [m]
        (at the laser point), ``force_N`` [N] (at the contact point).
    metadata : dict
        Remaining metadata (``sample`` and any other ``# key: value`` lines;
        free comment lines under ``comments``). Values read from CSV are
        strings; geometry keys go into `geometry`, not here.
    source : str
        File the record was read from ("" when built in memory).
    """

    geometry: Geometry
    t: np.ndarray
    voltage: np.ndarray
    channels: dict[str, np.ndarray]
    metadata: dict[str, Any] = field(default_factory=dict)
    source: str = ""

    def __post_init__(self) -> None:
        where = f"{self.source}: " if self.source else ""
        if not isinstance(self.geometry, Geometry):
            raise InputError(f"{where}geometry must be an ipmc_opt.Geometry; got {type(self.geometry).__name__}")
        try:
            self.t, self.voltage, dt = check_time_and_input(self.t, self.voltage)
            # a measured record: sampled 1 Hz - 1 MHz, at most MAX_SAMPLES (errors.LIMITS); the
            # model itself takes any grid (the design devices step at seconds)
            check_sampling(dt, self.t.size)
        except InputError as exc:
            raise InputError(f"{where}{exc}") from None
        chans = {}
        for name, values in dict(self.channels).items():
            if name not in OUTPUT_CHANNELS:
                raise InputError(f"{where}channel {name!r} is not a canonical output; allowed {', '.join(OUTPUT_CHANNELS)}")
            v = as_real_array(f"{where}channel {name}", values)
            if v.shape != self.t.shape:
                raise InputError(f"{where}channel {name} has shape {v.shape} but t has shape {self.t.shape}; they must match")
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise InputError(f"{where}{name}[{bad[0]}] = {v[bad[0]]!r} is not finite")
            chans[name] = v
        if not chans:
            raise InputError(f"{where}no measured output; at least one of {', '.join(OUTPUT_CHANNELS)} is needed")
        self.channels = {k: chans[k] for k in OUTPUT_CHANNELS if k in chans}
        self.metadata = dict(self.metadata)

    @property
    def name(self) -> str:
        """Base name of the source file (or the sample name, or "experiment")."""
        if self.source:
            return os.path.basename(self.source)
        return str(self.metadata.get("sample", "experiment"))

    def __str__(self) -> str:
        g = self.geometry
        return (f"Experiment {self.name!r}: {self.n_samples} samples at dt = {self.dt:.6g} s, "
                f"channels {', '.join(self.measured)}; strip {1e3 * g.length:g} x {1e3 * g.width:g} x {1e3 * g.thickness:g} mm")


# ---------------------------------------------------------------- names and units

def _geometry_key(key: str) -> tuple[str, float] | None:
    """``("length", factor)`` for geometry metadata keys, None for other keys."""
    k = key.strip()
    if k in GEOMETRY_FIELDS:
        return k, 1.0
    base, sep, unit = k.rpartition("_")
    if sep and base in GEOMETRY_FIELDS:
        unit = unit.replace("\u00b5", "u").replace("\u03bc", "u")
        if unit not in LENGTH_UNITS:
            raise InputError(f"unknown unit: metadata key {key!r} has unit {unit!r}; allowed {', '.join(LENGTH_UNITS)}")
        return base, LENGTH_UNITS[unit]
    return None


_INDEX_PATTERNS = (re.compile(r"\bt\[(\d+)\]"), re.compile(r"voltage\[(\d+)\]"), re.compile(r"step (\d+) is"))


def _sample_of_message(message: str) -> int | None:
    """Row index that check_time_and_input's message points at (the later sample of a bad step)."""
    for k, pat in enumerate(_INDEX_PATTERNS):
        m = pat.search(message)
        if m:
            return int(m.group(1)) + (1 if k == 2 else 0)
    return None


class _Where:
    """Formats "file, line N" (CSV) or "file, sample N" (binary formats)."""

    def __init__(self, source: str, row_lines: Any = None, meta_lines: Mapping[str, int] | None = None):
        self.source = source
        self.row_lines = row_lines
        self.meta_lines = dict(meta_lines or {})

    def row(self, k: int | None) -> str:
        if k is None:
            return self.source
        if self.row_lines is not None and 0 <= k < len(self.row_lines):
            return f"{self.source}, line {int(self.row_lines[k])}"
        return f"{self.source}, sample {k}"

    def meta(self, key: str) -> str:
        line = self.meta_lines.get(key)
        return f"{self.source}, line {line}" if line is not None else self.source


def _build(source: str, columns: dict[str, np.ndarray], meta: dict[str, Any], where: _Where,
           column_names: dict[str, str]) -> Experiment:
    """Assemble an Experiment from SI columns and raw metadata, with file-aware messages."""
    for q in ("time", "voltage"):
        if COLUMNS[q] not in columns:
            raise InputError(f"{source}: missing column {COLUMNS[q]} (required; time and voltage must both be present)")
    outputs = {k: v for k, v in columns.items() if k in OUTPUT_CHANNELS}
    if not outputs:
        raise InputError(f"{source}: missing column: no measured output; at least one of {', '.join(OUTPUT_CHANNELS)} is required")
    n = columns["time_s"].size
    for k, v in columns.items():
        if v.size != n:
            raise InputError(f"{source}: column {column_names.get(k, k)} has {v.size} values but {column_names['time_s']} has {n}; all columns must have the same length")
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise InputError(f"{where.row(int(bad[0]))}: value {v[bad[0]]!r} in column {column_names.get(k, k)} is not finite")
    geo: dict[str, float] = {}
    rest: dict[str, Any] = {}
    for key, value in meta.items():
        try:
            gk = _geometry_key(key)
        except InputError as exc:
            raise InputError(f"{where.meta(key)}: {exc}") from None
        if gk is None:
            rest[key] = value
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{where.meta(key)}: metadata {key} = {value!r} is not a number; give the value in {key.rpartition('_')[2] if '_' in key else 'm'}") from None
        if not math.isfinite(v):
            raise InputError(f"{where.meta(key)}: metadata {key} = {value!r} is not finite")
        if gk[0] in geo:
            raise InputError(f"{where.meta(key)}: metadata gives {gk[0]} twice; keep one of the keys")
        if gk[0] in LIMITS:  # physical range, with the likely cause ("length_m: 30 - looks like millimetres")
            check_length(key if gk[1] == 1.0 else f"{key} = {value} -> {gk[0]}_m", v * gk[1], gk[0], where=where.meta(key))
        geo[gk[0]] = v * gk[1]
    missing = [f"{f}_m" for f in GEOMETRY_FIELDS[:3] if f not in geo]
    if missing:
        raise InputError(f"{source}: geometry missing: metadata has no {', '.join(missing)} "
                         f"(add lines such as '# length_m: 0.030' before the header)")
    try:
        geometry = Geometry(**geo)
    except InputError as exc:
        raise InputError(f"{source}: geometry: {exc}") from None
    t, u = columns["time_s"], columns["voltage_V"]
    try:
        check_time_and_input(t, u)
    except InputError as exc:
        k = _sample_of_message(str(exc))
        msg = re.sub(r"np\.float64\(([^)]*)\)", r"\1", str(exc))
        msg = re.sub(r"\bt\[", "time[", msg).replace("t is not", "time is not").replace("t must be", "time must be")
        raise InputError(f"{where.row(k)}: {msg}") from None
    k = int(np.argmax(np.abs(u)))
    if abs(u[k]) > MAX_DRIVE_VOLTAGE:  # a real strip is destroyed long before; usually a unit slip
        hint = "looks like millivolts; name the column voltage_mV" if abs(u[k]) * 1e-3 <= MAX_DRIVE_VOLTAGE else \
            "check the voltage column"
        raise InputError(f"{where.row(k)}: voltage {u[k]:g} V in column {column_names.get('voltage_V', 'voltage_V')} "
                         f"is beyond +-{MAX_DRIVE_VOLTAGE:g} V - {hint}")
    return Experiment(geometry=geometry, t=t, voltage=u, channels=outputs, metadata=rest, source=source)


def _rename(raw: dict[str, np.ndarray], source: str, where_of: Callable[[str], str]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Convert raw named columns to canonical SI columns."""
    out: dict[str, np.ndarray] = {}
    names: dict[str, str] = {}
    for name, values in raw.items():
        try:
            q, _, factor = parse_column(name)
        except InputError as exc:
            raise InputError(f"{where_of(name)}: {exc}") from None
        canon = COLUMNS[q]
        if canon in out:
            raise InputError(f"{where_of(name)}: columns {names[canon]!r} and {name!r} are the same quantity; keep one")
        arr = np.asarray(values, dtype=float).ravel()
        # No copy for SI columns: the reader's table rows become the Experiment's arrays.
        out[canon] = arr if factor == 1.0 else arr * factor
        names[canon] = name
    return out, names


# ---------------------------------------------------------------- CSV

#: Data lines parsed per block: large enough that numpy does the number parsing,
#: small enough that the block's Python strings stay a few MB whatever the file size.
_BLOCK_LINES = 1 << 13


class _RowLines:
    """Line number of data row k without one stored integer per row.

    Rows follow each other line by line except across blank lines; only those
    gaps are kept (row index where a gap ends, cumulative blank lines so far).
    """

    def __init__(self, first_line: int) -> None:
        self.first_line = first_line
        self.gap_rows: list[int] = []
        self.gap_total: list[int] = []
        self.n_rows = 0

    def skip(self, row: int, blanks: int) -> None:
        total = (self.gap_total[-1] if self.gap_total else 0) + blanks
        if self.gap_rows and self.gap_rows[-1] == row:
            self.gap_total[-1] = total
        else:
            self.gap_rows.append(row)
            self.gap_total.append(total)

    def __len__(self) -> int:
        return self.n_rows

    def __getitem__(self, k: int) -> int:
        j = bisect.bisect_right(self.gap_rows, k) - 1
        return self.first_line + k + (self.gap_total[j] if j >= 0 else 0)


def _open_binary(path: Path, source: str):
    if not path.exists():
        raise InputError(f"{source}: file does not exist")
    if path.is_dir():
        raise InputError(f"{source}: is a directory, not a data file")
    try:
        return open(path, "rb")
    except OSError as exc:
        raise InputError(f"{source}: unreadable file ({exc.strerror or exc})") from None


def _count_lines(fh) -> int:
    """Number of lines of a binary file (a last line without newline counts), read in 1 MiB blocks."""
    n, last = 0, b"\n"
    while True:
        block = fh.read(1 << 20)
        if not block:
            break
        n += block.count(b"\n")
        last = block[-1:]
    fh.seek(0)
    return n + (last != b"\n")


def _decode_text(raw: bytes, source: str, line: int) -> str:
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line += raw[: exc.start].count(b"\n")
        raise InputError(f"{source}, line {line}: unreadable file: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None


def _parse_row(line: str, lineno: int, source: str, header: list[str]) -> list[float]:
    """One data row, with the file-and-line message of the first bad cell."""
    cells = line.split(",")
    if len(cells) != len(header):
        raise InputError(f"{source}, line {lineno}: ragged row: {len(cells)} values but the header has {len(header)} columns")
    row = []
    for c, cell in enumerate(cells):
        try:
            # Python's float() reads "1_0" as 10 (digit grouping): a typo in a data file, refused.
            if "_" in cell:
                raise ValueError
            v = float(cell)
        except ValueError:
            raise InputError(f"{source}, line {lineno}: non-numeric value {cell.strip()!r} in column {header[c]}") from None
        if not math.isfinite(v):
            raise InputError(f"{source}, line {lineno}: non-finite value {cell.strip()!r} in column {header[c]}")
        row.append(v)
    return row


def _parse_block(lines: list[str], first_line: int, source: str, header: list[str], out: np.ndarray, at: int,
                 where: _RowLines) -> int:
    """Parse a block of data lines into ``out[:, at:]`` (column-major); returns the number of rows."""
    ncol = len(header)
    rows = [s for s in lines if s.strip()]
    if len(rows) != len(lines):
        k = at
        run = 0
        for s in lines:
            if s.strip():
                if run:
                    where.skip(k, run)
                    run = 0
                k += 1
            else:
                run += 1
        if run:
            where.skip(k, run)
    nr = len(rows)
    if nr == 0:
        return 0
    joined = ",".join(rows)
    cells = joined.split(",")
    vals = None
    if len(cells) == nr * ncol and "_" not in joined:
        try:
            vals = np.array(cells, dtype=float)
        except ValueError:
            vals = None
        if vals is not None and not np.isfinite(vals).all():
            vals = None
    del cells, joined
    if vals is None:
        # Something is wrong in this block: find the line and say what (the fast path cannot).
        vals = np.empty(nr * ncol)
        j = 0
        for off, s in enumerate(lines):
            if not s.strip():
                continue
            vals[j * ncol:(j + 1) * ncol] = _parse_row(s, first_line + off, source, header)
            j += 1
    out[:, at:at + nr] = vals.reshape(nr, ncol).T
    return nr


def read_csv(path: str | os.PathLike) -> Experiment:
    """Read one experiment from a CSV file in the docs/data-formats.md format.

    The numbers are parsed block by block straight into one preallocated
    float array (column-major), so reading needs about the data's size in
    float64 (plus a few MB), not a Python list per row.

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    Experiment
        Values converted to SI.

    Raises
    ------
    ipmc_opt.InputError
        With the file name, line and problem for any bad input.
    """
    source = os.fspath(path)
    with _open_binary(Path(path), source) as fh:
        try:
            mode, header = _peek_mode(fh, source)
            if mode == "sensing" or (mode is None and header is not None and _sensing_header(header)):
                # sensing records have their own reader (read_sensing_record refuses one without '# mode:')
                from .sensing import read_sensing_record

                return read_sensing_record(path)
            if mode is not None and mode != "actuation":
                raise InputError(f"{source}: '# mode: {mode}' is not known; use 'actuation' (the default) or 'sensing'")
            fh.seek(0)
            n_lines = _count_lines(fh)
            return _read_csv_stream(fh, n_lines, source)
        except OSError as exc:
            raise InputError(f"{source}: unreadable file ({exc.strerror or exc})") from None


def _peek_mode(fh, source: str) -> tuple[str | None, list[str] | None]:
    """The ``# mode:`` value (None: absent) and the header row of a CSV, from its first lines."""
    mode, header = None, None
    for lineno, raw in enumerate(fh, start=1):
        line = _decode_text(raw[3:] if lineno == 1 and raw.startswith(b"\xef\xbb\xbf") else raw, source, lineno).strip()
        if not line:
            continue
        if not line.startswith("#"):
            header = [h.strip() for h in line.split(",")]
            break
        key, sep, value = line[1:].strip().partition(":")
        if sep and key.strip().lower() == "mode":
            mode = value.strip().lower()
    fh.seek(0)
    return mode, header


def _sensing_header(header: list[str]) -> bool:
    from .sensing import looks_like_sensing

    return looks_like_sensing(header)


def _read_csv_stream(fh, n_lines: int, source: str) -> Experiment:
    meta: dict[str, Any] = {}
    meta_lines: dict[str, int] = {}
    comments: list[str] = []
    lineno = 0
    header_text = None
    seen_text = False
    it = iter(fh)
    for raw in it:
        lineno += 1
        if lineno == 1 and raw.startswith(b"\xef\xbb\xbf"):
            raw = raw[3:]
        line = _decode_text(raw, source, lineno).rstrip("\r\n")
        if line.strip():
            seen_text = True
        if not (line.lstrip().startswith("#") or not line.strip()):
            header_text = line
            break
        body = line.lstrip()[1:].strip() if line.strip() else ""
        if body:
            key, sep, value = body.partition(":")
            if sep and key.strip() and " " not in key.strip():
                k = key.strip()
                if k in meta:
                    raise InputError(f"{source}, line {lineno}: metadata key {k!r} given twice (first on line {meta_lines[k]})")
                meta[k] = value.strip()
                meta_lines[k] = lineno
            else:
                comments.append(body)
    if not seen_text:
        raise InputError(f"{source}: empty file")
    if header_text is None:
        raise InputError(f"{source}: empty file: no header row after the metadata (expected e.g. time_s,voltage_V,current_A)")
    header_line = lineno
    header = [h.strip() for h in header_text.split(",")]
    for k, h in enumerate(header):
        if not h:
            raise InputError(f"{source}, line {header_line}: header column {k + 1} is empty")
    seen: dict[str, int] = {}
    for h in header:
        if h in seen:
            raise InputError(f"{source}, line {header_line}: column {h!r} appears twice in the header")
        seen[h] = 1
    # Names are checked before the numbers so a wrong header is reported as such.
    _rename({h: np.zeros(0) for h in header}, source, lambda name: f"{source}, line {header_line}")
    # Every remaining line may be a data row: one column-major table of that size.
    table = np.empty((len(header), max(n_lines - header_line, 0)))
    rows_at = _RowLines(header_line + 1)
    n_rows = 0
    while True:
        block = list(itertools.islice(it, _BLOCK_LINES))
        if not block:
            break
        text = _decode_text(b"".join(block), source, lineno + 1)
        lines = text.split("\n")
        if len(lines) > len(block):  # the last line ended in a newline
            lines.pop()
        n_rows += _parse_block(lines, lineno + 1, source, header, table, n_rows, rows_at)
        lineno += len(block)
    if n_rows == 0:
        raise InputError(f"{source}, line {header_line}: empty file: the header is not followed by any data rows")
    rows_at.n_rows = n_rows
    raw_columns = {h: table[c, :n_rows] for c, h in enumerate(header)}
    columns, names = _rename(raw_columns, source, lambda name: f"{source}, line {header_line}")
    if comments:
        meta["comments"] = comments
    where = _Where(source, rows_at, meta_lines)
    return _build(source, columns, meta, where, names)


def _metadata_items(experiment: Experiment) -> list[tuple[str, Any]]:
    items: list[tuple[str, Any]] = []
    for k, v in experiment.metadata.items():
        if k == "comments" or _safe_geometry_key(k):
            continue
        items.append((k, v))
    items.extend(experiment.geometry.to_dict().items())
    return items


def _safe_geometry_key(k: str) -> bool:
    try:
        return _geometry_key(k) is not None
    except InputError:
        return True


def _columns_si(experiment: Experiment) -> dict[str, np.ndarray]:
    cols = {"time_s": experiment.t, "voltage_V": experiment.voltage}
    cols.update(experiment.channels)
    return cols


def write_csv(experiment: Experiment, path: str | os.PathLike, precision: int = 17) -> None:
    """Write an experiment as CSV (docs/data-formats.md format, SI units), atomically.

    Parameters
    ----------
    experiment : Experiment
        The record.
    path : str or path-like
        Target file; replaced only once the new content is complete.
    precision : int, optional
        Significant digits of the numbers (17 reproduces floats exactly).
    """
    text = csv_table_text(_columns_si(experiment), _metadata_items(experiment),
                          experiment.metadata.get("comments", []) or [], precision)
    write_text_atomic(path, text)


# ---------------------------------------------------------------- HDF5

def _is_column(name: str) -> bool:
    quantity = name.strip().rpartition("_")[0].lower() or name.strip().lower()
    return quantity in UNITS


def _decode(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        if value.dtype.kind in "SU" and value.size == 1:
            return _decode(value.reshape(-1)[0].item() if value.dtype.kind == "S" else str(value.reshape(-1)[0]))
        if value.size == 1 and value.dtype.kind in "fiub":
            return value.reshape(-1)[0].item()
    if isinstance(value, np.generic):
        return value.item()
    return value


def read_hdf5(path: str | os.PathLike) -> Experiment:
    """Read one experiment from an HDF5 file.

    Datasets at the root named like CSV columns (``time_s``, ``current_mA``,
    ...); metadata as root attributes (``length_m``, ``sample``, ...) or as
    scalar/string datasets.

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Experiment

    Raises
    ------
    ipmc_opt.InputError
        With the file name, the dataset and the problem.
    """
    import h5py

    source = os.fspath(path)
    _check_exists(Path(path), source)
    try:
        fh = h5py.File(path, "r")
    except OSError as exc:
        raise InputError(f"{source}: unreadable file: not an HDF5 file ({exc})") from None
    with fh:
        raw, meta = _read_h5_group(fh, source, matlab=False)
    return _from_raw(source, raw, meta)


def _check_exists(path: Path, source: str) -> None:
    """Raise `InputError` unless ``path`` is an existing, readable, non-empty file."""
    if not path.exists():
        raise InputError(f"{source}: file does not exist")
    if path.is_dir():
        raise InputError(f"{source}: is a directory, not a data file")
    if not os.access(path, os.R_OK):
        raise InputError(f"{source}: unreadable file (permission denied)")
    if path.stat().st_size == 0:
        raise InputError(f"{source}: empty file")


def _read_h5_group(fh, source: str, matlab: bool) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    import h5py

    raw: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for k, v in fh.attrs.items():
        if k.startswith("MATLAB"):
            continue
        meta[k] = _decode(v)
    for name, obj in fh.items():
        if name.startswith("#"):  # MATLAB's internal references
            continue
        if not isinstance(obj, h5py.Dataset):
            continue
        mclass = obj.attrs.get("MATLAB_class", b"")
        mclass = mclass.decode() if isinstance(mclass, bytes) else str(mclass)
        data = obj[()]
        if mclass == "char":
            meta[name] = "".join(chr(c) for c in np.asarray(data).ravel(order="F"))
            continue
        arr = np.asarray(data)
        if _is_column(name):
            if arr.dtype.kind not in "fiub":
                raise InputError(f"{source}: dataset {name}: non-numeric values (dtype {arr.dtype})")
            raw[name] = arr.astype(float).ravel()
        elif arr.dtype.kind in "SUO" or arr.size == 1:
            meta[name] = _decode(arr if arr.dtype.kind != "O" else arr.reshape(-1)[0])
        else:
            raise InputError(f"{source}: unknown column {name!r}; allowed columns are time, voltage, current, displacement, force "
                             f"with a unit suffix (e.g. {', '.join(COLUMNS.values())})")
    return raw, meta


def _from_raw(source: str, raw: dict[str, np.ndarray], meta: dict[str, Any]) -> Experiment:
    if not raw and not meta:
        raise InputError(f"{source}: empty file: no datasets or variables")
    columns, names = _rename(raw, source, lambda name: f"{source}: {name}")
    if "comments" in meta and isinstance(meta["comments"], str):
        meta["comments"] = [c for c in meta["comments"].split("\n") if c]
    return _build(source, columns, meta, _Where(source), names)


def write_hdf5(experiment: Experiment, path: str | os.PathLike) -> None:
    """Write an experiment as HDF5 (SI datasets at the root, metadata as attributes), atomically.

    Parameters
    ----------
    experiment : Experiment
    path : str or path-like
    """
    import h5py

    def write(tmp: str) -> None:
        with h5py.File(tmp, "w") as fh:
            for name, values in _columns_si(experiment).items():
                fh.create_dataset(name, data=np.asarray(values, dtype=float))
            for k, v in _metadata_items(experiment):
                fh.attrs[k] = float(v) if isinstance(v, (int, float, np.number)) and not isinstance(v, bool) else str(v)
            if experiment.metadata.get("comments"):
                fh.attrs["comments"] = "\n".join(str(c) for c in experiment.metadata["comments"])

    atomic_write(path, write, ".h5")


# ---------------------------------------------------------------- MATLAB

def read_mat(path: str | os.PathLike) -> Experiment:
    """Read one experiment from a MATLAB .mat file (v4-v7 via scipy, v7.3 via h5py).

    One variable per column (``time_s``, ``voltage_V``, ``current_mA``, ...)
    and per metadata key (``length_m``, ``sample``, ...).

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Experiment

    Raises
    ------
    ipmc_opt.InputError
        With the file name, the variable and the problem.
    """
    import h5py
    import scipy.io

    source = os.fspath(path)
    _check_exists(Path(path), source)
    if h5py.is_hdf5(path):
        with h5py.File(path, "r") as fh:
            raw, meta = _read_h5_group(fh, source, matlab=True)
        return _from_raw(source, raw, meta)
    try:
        content = scipy.io.loadmat(path, squeeze_me=True, chars_as_strings=True)
    except NotImplementedError as exc:  # pragma: no cover - v7.3 is caught by is_hdf5 above
        raise InputError(f"{source}: unreadable file ({exc})") from None
    except Exception as exc:  # scipy raises ValueError/TypeError/... for corrupt files
        raise InputError(f"{source}: unreadable file: not a MATLAB .mat file ({type(exc).__name__}: {exc})") from None
    raw: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    for name, value in content.items():
        if name.startswith("__"):
            continue
        arr = np.asarray(value)
        if _is_column(name):
            if arr.dtype.kind not in "fiub":
                raise InputError(f"{source}: variable {name}: non-numeric values (MATLAB class {arr.dtype})")
            raw[name] = arr.astype(float).ravel()
        elif arr.dtype.kind in "SU":
            meta[name] = str(arr) if arr.ndim == 0 else "\n".join(str(s) for s in arr.ravel())
        elif arr.size == 1 and arr.dtype.kind in "fiub":
            meta[name] = arr.reshape(-1)[0].item()
        else:
            raise InputError(f"{source}: unknown column {name!r}; allowed columns are time, voltage, current, displacement, force "
                             f"with a unit suffix (e.g. {', '.join(COLUMNS.values())})")
    return _from_raw(source, raw, meta)


def write_mat(experiment: Experiment, path: str | os.PathLike, version: str = "7") -> None:
    """Write an experiment as a MATLAB .mat file, atomically.

    Parameters
    ----------
    experiment : Experiment
    path : str or path-like
    version : {"7", "7.3"}, optional
        ``"7"`` (scipy.io, compressed) or ``"7.3"`` (HDF5 with MATLAB's
        512-byte header, column vectors and ``MATLAB_class`` attributes).
    """
    import scipy.io

    version = str(version)
    if version not in ("7", "7.3"):
        raise InputError(f"version = {version!r}; allowed '7' or '7.3'")
    variables: dict[str, Any] = {}
    for name, values in _columns_si(experiment).items():
        variables[name] = np.asarray(values, dtype=float).reshape(-1, 1)
    for k, v in _metadata_items(experiment):
        if re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", k):
            variables[k] = float(v) if isinstance(v, (int, float, np.number)) and not isinstance(v, bool) else str(v)
    if experiment.metadata.get("comments"):
        variables["comments"] = "\n".join(str(c) for c in experiment.metadata["comments"])

    def write7(tmp: str) -> None:
        scipy.io.savemat(tmp, variables, do_compression=True, oned_as="column")

    def write73(tmp: str) -> None:
        import h5py

        with h5py.File(tmp, "w", userblock_size=512) as fh:
            for name, value in variables.items():
                if isinstance(value, str):
                    codes = np.array([ord(c) for c in value], dtype=np.uint16).reshape(-1, 1)
                    ds = fh.create_dataset(name, data=codes)
                    ds.attrs["MATLAB_class"] = np.bytes_("char")
                    ds.attrs["MATLAB_int_decode"] = np.int32(2)
                else:
                    # MATLAB stores column-major: an N x 1 column appears as (1, N) in HDF5.
                    ds = fh.create_dataset(name, data=np.atleast_2d(np.asarray(value, dtype=float)).T)
                    ds.attrs["MATLAB_class"] = np.bytes_("double")
        header = ("MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: ipmc-opt HDF5 schema 1.00 .").encode().ljust(116)
        with open(tmp, "r+b") as raw:
            raw.write(header + b"\x00" * 8 + b"\x00\x02" + b"IM" + b"\x00" * (512 - 128))

    atomic_write(path, write73 if version == "7.3" else write7, ".mat")


# ---------------------------------------------------------------- dispatch

def read_experiment(path: str | os.PathLike) -> Experiment:
    """Read one experiment, choosing the reader from the file suffix.

    Parameters
    ----------
    path : str or path-like
        ``.csv``, ``.h5``/``.hdf5`` or ``.mat`` file.

    Returns
    -------
    Experiment
        Values in SI units.

    Raises
    ------
    ipmc_opt.InputError
        For an unknown suffix, a missing file or any bad content; the message
        names the file, the line (CSV) and the problem.
    """
    source = os.fspath(path)
    suffix = Path(source).suffix.lower()
    if suffix == ".csv":
        return read_csv(path)
    if suffix in (".h5", ".hdf5"):
        return read_hdf5(path)
    if suffix == ".mat":
        return read_mat(path)
    if not Path(source).exists():
        raise InputError(f"{source}: file does not exist")
    raise InputError(f"{source}: unknown file type {suffix or '(no suffix)'!r}; allowed {', '.join(SUFFIXES)}")
