"""ipmc_opt.compile: compiled functions, the on-disk cache and the VM fallback.

Every test uses its own cache folder (IPMC_CACHE_DIR), so results never depend
on what an earlier run left in the user's cache. The graph under test is the
real model step (n = 6, small enough to compile in about a second).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ipmc_cli
import ipmc_opt
from ipmc_opt import compile as cmp
from ipmc_opt import model as mdl

pytestmark = pytest.mark.skipif(cmp.find_compiler() is None, reason="needs a C compiler")


def _raw_step(n: int = 6, segments: bool = False) -> ca.Function:
    """The model step as a plain VM function (not through the compile cache)."""
    return mdl._step_function.__wrapped__(n, 2, segments, False, False, 1)


def _args(n: int = 6, u: float = 1.5):
    rng = np.random.default_rng(3)
    carry = np.zeros(3 * n + 13)
    carry[:n] = 0.2 * rng.standard_normal(n)
    return [carry, u, ipmc_opt.Parameters.reference().vector(), ipmc_opt.Geometry.reference().vector(), 1e-3]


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
    """Drop every in-process copy, so each test sees only its own cache folder."""
    for memo in (cmp._loaded, cmp._reported, cmp._by_recipe):
        memo.clear()
    mdl._step_function.cache_clear()
    mdl._sensitivity_step.cache_clear()


def test_compiled_equals_vm_to_rounding_and_keeps_derivatives(cache):
    vm = _raw_step(6, segments=True)
    fast = cmp.compiled(vm)
    assert cmp.last_compile_stats()["route"] == "compiled"
    assert fast.name_in() == vm.name_in() and fast.name_out() == vm.name_out()
    for u in (-2.5, 0.0, 1.5, 3.0):
        for a, b in zip(vm(*_args(6, u)), fast(*_args(6, u))):
            a, b = np.asarray(a), np.asarray(b)
            assert np.all(np.isfinite(b))
            np.testing.assert_allclose(b, a, rtol=1e-14, atol=1e-300)
    # Derivatives still come from the graph: forward mode through the compiled function.
    x = ca.MX.sym("carry", vm.size1_in(0))
    args = _args(6)
    jv = ca.Function("jv", [x], [ca.jacobian(vm(x, *args[1:])[0], x)])(args[0])
    jf = ca.Function("jf", [x], [ca.jacobian(fast(x, *args[1:])[0], x)])(args[0])
    np.testing.assert_allclose(np.asarray(jf), np.asarray(jv), rtol=1e-13, atol=1e-300)


def test_model_default_is_compiled_and_matches_vm(cache):
    t = np.arange(400) * 1e-3
    V = 2.0 * np.sign(np.sin(2 * np.pi * 5 * t))
    fast = ipmc_opt.IPMCModel(n_segments=6)
    assert fast.jit == "auto"
    slow = ipmc_opt.IPMCModel(n_segments=6, jit=False)
    a, b = fast.simulate(t, V), slow.simulate(t, V)
    for k in ("current", "displacement", "blocked_force"):
        np.testing.assert_allclose(getattr(a, k), getattr(b, k), rtol=1e-12, atol=1e-12 * np.ptp(getattr(b, k)))
    sf = fast.sensitivity_function(t.size, "p", ("current", "displacement"), laser_at_tip=True)
    sv = slow.sensitivity_function(t.size, "p", ("current", "displacement"), laser_at_tip=True)
    x0 = np.zeros(fast.n_states)
    p, g = ipmc_opt.Parameters.reference().vector(), ipmc_opt.Geometry.reference().vector()
    for a, b in zip(sf(V[None, :], p, g, 1e-3, x0), sv(V[None, :], p, g, 1e-3, x0)):
        a, b = np.asarray(a), np.asarray(b)
        scale = np.max(np.abs(b), axis=1, keepdims=True) + 1e-300
        assert np.max(np.abs(a - b) / scale) < 1e-11
    assert any(cache.glob("ipmc_sens_step-*.casadi")) and any(cache.glob("ipmc_step-*.casadi"))


def test_cache_hit_is_at_least_10x_faster_than_a_compile(cache):
    vm = _raw_step(6)
    t0 = time.perf_counter()
    cmp.compiled(vm)
    t_compile = time.perf_counter() - t0
    assert cmp.last_compile_stats()["route"] == "compiled"
    cmp._loaded.clear()  # forget the in-process copy: the next call must load from disk
    t0 = time.perf_counter()
    hit = cmp.compiled(vm)
    t_hit = time.perf_counter() - t0
    assert cmp.last_compile_stats()["route"] == "disk"
    np.testing.assert_array_equal(np.asarray(hit(*_args())[1]), np.asarray(vm(*_args())[1]))
    assert t_compile >= 10 * t_hit, f"compile {t_compile:.3f} s, cache hit {t_hit:.3f} s"


def test_second_process_loads_from_the_cache(cache):
    code = textwrap.dedent("""
        import ipmc_opt.model as m
        from ipmc_opt.compile import compiled, last_compile_stats
        compiled(m._step_function.__wrapped__(6, 2, False, False, False, 1))
        print(last_compile_stats()["route"])
    """)
    env = dict(os.environ, IPMC_CACHE_DIR=str(cache))
    routes = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout.split()
              for _ in range(2)]
    assert routes == [["compiled"], ["disk"]]


def test_corrupt_cache_entry_is_rebuilt(cache):
    vm = _raw_step(6)
    cmp.compiled(vm)
    entry = Path(cmp.last_compile_stats()["path"])
    data = entry.read_bytes()
    entry.write_bytes(data[: len(data) // 2])  # a truncated entry, e.g. a full disk
    cmp._loaded.clear()
    again = cmp.compiled(vm)
    assert cmp.last_compile_stats()["route"] == "compiled"
    np.testing.assert_array_equal(np.asarray(again(*_args())[0]), np.asarray(vm(*_args())[0]))
    cmp._loaded.clear()
    cmp.compiled(vm)
    assert cmp.last_compile_stats()["route"] == "disk"


def test_no_compiler_falls_back_with_one_stderr_line(tmp_path):
    """Hide the compiler (empty PATH, CC unset): the model runs in the VM and says so once."""
    code = textwrap.dedent("""
        import numpy as np, ipmc_opt
        m = ipmc_opt.IPMCModel(n_segments=6)
        t = np.arange(200) * 1e-3
        r = m.simulate(t, np.ones_like(t))
        m.sensitivity_function(200, "p", ("current",))
        print(float(r.current[-1]))
    """)
    env = {k: v for k, v in os.environ.items() if k not in ("CC", "IPMC_JIT")}
    env.update(PATH=str(tmp_path / "empty"), IPMC_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "no C compiler" in lines[0] and "virtual machine" in lines[0], proc.stderr
    ref = ipmc_opt.IPMCModel(n_segments=6, jit=False).simulate(np.arange(200) * 1e-3, np.ones(200))
    assert float(proc.stdout) == pytest.approx(float(ref.current[-1]), rel=1e-14)


def test_failed_compile_and_unwritable_cache_fall_back(cache, tmp_path, monkeypatch, capsys):
    vm = _raw_step(6)
    # A "compiler" that always fails.
    bad = tmp_path / "badcc"
    bad.write_text("#!/bin/sh\necho 'badcc: refusing to compile' >&2\nexit 1\n")
    bad.chmod(0o755)
    monkeypatch.setenv("CC", str(bad))
    out = cmp.compiled(vm)
    assert out is vm and cmp.last_compile_stats()["route"] == "vm"
    err = capsys.readouterr().err
    assert "compiling ipmc_step" in err and "virtual machine" in err
    # A cache folder that cannot be created (its parent is a file).
    monkeypatch.delenv("CC")
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("IPMC_CACHE_DIR", str(blocker / "cache"))
    out = cmp.compiled(vm)
    assert out is vm and cmp.last_compile_stats()["route"] == "vm"
    assert "cannot write the compile cache" in capsys.readouterr().err


def test_recipe_hit_skips_the_graph_build(cache):
    calls = []

    def build():
        calls.append(1)
        return _raw_step(6)

    first = cmp.compiled_recipe(("test-step", 6), build, "auto", [mdl.__file__])
    assert cmp.last_compile_stats()["route"] == "compiled" and len(calls) == 1
    _forget()
    again = cmp.compiled_recipe(("test-step", 6), build, "auto", [mdl.__file__])
    assert cmp.last_compile_stats()["route"] == "disk" and len(calls) == 1
    np.testing.assert_array_equal(np.asarray(again(*_args())[0]), np.asarray(first(*_args())[0]))
    # Another recipe (or an edited source file) is another key: built again.
    cmp.compiled_recipe(("test-step", 6, "other"), build, "auto", [mdl.__file__])
    assert len(calls) == 2


def test_jit_false_and_env_switch_keep_the_vm(cache, monkeypatch):
    vm = _raw_step(6)
    assert cmp.compiled(vm, jit=False) is vm
    monkeypatch.setenv("IPMC_JIT", "0")
    assert cmp.compiled(vm) is vm
    assert not cache.exists()
    with pytest.raises(ipmc_opt.InputError, match="jit"):
        ipmc_opt.IPMCModel(jit="yes")


# ---------------------------------------------------------------- the cache's size: pruning and ``ipmc cache``
# Tiny SX graphs compiled with jit=True (about 0.3 s each) exercise the real files the cache writes:
# serialised function, library folder, recipe alias.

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
