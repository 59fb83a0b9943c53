"""Measured-data layer: round trips, unit conversion and every bad-input case."""

from __future__ import annotations

import os

import numpy as np
import pytest

import ipmc_opt
from identification import data
from identification.data import Experiment, read_experiment, write_csv, write_hdf5, write_mat


def _experiment(**kw) -> Experiment:
    g = ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3, laser_position=25e-3)
    t = np.arange(200) * 2e-3
    u = 1.5 * np.sin(2 * np.pi * 3 * t)
    rng = np.random.default_rng(1)
    chans = {"current_A": 0.01 * u + 1e-4 * rng.standard_normal(t.size), "displacement_m": 1e-4 * np.cos(t) + 1e-6 * rng.standard_normal(t.size)}
    chans.update(kw.pop("channels", {}))
    return Experiment(g, t, u, chans, {"sample": "strip-A", "comments": ["synthetic record"], "operator": "x y"}, **kw)


def _assert_same(a: Experiment, b: Experiment) -> None:
    assert a.geometry == b.geometry
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.voltage, b.voltage)
    assert set(a.channels) == set(b.channels)
    for k in a.channels:
        np.testing.assert_array_equal(a.channels[k], b.channels[k])
    assert a.metadata["sample"] == b.metadata["sample"]
    assert a.metadata["operator"] == b.metadata["operator"]
    assert list(a.metadata["comments"]) == list(b.metadata["comments"])


@pytest.mark.parametrize("suffix,writer", [(".csv", write_csv), (".h5", write_hdf5), (".hdf5", write_hdf5), (".mat", write_mat),
                                           (".mat", lambda e, p: write_mat(e, p, version="7.3"))])
def test_round_trip(tmp_path, suffix, writer):
    exp = _experiment(channels={"force_N": np.linspace(0, 1e-3, 200)})
    path = tmp_path / f"rec{suffix}"
    writer(exp, path)
    back = read_experiment(path)
    _assert_same(exp, back)
    assert back.source == str(path)
    assert back.measured == ("current_A", "displacement_m", "force_N")
    assert back.dt == pytest.approx(2e-3)
    # No temporary files left behind by the atomic write.
    assert sorted(os.listdir(tmp_path)) == [path.name]


def test_mat_v73_is_hdf5_with_matlab_header(tmp_path):
    import h5py

    path = tmp_path / "r.mat"
    write_mat(_experiment(), path, version="7.3")
    assert h5py.is_hdf5(path)
    assert path.read_bytes()[:10] == b"MATLAB 7.3"


def test_csv_units_converted_and_defaults(tmp_path):
    path = tmp_path / "units.csv"
    path.write_text("# sample: strip-B\n# length_mm: 40\n# width_mm: 6\n# thickness_um: 250\n"
                    "time_ms,voltage_mV,current_mA,displacement_um,force_mN\n"
                    "0,0,0,0,0\n1,1000,2.5,12,0.5\n2,2000,5,24,1\n3,3000,7.5,36,1.5\n")
    e = read_experiment(path)
    assert e.geometry.length == pytest.approx(0.040)
    assert e.geometry.width == pytest.approx(0.006)
    assert e.geometry.thickness == pytest.approx(250e-6)
    assert e.geometry.laser_position == e.geometry.length
    assert e.geometry.force_position == e.geometry.length
    np.testing.assert_allclose(e.t, [0, 1e-3, 2e-3, 3e-3])
    np.testing.assert_allclose(e.voltage, [0, 1, 2, 3])
    np.testing.assert_allclose(e.channels["current_A"], [0, 2.5e-3, 5e-3, 7.5e-3])
    np.testing.assert_allclose(e.channels["displacement_m"], [0, 12e-6, 24e-6, 36e-6])
    np.testing.assert_allclose(e.channels["force_N"], [0, 0.5e-3, 1e-3, 1.5e-3])
    assert e.metadata["sample"] == "strip-B"
    assert e.dt == pytest.approx(1e-3)


def test_csv_interfaces_example(tmp_path):
    path = tmp_path / "ex.csv"
    path.write_text("# sample: strip-A\n# length_m: 0.030\n# width_m: 0.005\n# thickness_m: 0.0002\n"
                    "time_s,voltage_V,current_A,displacement_m\n0.000,0.0,0.0,0.0\n0.001,1.0,0.0253,0.0000012\n")
    e = read_experiment(path)
    assert e.geometry == ipmc_opt.Geometry.reference()
    assert e.channels["current_A"][1] == 0.0253


def test_hdf5_units_and_attrs(tmp_path):
    import h5py

    path = tmp_path / "u.h5"
    with h5py.File(path, "w") as fh:
        fh["time_ms"] = np.arange(5.0)
        fh["voltage_V"] = np.ones(5)
        fh["current_uA"] = np.full(5, 10.0)
        fh.attrs["length_mm"] = 20.0
        fh.attrs["width_m"] = 0.004
        fh.attrs["thickness_m"] = 0.0002
        fh.attrs["force_position_mm"] = 15.0
    e = read_experiment(path)
    np.testing.assert_allclose(e.channels["current_A"], 1e-5)
    assert e.geometry.force_position == pytest.approx(0.015)
    assert e.geometry.laser_position == pytest.approx(0.020)


def test_write_csv_precision_and_overwrite(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("old content")
    exp = _experiment()
    write_csv(exp, path, precision=8)
    back = read_experiment(path)
    np.testing.assert_allclose(back.channels["current_A"], exp.channels["current_A"], rtol=1e-7, atol=0)
    with pytest.raises(ipmc_opt.InputError, match="precision"):
        write_csv(exp, path, precision=30)


def test_experiment_validation():
    g = ipmc_opt.Geometry.reference()
    t = np.arange(10) * 0.01
    with pytest.raises(ipmc_opt.InputError, match="no measured output"):
        Experiment(g, t, np.zeros(10), {})
    with pytest.raises(ipmc_opt.InputError, match="not a canonical output"):
        Experiment(g, t, np.zeros(10), {"current_mA": np.zeros(10)})
    with pytest.raises(ipmc_opt.InputError, match="shape"):
        Experiment(g, t, np.zeros(10), {"current_A": np.zeros(9)})
    with pytest.raises(ipmc_opt.InputError, match="not uniform"):
        Experiment(g, t ** 2, np.zeros(10), {"current_A": np.zeros(10)})


# ---------------------------------------------------------------- bad input: one case each

HEAD = "# length_m: 0.03\n# width_m: 0.005\n# thickness_m: 0.0002\n"
GOOD_ROWS = "0.000,0.0,0.0\n0.001,1.0,0.01\n0.002,1.0,0.02\n0.003,1.0,0.03\n"


def _bad(tmp_path, text: str | bytes, name: str = "bad.csv") -> str:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(ipmc_opt.InputError) as info:
        read_experiment(path)
    msg = str(info.value)
    assert "\n" not in msg
    assert str(path) in msg
    return msg


@pytest.mark.parametrize("case,text,line,words", [
    ("unknown column", HEAD + "time_s,voltage_V,temperature_K\n" + GOOD_ROWS, 4, "unknown column"),
    ("unknown unit", HEAD + "time_s,voltage_V,current_kA\n" + GOOD_ROWS, 4, "unknown unit"),
    ("no unit", HEAD + "time,voltage_V,current_A\n" + GOOD_ROWS, 4, "unknown unit"),
    ("non-numeric", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,abc,0.01\n", 6, "non-numeric"),
    ("non-finite nan", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,1.0,nan\n", 6, "non-finite"),
    ("non-finite inf", HEAD + "time_s,voltage_V,current_A\n0.000,inf,0.0\n0.001,1.0,0.1\n", 5, "non-finite"),
    ("ragged row", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,1.0\n", 6, "ragged"),
    ("time not increasing", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,1.0,0.01\n0.001,1.0,0.02\n", 7, "not increasing"),
    ("non-uniform", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,1.0,0.01\n0.002,1.0,0.02\n0.0031,1.0,0.03\n0.004,1,0.04\n",
     8, "not uniform"),
    ("bad metadata unit", "# length_in: 1.2\n# width_m: 0.005\n# thickness_m: 0.0002\ntime_s,voltage_V,current_A\n" + GOOD_ROWS, 1, "unknown unit"),
    ("non-numeric metadata", "# length_m: long\n# width_m: 0.005\n# thickness_m: 0.0002\ntime_s,voltage_V,current_A\n" + GOOD_ROWS, 1,
     "not a number"),
    ("duplicate column", HEAD + "time_s,voltage_V,current_A,current_A\n0,0,0,0\n", 4, "twice"),
    ("digit separator", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n0.001,1_0,0.01\n", 6, "non-numeric value '1_0'"),
    ("blank lines before a bad step", HEAD + "time_s,voltage_V,current_A\n0.000,0.0,0.0\n\n\n0.001,1.0,0.01\n\n0.001,1.0,0.02\n",
     10, "not increasing"),
    ("header not followed by data", HEAD + "time_s,voltage_V,current_A\n", 4, "empty file"),
])
def test_bad_csv_names_file_and_line(tmp_path, case, text, line, words):
    msg = _bad(tmp_path, text)
    assert f"line {line}" in msg, msg
    assert words in msg, msg


@pytest.mark.parametrize("case,text,words", [
    ("missing time", HEAD + "voltage_V,current_A\n0,0\n1,1\n", "missing column time_s"),
    ("missing voltage", HEAD + "time_s,current_A\n0,0\n1,1\n", "missing column voltage_V"),
    ("no measured output", HEAD + "time_s,voltage_V\n0,0\n1,1\n", "no measured output"),
    ("geometry missing", "# sample: x\n# length_m: 0.03\ntime_s,voltage_V,current_A\n" + GOOD_ROWS, "geometry missing"),
    ("geometry out of range", "# length_m: 0.03\n# width_m: 0.005\n# thickness_m: 0.0002\n# laser_position_m: 0.05\n"
     "time_s,voltage_V,current_A\n" + GOOD_ROWS, "beyond the free length"),
    ("empty", "", "empty file"),
    ("only metadata", HEAD, "empty file"),
])
def test_bad_csv_names_file_and_problem(tmp_path, case, text, words):
    msg = _bad(tmp_path, text)
    assert words in msg, msg


def _rows(n: int, dt: float = 1e-3) -> str:
    t = np.arange(n) * dt
    return "".join(f"{float(a)!r},{float(np.sin(a))!r},{float(0.01 * np.cos(a))!r}\n" for a in t)


@pytest.mark.parametrize("where", [0, 6, 7, 12, 29])
def test_bad_cell_in_a_later_block_names_its_line(tmp_path, monkeypatch, where):
    # Blocks of 7 lines (the reader parses blocks of lines at once): the line
    # number must survive block boundaries, blank lines and the fast path.
    monkeypatch.setattr(data, "_BLOCK_LINES", 7)
    lines = (HEAD + "time_s,voltage_V,current_A\n" + _rows(30)).splitlines(keepends=True)
    lines.insert(4 + 3, "\n")  # a blank line inside the first block: later rows shift by one
    k = 4 + where + (1 if where >= 3 else 0)  # 0-based index of data row `where` in `lines`
    lines[k] = lines[k].replace(",", ",x", 1)
    msg = _bad(tmp_path, "".join(lines))
    assert f"line {k + 1}:" in msg and "non-numeric value 'x" in msg, msg


def test_csv_blocks_crlf_and_blank_lines_give_the_same_numbers(tmp_path, monkeypatch):
    monkeypatch.setattr(data, "_BLOCK_LINES", 5)
    body = _rows(23)
    plain, crlf = tmp_path / "a.csv", tmp_path / "b.csv"
    plain.write_text(HEAD + "time_s,voltage_V,current_A\n" + body)
    crlf.write_bytes(("\ufeff" + HEAD + "time_s,voltage_V,current_A\n" + body.replace("\n", "\n\n", 3) + "\n").replace("\n", "\r\n").encode())
    a, b = read_experiment(plain), read_experiment(crlf)
    assert a.t.size == b.t.size == 23
    expected = np.array([[float(c) for c in row.split(",")] for row in body.splitlines()])
    np.testing.assert_array_equal(a.t, expected[:, 0])
    np.testing.assert_array_equal(b.channels["current_A"], expected[:, 2])
    # Rows past a blank line are still reported on their own line.
    bad = tmp_path / "c.csv"
    bad.write_text(HEAD + "time_s,voltage_V,current_A\n" + body.replace("\n", "\n\n", 1) + "1.0,0,nan\n")
    msg = _bad(tmp_path, bad.read_text(), name="c.csv")
    assert f"line {4 + 23 + 1 + 1}:" in msg and "non-finite" in msg, msg


def test_csv_reader_memory_is_about_the_float_size(tmp_path):
    import tracemalloc

    n = 200_000
    path = tmp_path / "big.csv"
    t = np.arange(n) * 1e-3
    with open(path, "w") as fh:
        fh.write(HEAD + "time_s,voltage_V,current_A,displacement_m\n")
        np.savetxt(fh, np.column_stack([t, np.sin(t), 1e-3 * np.cos(t), 1e-5 * np.sin(3 * t)]), fmt="%.17g", delimiter=",")
    floats = 4 * n * 8  # 6.4 MB of float64; the file is 2.6x that, a list of Python floats per row ~12x
    tracemalloc.start()
    try:
        exp = read_experiment(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert exp.t.size == n and exp.channels["displacement_m"][-1] == pytest.approx(1e-5 * np.sin(3 * t[-1]), rel=1e-15)
    assert peak < 3.0 * floats, f"reading {path.stat().st_size / 1e6:.1f} MB took {peak / 1e6:.1f} MB (floats: {floats / 1e6:.1f} MB)"


def test_unreadable_csv_not_utf8(tmp_path):
    msg = _bad(tmp_path, HEAD.encode() + b"time_s,voltage_V,current_A\n0,0,\xff\xfe\n")
    assert "unreadable" in msg and "line 5" in msg


def test_file_does_not_exist(tmp_path):
    for name in ("nope.csv", "nope.h5", "nope.mat", "nope.txt"):
        path = tmp_path / name
        with pytest.raises(ipmc_opt.InputError, match="does not exist") as info:
            read_experiment(path)
        assert str(path) in str(info.value)


def test_unknown_suffix_and_directory(tmp_path):
    msg = _bad(tmp_path, "time_s,voltage_V\n", name="data.txt")
    assert "unknown file type" in msg
    folder = tmp_path / "d.csv"
    folder.mkdir()
    with pytest.raises(ipmc_opt.InputError, match="directory"):
        read_experiment(folder)


@pytest.mark.parametrize("name", ["junk.h5", "junk.mat"])
def test_unreadable_binary(tmp_path, name):
    msg = _bad(tmp_path, b"this is not a binary data file at all\n" * 20, name=name)
    assert "unreadable" in msg
    assert "empty file" in _bad(tmp_path, b"", name="empty_" + name)


def test_hdf5_bad_content(tmp_path):
    import h5py

    path = tmp_path / "bad.h5"
    with h5py.File(path, "w") as fh:
        fh["time_s"] = np.arange(4.0)
        fh["voltage_V"] = np.array([0, 1, np.nan, 1.0])
        fh["current_A"] = np.zeros(4)
        fh.attrs.update({"length_m": 0.03, "width_m": 0.005, "thickness_m": 2e-4})
    with pytest.raises(ipmc_opt.InputError, match=r"sample 2.*not finite") as info:
        read_experiment(path)
    assert str(path) in str(info.value)
    with h5py.File(path, "w") as fh:
        fh["time_s"] = np.arange(4.0)
        fh["voltage_V"] = np.zeros(4)
        fh["pressure_Pa"] = np.zeros(4)
        fh.attrs.update({"length_m": 0.03, "width_m": 0.005, "thickness_m": 2e-4})
    with pytest.raises(ipmc_opt.InputError, match="unknown column 'pressure_Pa'"):
        read_experiment(path)


def test_mat_missing_geometry_and_length_mismatch(tmp_path):
    import scipy.io

    path = tmp_path / "m.mat"
    scipy.io.savemat(path, {"time_s": np.arange(4.0), "voltage_V": np.zeros(4), "current_A": np.zeros(4)})
    with pytest.raises(ipmc_opt.InputError, match="geometry missing") as info:
        read_experiment(path)
    assert str(path) in str(info.value)
    scipy.io.savemat(path, {"time_s": np.arange(4.0), "voltage_V": np.zeros(3), "current_A": np.zeros(4),
                            "length_m": 0.03, "width_m": 0.005, "thickness_m": 2e-4})
    with pytest.raises(ipmc_opt.InputError, match="same length"):
        read_experiment(path)


def test_parse_column():
    assert data.parse_column("displacement_um") == ("displacement", "um", 1e-6)
    assert data.parse_column("force_\u00b5N") == ("force", "uN", 1e-6)
    with pytest.raises(ipmc_opt.InputError, match="unknown column"):
        data.parse_column("speed_m")
