"""Synthetic records of any length, for tests and benchmarks at lab scale.

`synthetic_experiments` simulates K records of one strip with the toolkit's own
model (a multi-sine plus square drive within +-3 V, a different drive per
record) and adds white sensor noise, so a fit of the same model sees exactly
what it can explain. The scale tests (10^5 to 10^6 residuals) and
``benchmarks/identify.py --scaling`` build their data here rather than each
with its own copy.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

import ipmc_opt
from ipmc_opt import InputError, Parameters

from .data import Experiment

__all__ = ["synthetic_experiments", "NOISE"]

#: Sensor noise standard deviations of the shipped example data [SI].
NOISE = {"current_A": 0.2e-3, "displacement_m": 1.5e-6, "force_N": 0.1e-3}


def synthetic_experiments(n_records: int, duration: float, rate: float, params: Parameters | None = None,
                          geometry: ipmc_opt.Geometry | None = None,
                          channels: Sequence[str] = ("current_A", "displacement_m"), n_segments: int = 10,
                          noise: Mapping[str, float] | None = None, seed: int = 0) -> list[Experiment]:
    """Simulated noisy records of one strip.

    Parameters
    ----------
    n_records : int
        Number of records K (record k is driven at ``0.5 + k`` Hz plus a 0.2 Hz
        square wave, clipped to +-3 V).
    duration : float
        Length of each record [s].
    rate : float
        Sampling rate [Hz].
    params : Parameters, optional
        Generating parameters (default: the reference strip).
    geometry : ipmc_opt.Geometry, optional
        Strip (default 30 x 5 x 0.2 mm, laser at the tip).
    channels : sequence of str, optional
        Measured outputs among ``current_A``, ``displacement_m``, ``force_N``.
    n_segments : int, optional
        Model segments of the generating model.
    noise : mapping, optional
        Noise sigma per channel [SI] (default `NOISE`).
    seed : int, optional
        Seed of the noise generator.

    Returns
    -------
    list of Experiment
        ``source`` is ``"synthetic_k"``.
    """
    n = int(round(duration * rate))
    if n_records < 1 or n < 3:
        raise InputError(f"n_records = {n_records} and duration * rate = {n} samples: need at least one record of 3 samples")
    geometry = geometry or ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3)
    params = params or Parameters.reference()
    noise = dict(NOISE if noise is None else noise)
    known = ("current_A", "displacement_m", "force_N")
    bad = [c for c in channels if c not in known]
    if bad:
        raise InputError(f"unknown channel {bad[0]!r}; known: {', '.join(known)}")
    t = np.arange(n) / float(rate)
    model = ipmc_opt.IPMCModel(geometry, n_segments=n_segments)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(n_records)):
        v = np.clip(1.5 * np.sin(2 * np.pi * (0.5 + k) * t) + 0.5 * np.sign(np.sin(2 * np.pi * 0.2 * t + 0.3)), -3.0, 3.0)
        res = model.simulate(t, v, params)
        clean = {"current_A": res.current, "displacement_m": res.displacement, "force_N": res.blocked_force}
        data = {c: clean[c] + noise.get(c, 0.0) * rng.standard_normal(n) for c in channels}
        out.append(Experiment(geometry=geometry, t=t, voltage=v, channels=data, source=f"synthetic_{k}"))
    return out
