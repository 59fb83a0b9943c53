"""Batch identification of a lot: serial in-process vs a Dask LocalCluster on all cores, in one run.

The lot is made by ``examples/make_example_lot.py``: ``--samples`` strips (16 by
default, no outliers, no corrupt file), one 3 s record at 100 Hz each (current
and displacement), three free parameters (c_A, r_c, alpha_0), simulated with
the fit's discretisation. The same `identification.batch.run_batch` call runs

1. serially (``scheduler="none"``), in this process: the CasADi graphs are
   built once here, on the first sample, as a real serial run does;
2. on a `distributed.LocalCluster` with one single-threaded worker process per
   core (``--workers``, default all cores): each worker builds its graphs on
   its first sample. The cluster's start-up is timed separately and the ratio
   is given with and without it.

The results must be identical (same per-sample seeds); the benchmark checks
it. Per-task overhead: ``--tasks`` trivial tasks through `ipmc_opt.parallel.Runner`
on the same cluster (time per task) and, for the batch, cluster wall time
minus the fit time per worker. Where the time goes: the tasks' own phase
timers (`identification.batch.fit_sample`: imports of a fresh worker, reading,
graph building, Jacobian and simulation evaluations, the rest) and their CPU
time, summed over the lot, serially and on the workers side by side. Equal
work shows as equal CPU time; on a machine that other jobs load, the wall
times (and the ratio) are not the code's, the CPU times much less so.

Run from the repository root: ``python benchmarks/batch.py [--samples 16] [--workers N]``.
Wall times depend on the machine's load; quote them with the load.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import tempfile
import time
from pathlib import Path

from identification.batch import BatchOptions, run_batch
from ipmc_opt.parallel import Runner, default_workers

ROOT = Path(__file__).resolve().parents[1]
FREE = ("c_A", "r_c", "alpha_0")


def _lot(folder: Path, n: int, seconds: float) -> list[str]:
    spec = importlib.util.spec_from_file_location("make_example_lot", ROOT / "examples" / "make_example_lot.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # one step record of `seconds` at 100 Hz (the lot generator's default is the tests' 3 s)
    records = (("step", mod.example._steps(seconds, [(0.2, 1.5), (0.55 * seconds, -1.0)])),)
    mod.write_lot(folder, n_samples=n, outliers={}, corrupt=False, n_segments=10, substeps=1, records=records)
    return sorted(str(p) for p in folder.glob("*.csv"))


def _samples_per_record(path: str) -> int:
    """Rows of numbers in a CSV record (what the fits really see)."""
    with open(path, encoding="utf-8") as fh:
        rows = [line for line in fh if line.strip() and not line.lstrip().startswith("#")]
    return len(rows) - 1  # the column header


def _cpu_of_processes() -> dict:
    """CPU time [s] (user + system) of this process and of each of its live child processes."""
    import psutil

    me = psutil.Process()
    out = {"this process": sum(me.cpu_times()[:2])}
    for p in me.children(recursive=True):
        try:
            out[str(p.pid)] = sum(p.cpu_times()[:2])
        except psutil.Error:  # ended in between
            pass
    out["total"] = sum(out.values())
    return out


#: Phases of `identification.batch.fit_sample`, in the order printed.
PHASES = ("import", "read", "build", "jacobian", "simulation", "other")


def _phase_totals(batch) -> dict:
    totals = {k: sum(s.get("phases", {}).get(k, 0.0) for s in batch.samples) for k in PHASES}
    totals["wall"] = sum(s["seconds"] for s in batch.samples)
    totals["cpu"] = sum(s.get("cpu_seconds", 0.0) for s in batch.samples)
    return totals


def _values(batch) -> dict:
    return {s["sample"]: {n: e["value"] for n, e in s["parameters"].items()} for s in batch.samples}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; return the exit status (1 when the results differ)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=16, help="strips in the lot (default 16)")
    ap.add_argument("--workers", type=int, default=default_workers(), help="LocalCluster workers (default: all cores)")
    ap.add_argument("--tasks", type=int, default=200, help="trivial tasks for the per-task overhead (default 200)")
    ap.add_argument("--seconds", type=float, default=30.0,
                    help="record length per strip [s] at 100 Hz (default 30: a fit of about a second, as in a lab "
                         "lot; 3 s fits take ~0.1 s and measure mostly the cluster's overhead)")
    args = ap.parse_args(argv)
    if not (args.seconds > 0.1 and args.samples >= 1 and args.workers >= 1 and args.tasks >= 1):
        ap.error("--seconds must exceed 0.1 and --samples, --workers, --tasks be at least 1")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        files = _lot(tmp / "lot", args.samples, args.seconds)
        start = json.loads((tmp / "lot" / "start.json").read_text())
        options = BatchOptions(free=FREE, start=start)
        # counted in the written file, so the line states what was fitted, whatever the options said
        print(f"lot: {args.samples} strips, 1 record of {_samples_per_record(files[0])} samples each "
              f"(--seconds {args.seconds:g} at 100 Hz), {len(FREE)} free parameters; "
              f"{os.cpu_count()} cores, {args.workers} workers")

        t0, c0 = time.perf_counter(), _cpu_of_processes()
        serial = run_batch(files, tmp / "serial", options, scheduler="none")
        t_serial = time.perf_counter() - t0
        cpu_serial_all = _cpu_of_processes()["total"] - c0["total"]
        fit_seconds = sum(s["seconds"] for s in serial.samples)

        t0 = time.perf_counter()
        with Runner(scheduler="local", workers=args.workers, progress=False) as run:
            t_start = time.perf_counter() - t0
            address = run.cluster.scheduler_address
            t1, c1 = time.perf_counter(), _cpu_of_processes()
            dask = run_batch(files, tmp / "dask", options, scheduler=address)
            t_dask = time.perf_counter() - t1
            c2 = _cpu_of_processes()
            # Per-task overhead: trivial tasks, submit to result, on the same (warm) cluster.
            t2 = time.perf_counter()
            outs = list(run.map(abs, list(range(-args.tasks, 0))))
            t_trivial = time.perf_counter() - t2
            assert all(o.ok for o in outs)
        t_total = time.perf_counter() - t0
    t3 = time.perf_counter()
    with Runner(scheduler="none", progress=False) as run:
        list(run.map(abs, list(range(-args.tasks, 0))))
    t_trivial_serial = time.perf_counter() - t3
    same = _values(serial) == _values(dask)
    print(f"serial (in-process)           : {t_serial:7.2f} s   ({fit_seconds:.2f} s in the fits)")
    print(f"LocalCluster start-up         : {t_start:7.2f} s")
    print(f"LocalCluster batch            : {t_dask:7.2f} s   ratio serial / cluster {t_serial / t_dask:5.2f}x")
    print(f"LocalCluster incl. start/close: {t_total - t_trivial:7.2f} s   ratio {t_serial / (t_total - t_trivial):5.2f}x")
    print(f"per-task overhead (trivial)   : {1e3 * t_trivial / args.tasks:7.2f} ms/task on the cluster, "
          f"{1e3 * t_trivial_serial / args.tasks:.3f} ms/task serial")
    dask_fit = sum(s["seconds"] for s in dask.samples)
    cpu_serial = sum(s.get("cpu_seconds", 0.0) for s in serial.samples)
    cpu_dask = sum(s.get("cpu_seconds", 0.0) for s in dask.samples)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"batch overhead                : {t_dask - dask_fit / args.workers:7.2f} s (cluster wall - fit time / workers; "
          f"fits took {dask_fit:.2f} s on the workers vs {fit_seconds:.2f} s serially)")
    print(f"CPU time in the fits          : {cpu_serial:7.2f} s serial, {cpu_dask:.2f} s on the workers "
          f"(equal work: a wall-time ratio below the worker count is contention; load average {load:.1f})")
    ser, par = _phase_totals(serial), _phase_totals(dask)
    print("time per phase, summed over the lot [s]   serial   workers   workers - serial")
    for k in PHASES + ("wall", "cpu"):
        label = {"wall": "task wall time", "cpu": "task CPU time"}.get(k, k)
        print(f"  {label:<38} {ser[k]:7.2f}   {par[k]:7.2f}   {par[k] - ser[k]:+7.2f}")
    # Every process of the run: this one (client, scheduler, nannies) and the workers. On an
    # idle machine the batch cannot be faster than its CPU time over the cores, so the CPU-bound
    # ratio is the wall-time ratio the code allows there (balance and latency aside).
    per = {k: c2[k] - c1.get(k, 0.0) for k in c2 if k != "total"}
    workers_cpu = sorted((v for k, v in per.items() if k != "this process"), reverse=True)
    cluster_all = sum(per.values())
    print(f"CPU of all processes in the batch: serial {cpu_serial_all:.2f} s; cluster {cluster_all:.2f} s "
          f"(this process: client, scheduler, nannies {per.get('this process', 0.0):.2f} s; workers "
          f"{', '.join(f'{v:.2f}' for v in workers_cpu[:args.workers])} s)")
    print(f"CPU-bound ratio               : {cpu_serial_all / (cluster_all / args.workers):5.2f}x "
          f"(serial CPU / (cluster CPU / {args.workers} cores): the wall-time ratio an idle machine allows); "
          f"{cpu_serial_all / max(workers_cpu[0], 1e-9):.2f}x against the busiest worker's CPU")
    print(f"results identical to serial   : {same}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
