"""Reference signals and reference models shared by the device cases."""

from __future__ import annotations

import numpy as np


def first_order_model(dt: float, tau: float) -> tuple[list, list]:
    """First-order desired loop ``T_d(z) = (1 - a)/(z - a)``, ``a = exp(-dt/tau)``, in powers of z."""
    a = float(np.exp(-dt / tau))
    return [1.0 - a], [1.0, -a]


def cosine_step(height: float, at: float, n_samples: int, dt: float, ramp: float = 0.0) -> np.ndarray:
    """``height`` from time ``at`` [s] on, reached by a cosine ramp of ``ramp`` s (0: a plain step)."""
    t = np.arange(int(n_samples)) * dt
    if ramp <= 0:
        return np.where(t >= at, float(height), 0.0)
    s = np.clip((t - at) / ramp, 0.0, 1.0)
    return float(height) * 0.5 * (1 - np.cos(np.pi * s))
