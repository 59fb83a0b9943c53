"""The compile cache's size: least-recently-used pruning, leftovers, and ``ipmc cache``.

Each test uses its own cache folder; the functions are tiny SX graphs compiled
with ``jit=True`` (about 0.3 s each), so the tests exercise the real files the
cache writes: serialised function, library folder, recipe alias.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ipmc_cli
from ipmc_opt import compile as cmp

pytestmark = pytest.mark.skipif(cmp.find_compiler() is None, reason="needs a C compiler")


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("IPMC_CACHE_DIR", str(folder))
    monkeypatch.delenv("IPMC_JIT", raising=False)
    monkeypatch.delenv("IPMC_CACHE_MAX_MB", raising=False)
    _forget()
    yield folder
    _forget()


def _forget() -> None:
    for memo in (cmp._loaded, cmp._reported, cmp._by_recipe):
        memo.clear()


def _fn(k: int) -> ca.Function:
    """A small function that differs per k (so each gets its own entry)."""
    x = ca.SX.sym("x", 3)
    return ca.Function(f"f{k}", [x], [ca.sin(x) * (k + 1) + ca.sum1(x) ** 2])


def _compile(k: int, when: float | None = None) -> Path:
    cmp.compiled(_fn(k), jit=True)
    assert cmp.last_compile_stats()["route"] == "compiled"
    path = Path(cmp.last_compile_stats()["path"])
    if when is not None:
        os.utime(path, (when, when))
    return path


def _set_age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_entries_list_their_library_and_size(cache):
    path = _compile(0)
    [entry] = cmp.cache_entries(cache)
    assert entry.path == path and len(entry.folders) == 1
    assert any(p.suffix == ".so" or p.suffix in (".dylib", ".dll") for p in entry.folders[0].iterdir())
    total = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file())
    assert entry.size_bytes == total  # nothing else is in the folder


def test_prune_removes_least_recently_used_first_and_the_rest_still_loads(cache):
    paths = [_compile(k) for k in range(3)]
    now = time.time()
    for age, p in zip((300.0, 100.0, 200.0), paths):  # entry 0 is the least recently used, then 2, then 1
        os.utime(p, (now - age, now - age))
    sizes = {e.path: e.size_bytes for e in cmp.cache_entries(cache)}
    res = cmp.prune_cache(max_bytes=sizes[paths[1]] + 1, folder=cache)
    assert res.removed == 2 and res.remaining == 1
    assert not paths[0].exists() and not paths[2].exists() and paths[1].exists()
    assert [e.path for e in cmp.cache_entries(cache)] == [paths[1]]
    assert not any(d.name.startswith(paths[0].stem + ".") for d in cache.iterdir())  # library folder gone too
    # the survivor loads from disk; a removed one compiles again (no error)
    _forget()
    cmp.compiled(_fn(1), jit=True)
    assert cmp.last_compile_stats()["route"] == "disk"
    cmp.compiled(_fn(0), jit=True)
    assert cmp.last_compile_stats()["route"] == "compiled"
    x = np.array([0.1, -0.2, 0.3])
    np.testing.assert_array_equal(np.asarray(cmp.compiled(_fn(0), jit=True)(x)), np.asarray(_fn(0)(x)))


def test_a_disk_hit_counts_as_a_use(cache):
    path = _compile(0)
    _set_age(path, 3600.0)
    old = path.stat().st_mtime
    _forget()
    cmp.compiled(_fn(0), jit=True)
    assert cmp.last_compile_stats()["route"] == "disk"
    assert path.stat().st_mtime > old + 3000


def test_older_than_removes_unused_entries_only(cache):
    old, new = _compile(0), _compile(1)
    _set_age(old, 40 * 86400.0)
    res = cmp.prune_cache(older_than_s=30 * 86400.0, folder=cache)
    assert res.removed == 1 and not old.exists() and new.exists()


def test_the_cache_limit_is_kept_automatically(cache, monkeypatch):
    first = _compile(0)
    one = cmp.cache_entries(cache)[0].size_bytes
    _set_age(first, 600.0)
    # a limit that holds one entry but not two: compiling the second evicts the first, never the new one
    monkeypatch.setenv("IPMC_CACHE_MAX_MB", repr(1.5 * one / 2**20))
    second = _compile(1)
    assert second.exists() and not first.exists()
    assert [e.path for e in cmp.cache_entries(cache)] == [second]


def test_limit_variable_values(monkeypatch, capsys):
    monkeypatch.delenv("IPMC_CACHE_MAX_MB", raising=False)
    assert cmp.cache_max_bytes() == int(cmp.DEFAULT_CACHE_MAX_MB * 2**20)
    monkeypatch.setenv("IPMC_CACHE_MAX_MB", "0")
    assert cmp.cache_max_bytes() is None
    monkeypatch.setenv("IPMC_CACHE_MAX_MB", "250")
    assert cmp.cache_max_bytes() == 250 * 2**20
    cmp._reported.clear()
    for bad in ("lots", "-5", "nan"):
        monkeypatch.setenv("IPMC_CACHE_MAX_MB", bad)
        assert cmp.cache_max_bytes() == int(cmp.DEFAULT_CACHE_MAX_MB * 2**20)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all("IPMC_CACHE_MAX_MB" in line and "positive" in line for line in err)


def test_leftovers_old_orphans_go_young_ones_stay(cache):
    path = _compile(0)
    [entry] = cmp.cache_entries(cache)
    live = entry.folders[0]
    # the loser of a compile race: a second complete library folder the entry does not link to
    loser = cache / (path.stem + ".zzzzzzzz")
    shutil.copytree(live, loser)
    # a compile interrupted long ago, one running now, a stale temporary and a dangling alias
    old_orphan = cache / "f9-0123456789abcdef0123456789abcdef.abcdefgh"
    old_orphan.mkdir()
    (old_orphan / "lib.so").write_bytes(b"x" * 100)
    young_orphan = cache / "f8-0123456789abcdef0123456789abcdef.ijklmnop"
    young_orphan.mkdir()
    stale_tmp = cache / ".f7-tmp"
    stale_tmp.write_bytes(b"partial")
    dangling = cache / "recipe-deadbeef.txt"
    dangling.write_text("gone-0000.casadi\n")
    for p in (old_orphan, stale_tmp):
        _set_age(p, 2 * 86400.0)
    res = cmp.prune_cache(folder=cache)
    assert res.removed == 0 and res.remaining == 1
    assert not loser.exists() and live.exists()
    assert not old_orphan.exists() and not stale_tmp.exists() and not dangling.exists()
    assert young_orphan.exists()  # may be another process's compile in progress
    assert res.freed_bytes >= 100
    _forget()
    cmp.compiled(_fn(0), jit=True)
    assert cmp.last_compile_stats()["route"] == "disk"  # the entry still loads: its own library was kept
    res = cmp.clear_cache(cache)
    assert res.remaining == 0 and not any(cache.iterdir())


def test_prune_refuses_negative_targets(cache):
    from ipmc_opt.errors import InputError

    with pytest.raises(InputError, match="at least 0"):
        cmp.prune_cache(max_bytes=-1, folder=cache)
    with pytest.raises(InputError, match="at least 0"):
        cmp.prune_cache(older_than_s=-1.0, folder=cache)


def test_cli_info_prune_clear(cache, capsys):
    _compile(0)
    old = _compile(1)
    _set_age(old, 10 * 86400.0)
    assert ipmc_cli.main(["cache", "info"]) == 0
    out = capsys.readouterr().out
    assert str(cache) in out and "entries     : 2" in out and "limit 1024.0 MB" in out
    assert ipmc_cli.main(["cache", "prune", "--older-than", "5"]) == 0
    assert "removed 1 entries" in capsys.readouterr().out
    assert not old.exists()
    assert ipmc_cli.main(["cache", "clear"]) == 0
    assert "1 left" not in capsys.readouterr().out
    assert cmp.cache_entries(cache) == []
    assert ipmc_cli.main(["cache", "info"]) == 0
    assert "entries     : 0" in capsys.readouterr().out


@pytest.mark.parametrize("argv, needle", [
    (["cache", "prune", "--max-size", "-3"], "negative"),
    (["cache", "prune", "--older-than", "nan"], "older-than"),
    (["cache", "info", "--max-size", "10"], "go with 'ipmc cache prune'"),
])
def test_cli_bad_input_is_exit_2(cache, capsys, argv, needle):
    assert ipmc_cli.main(argv) == 2
    assert needle in capsys.readouterr().err
