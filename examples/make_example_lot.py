"""Generate a SYNTHETIC production lot of IPMC strips for ``ipmc identify-batch``.

Each sample is one strip of the example set's size A (30 x 5 x 0.2 mm) whose
parameters are drawn from a known population: the generating values of
``examples/make_example_data.py`` (`TRUE_VALUES`) with the `FREE` parameters
varied log-normally by `SPREAD` (relative, one sigma). Each strip gets
`RECORDS` short records (current and laser displacement, 100 Hz, the
example set's sensor noise), written with ``# sample: strip-NN`` so that
``--group-by sample`` finds them. Optional outliers (one parameter multiplied
by a factor) and a corrupt file (a non-numeric cell) test the batch's flags.
The lot's truth goes to ``TRUE_LOT.json`` and a start file (generating values
for the fixed parameters, the reference strip for the free ones) to
``start.json``.

Run from the repository root::

    python examples/make_example_lot.py --out lot-data --samples 12
    ipmc identify-batch lot-data/*.csv --free c_A,r_c,alpha_0 --start lot-data/start.json --out lot/ --plot lot/lot.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import make_example_data as example  # noqa: E402  (the example generator beside this file)

import ipmc_opt  # noqa: E402
from identification.data import Experiment, write_csv  # noqa: E402
from ipmc_opt.fileio import write_json_atomic, write_text_atomic  # noqa: E402

#: Parameters that vary from strip to strip (the others are the generating values).
FREE = ("c_A", "r_c", "alpha_0")
#: Relative (log-normal) spread of the free parameters across the lot, one sigma.
SPREAD = 0.06
#: Records per strip: (file suffix, (t, voltage)); 3 s, steps within +-1.5 V.
RECORDS = (("step", example._steps(3.0, [(0.2, 1.5), (1.6, -1.0)])),)
#: Default outliers: sample index -> (parameter, factor).
OUTLIERS = {3: ("c_A", 1.8), 8: ("alpha_0", 0.6)}


def lot_parameters(n_samples: int, seed: int = 7, outliers: dict[int, tuple[str, float]] | None = None,
                   free: Sequence[str] = FREE, spread: float = SPREAD) -> list[ipmc_opt.Parameters]:
    """Parameters of each strip of the lot (population draw, then the outliers' factors).

    Parameters
    ----------
    n_samples : int
        Number of strips.
    seed : int, optional
        Seed of the population draw.
    outliers : dict, optional
        ``{index: (parameter, factor)}`` (default `OUTLIERS`; ``{}`` for none).
    free : sequence of str, optional
        Varied parameters.
    spread : float, optional
        Relative spread (log-normal sigma).

    Returns
    -------
    list of ipmc_opt.Parameters
    """
    outliers = OUTLIERS if outliers is None else outliers
    rng = np.random.default_rng(seed)
    base = example.true_parameters()
    out = []
    for k in range(n_samples):
        draw = {n: float(base[n]) * float(np.exp(spread * rng.standard_normal())) for n in free}
        if k in outliers:
            name, factor = outliers[k]
            draw[name] *= factor
        out.append(base.replace(**draw))
    return out


def write_lot(out: str | Path, n_samples: int = 12, seed: int = 7, outliers: dict[int, tuple[str, float]] | None = None,
              corrupt: bool = True, n_segments: int = example.N_SEGMENTS, substeps: int = example.SUBSTEPS,
              records: Sequence = RECORDS, free: Sequence[str] = FREE) -> dict[str, Any]:
    """Write the lot's CSV files, TRUE_LOT.json and start.json into ``out``.

    Parameters
    ----------
    out : path-like
        Folder (created).
    n_samples : int, optional
        Number of good-file strips (default 12).
    seed : int, optional
        Seed of the population and of the noise.
    outliers : dict, optional
        See `lot_parameters`.
    corrupt : bool, optional
        Also write ``strip-XX_corrupt.csv`` of one more strip with a
        non-numeric cell (the batch must report it and go on).
    n_segments, substeps : int, optional
        Discretisation of the "true" strip (default: the example set's, finer
        than any fit).
    records : sequence, optional
        ``(suffix, (t, voltage))`` per record of each strip.
    free : sequence of str, optional
        Varied parameters.

    Returns
    -------
    dict
        The content of TRUE_LOT.json (``samples``: name, files, parameters,
        outlier flag).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outliers = OUTLIERS if outliers is None else outliers
    params = lot_parameters(n_samples, seed, outliers, free)
    rng = np.random.default_rng(seed + 1)
    geometry = example.STRIPS["A"]
    truth: dict[str, Any] = {"description": "SYNTHETIC lot (examples/make_example_lot.py), not measurements",
                             "free": list(free), "spread": SPREAD, "samples": []}
    for k, p in enumerate(params):
        name = f"strip-{k + 1:02d}"
        files = []
        for suffix, (t, v) in records:
            clean = example.clean_response(geometry, t, v, p, n_segments=n_segments, substeps=substeps)
            channels = {c: clean[c] + example.NOISE[c] * rng.standard_normal(t.size) for c in ("current_A", "displacement_m")}
            exp = Experiment(geometry=geometry, t=t, voltage=v, channels=channels, metadata={
                "sample": name, "comments": ["SYNTHETIC strip of examples/make_example_lot.py (not a measurement)"]},
                source=f"{name}_{suffix}.csv")
            write_csv(exp, out / f"{name}_{suffix}.csv", precision=8)
            files.append(f"{name}_{suffix}.csv")
        truth["samples"].append({"sample": name, "files": files, "outlier": k in outliers,
                                 "parameters": {n: float(p[n]) for n in free}})
    if corrupt:
        name = f"strip-{n_samples + 1:02d}"
        t, v = records[0][1]
        lines = [f"# sample: {name}", "# length_m: 0.03", "# width_m: 0.005", "# thickness_m: 0.0002",
                 "time_s,voltage_V,current_A,displacement_m"]
        lines += [f"{float(t[i])!r},{float(v[i])!r},0.0,0.0" for i in range(20)]
        lines[12] = f"{float(t[7])!r},{float(v[7])!r},0.0,garbage"
        write_text_atomic(out / f"{name}_corrupt.csv", "\n".join(lines) + "\n")
        truth["corrupt"] = {"sample": name, "files": [f"{name}_corrupt.csv"]}
    ref = ipmc_opt.Parameters.reference()
    start = {n: float(ref[n] if n in free else example.true_parameters()[n]) for n in ipmc_opt.PARAM_NAMES}
    write_json_atomic(out / "start.json", start)
    write_json_atomic(out / "TRUE_LOT.json", truth)
    return truth


def main(argv: list[str] | None = None) -> int:
    """Write a lot; return the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the lot's files")
    ap.add_argument("--samples", type=int, default=12, help="number of strips (default 12)")
    ap.add_argument("--seed", type=int, default=7, help="population and noise seed")
    ap.add_argument("--no-outliers", action="store_true", help="no injected outliers")
    ap.add_argument("--no-corrupt", action="store_true", help="no corrupt file")
    args = ap.parse_args(argv)
    truth = write_lot(args.out, args.samples, args.seed, {} if args.no_outliers else None, not args.no_corrupt)
    print(f"wrote {len(truth['samples'])} strips" + (" and a corrupt file" if "corrupt" in truth else "")
          + f" to {args.out} (truth in TRUE_LOT.json, start values in start.json)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
