"""Cell microgripper: two opposed IPMC strips closing on an object (docs/devices.md (d)).

Two identical strips face each other across an initial gap ``g_0`` between
their tool tips (at the contact point s_f). An object of size ``s`` centred in
the gap is touched when each tip has moved ``d = (g_0 - s) / 2``; from then on
each jaw presses with the strip's force-displacement law

    F = k_b (y_free(V) - d)        (rigid object, y_free > d; else 0)

Compliance in series with the strip -- an object of stiffness k_o (both jaws
squeeze it, so each side sees 2 k_o) and/or a compliant tool tip (a flexure of
stiffness k_t between strip and jaw) -- enters through the model's contact law
(`ipmc_opt.equations.contact_force`): ``F = k_b k_m x / (k_b + k_m)`` with
``x = y_free - d`` and ``1/k_m = 1/k_t + 1/(2 k_o)``.

`design_for_band` sizes the gap and either the strip width or the tool-tip
stiffness so the grip force stays in a safe band (soft cells: a few uN) over
a working voltage range and a range of object sizes: the force is linear in
the jaw stiffness and in the gap, so the two worst corners fix both; a Newton
solve on the exact CasADi chain then absorbs what is not linear (the small
width dependence of the electrode drop).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ipmc_opt import equations as eq
from ipmc_opt.fileio import JSONResultMixin
from ipmc_opt.errors import InputError, check_positive, check_range
from ipmc_opt.parameters import PARAM_NAMES

from .device import SampledDevice
from .strip import StripActuator, _voltage_array

__all__ = ["GripperDesign", "Microgripper", "design_for_band"]


@dataclass
class GripperDesign(JSONResultMixin):
    """Result of `design_for_band` (SI units).

    Attributes
    ----------
    width : float
        Strip width W [m].
    tip_stiffness : float or None
        Tool-tip flexure stiffness k_t [N/m] (None: rigid tip).
    gap : float
        Initial tip gap g_0 [m].
    k_b : float
        Tip stiffness of each strip [N/m].
    force_band : tuple
        Safe band (F_min, F_max) [N].
    voltage_range : tuple
        Working voltages (V_lo, V_hi) [V].
    size_range : tuple
        Object sizes (s_min, s_max) [m].
    corner_forces : dict
        Grip force at the four (V, s) corners [N], keys like ``"V=1.5,s=min"``.
    min_force, max_force : float
        Smallest and largest grip force over the working range [N].
    feasible : bool
        Whether the band holds over the whole range with the object insertable
        (g_0 > s_max at 0 V).
    message : str
        Why it is infeasible, or "ok".
    newton_residual : float
        Final residual of the sizing equations [N].
    """

    width: float
    tip_stiffness: float | None
    gap: float
    k_b: float
    force_band: tuple
    voltage_range: tuple
    size_range: tuple
    corner_forces: dict = field(default_factory=dict)
    min_force: float = math.nan
    max_force: float = math.nan
    feasible: bool = False
    message: str = ""
    newton_residual: float = math.nan

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)

    def __str__(self) -> str:
        lo, hi = self.force_band
        return "\n".join([
            f"Microgripper design ({'feasible' if self.feasible else 'INFEASIBLE: ' + self.message})",
            f"  strip width W      = {1e3 * self.width:.4g} mm",
            "  tool-tip stiffness = " + ("rigid" if self.tip_stiffness is None else f"{self.tip_stiffness:.4g} N/m"),
            f"  initial gap g_0    = {1e6 * self.gap:.4g} um",
            f"  tip stiffness k_b  = {self.k_b:.4g} N/m",
            f"  safe band          = [{1e6 * lo:.3g}, {1e6 * hi:.3g}] uN over V in "
            f"[{self.voltage_range[0]:g}, {self.voltage_range[1]:g}] V, s in "
            f"[{1e6 * self.size_range[0]:.4g}, {1e6 * self.size_range[1]:.4g}] um",
            f"  grip force range   = [{1e6 * self.min_force:.4g}, {1e6 * self.max_force:.4g}] uN",
        ])


class Microgripper(SampledDevice):
    """Two opposed IPMC strips gripping an object.

    Parameters
    ----------
    strip : StripActuator
        The strip used for both jaws (contact point = its force position).
    gap : float
        Initial gap g_0 between the tool tips at 0 V [m].
    object_stiffness : float, optional
        Stiffness k_o of the object [N/m]; None (default) for a rigid object.
    tip_stiffness : float, optional
        Stiffness k_t of a compliant tool tip between strip and jaw [N/m];
        None (default) for a rigid tip.
    object_size : float, optional
        Size s of the gripped object in the sampled plant (`step_function`) [m] (default 0).

    Notes
    -----
    A `design.device.SampledDevice`: both jaws are driven with the same
    voltage and are alike, so one strip state carries the pair; the jaws are
    quasi-static (read from the strip state through the contact law),
    constants ``[g_0, s, k_o, k_t]`` (k <= 0: rigid); the output ``current`` is
    drawn by both strips together.
    """

    outputs = ("grip_force", "jaw_travel", "current")
    output_units = ("N", "m", "A")

    def __init__(self, strip: StripActuator, gap: float, object_stiffness: float | None = None,
                 tip_stiffness: float | None = None, object_size: float = 0.0) -> None:
        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        self.strip = strip
        self.gap = check_positive("gap", gap, "m")
        self.object_stiffness = None if object_stiffness is None else check_positive("object_stiffness", object_stiffness, "N/m")
        self.tip_stiffness = None if tip_stiffness is None else check_positive("tip_stiffness", tip_stiffness, "N/m")
        self.object_size = check_range("object_size", object_size, 0.0, math.inf, unit="m")

    def __repr__(self) -> str:
        return (f"Microgripper(gap={self.gap!r}, object_stiffness={self.object_stiffness!r}, "
                f"tip_stiffness={self.tip_stiffness!r})")

    def grip_function(self) -> ca.Function:
        """CasADi Function ``(V, s, g_0, k_o, k_t, p, g) -> (F, d)`` of one jaw.

        ``F`` grip force [N] (0 without contact), ``d = (g_0 - s)/2`` the tip
        travel to contact [m]. ``k_o`` <= 0 means a rigid object, ``k_t`` <= 0
        a rigid tool tip. Differentiable in every input away from the contact
        onset y_free = d.
        """
        return _grip_function(self.strip.n_segments)

    def grip_force(self, voltage, object_size):
        """Grip force [N] per jaw at voltage(s) [V] and object size(s) [m] (broadcast).

        Parameters
        ----------
        voltage : float or array_like
            Drive voltage of both strips [V].
        object_size : float or array_like
            Object size s [m], 0 <= s.
        """
        v = _voltage_array(voltage, "voltage")
        s = np.asarray(object_size, dtype=float)
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise InputError(f"object_size = {object_size!r} must be finite and >= 0 [m]")
        v, s = np.broadcast_arrays(v, s)
        f = self.grip_function().map(max(v.size, 1))
        k_o = -1.0 if self.object_stiffness is None else self.object_stiffness
        k_t = -1.0 if self.tip_stiffness is None else self.tip_stiffness
        F, _ = f(v.reshape(1, -1), s.reshape(1, -1), self.gap, k_o, k_t, self.strip.p_vector, self.strip.g_vector)
        out = np.asarray(F).reshape(v.shape)
        return float(out) if out.ndim == 0 else out

    def force_map(self, voltages, sizes) -> np.ndarray:
        """Grip force [N] on the grid ``voltages`` x ``sizes`` (rows: voltage)."""
        V, S = np.meshgrid(np.asarray(voltages, float), np.asarray(sizes, float), indexing="ij")
        return self.grip_force(V, S)

    # ---- dynamics (the `SampledDevice` protocol) ---------------------------------------
    def constants(self) -> np.ndarray:
        """``[g_0, s, k_o, k_t]`` (SI; -1 marks a rigid object or tip)."""
        return np.array([self.gap, self.object_size, -1.0 if self.object_stiffness is None else self.object_stiffness,
                         -1.0 if self.tip_stiffness is None else self.tip_stiffness])

    @staticmethod
    def build_step(n: int, iterations: int) -> ca.Function:
        """``(x, u, c[4], p, g, dt) -> (x_next, [F, jaw travel, current])`` of one jaw (both alike)."""
        from .device import quasi_static_step

        def load(y_free, k_b, c, current):
            F, _ = _jaw_force(y_free, k_b, c[0], c[1], c[2], c[3])
            # The jaw moves freely until contact, then the strip is held back by F / k_b.
            return ca.vertcat(F, y_free - F / k_b, 2 * current)

        return quasi_static_step("gripper_step", n, iterations, 4, load)


def design_for_band(strip: StripActuator, force_band: tuple[float, float], voltage_range: tuple[float, float],
                    size_range: tuple[float, float], margin: float = 0.1, vary: str = "width",
                    iterations: int = 20) -> tuple[Microgripper, GripperDesign]:
    """Size a microgripper whose grip force stays in a safe band.

    The gap g_0 and either the width W of ``strip`` (``vary="width"``) or the
    stiffness k_t of a compliant tool tip (``vary="tip_stiffness"``: the strip
    stays as given, a flexure softens the jaw) are chosen so that the two worst
    corners sit just inside the band: the weakest grip (lowest voltage,
    smallest object) at ``F_min (1 + margin)`` and the strongest (highest
    voltage, largest object) at ``F_max (1 - margin)``. Force is monotonic in
    voltage and object size, so the band then holds over the whole working
    range. The corners are linear in (k_b, k_b g_0) up to the electrode
    drop's weak width dependence; Newton's method on the exact CasADi chain
    solves them to round-off.

    Parameters
    ----------
    strip : StripActuator
        Strip whose length, thickness and material are kept (and its width,
        unless ``vary="width"``).
    force_band : (float, float)
        Safe grip force per jaw (F_min, F_max) [N], 0 < F_min < F_max.
    voltage_range : (float, float)
        Working voltages (V_lo, V_hi) [V], 0 < V_lo < V_hi <= 3.
    size_range : (float, float)
        Object sizes (s_min, s_max) [m], 0 <= s_min <= s_max.
    margin : float
        Relative distance of the corners from the band edges, in [0, 0.5).
    vary : str
        ``"width"`` or ``"tip_stiffness"``: what sets the jaw stiffness.
    iterations : int
        Newton steps.

    Returns
    -------
    gripper : Microgripper
        The sized gripper (its strip has the new width).
    design : GripperDesign
        Numbers, corner forces and feasibility.
    """
    F_min, F_max = (check_positive("force_band", f, "N") for f in force_band)
    if F_min >= F_max:
        raise InputError(f"force_band = {force_band!r}: F_min must be below F_max [N]")
    V_lo, V_hi = (check_range("voltage_range", v, 0.0, 3.0, unit="V") for v in voltage_range)
    if not 0 < V_lo < V_hi:
        raise InputError(f"voltage_range = {voltage_range!r}: need 0 < V_lo < V_hi <= 3 V")
    s_min, s_max = (check_range("size_range", s, 0.0, math.inf, unit="m") for s in size_range)
    if s_min > s_max:
        raise InputError(f"size_range = {size_range!r}: s_min must not exceed s_max [m]")
    margin = check_range("margin", margin, 0.0, 0.5, high_open=True)
    F_lo, F_hi = F_min * (1 + margin), F_max * (1 - margin)
    if F_hi <= F_lo:
        raise InputError(f"margin = {margin!r} leaves no room inside force_band = {force_band!r}; "
                         "use a smaller margin or a wider band")

    if vary not in ("width", "tip_stiffness"):
        raise InputError(f"vary = {vary!r}; choose 'width' or 'tip_stiffness'")

    # Closed-form start: y_free does not depend on the width in the ideal model, and the
    # two corners are linear in the jaw stiffness k and in k g_0.
    st = strip.static_response(np.array([V_lo, V_hi]))
    y_lo, y_hi = st.y_free
    k_jaw = (F_hi - F_lo) / (y_hi - y_lo + (s_max - s_min) / 2)
    gap = s_min + 2 * (y_lo - F_lo / k_jaw)
    if vary == "width":
        start = strip.geometry.width * k_jaw / st.k_b
    else:
        if k_jaw >= st.k_b:
            raise InputError(f"the band needs a jaw stiffness {k_jaw:.3g} N/m above the strip's own "
                             f"k_b = {st.k_b:.3g} N/m; a compliant tip can only soften it: use vary='width'")
        start = 1.0 / (1.0 / k_jaw - 1.0 / st.k_b)

    # Newton on the exact chain in z = (log of the sized stiffness variable, g_0).
    grip = _grip_function(strip.n_segments)
    z = ca.MX.sym("z", 2)
    if vary == "width":
        gvec, k_t = ca.vertcat(strip.g_vector[0], ca.exp(z[0]), *strip.g_vector[2:]), -1.0
    else:
        gvec, k_t = strip.g_vector, ca.exp(z[0])
    r = ca.vertcat(grip(V_lo, s_min, z[1], -1.0, k_t, strip.p_vector, gvec)[0] - F_lo,
                   grip(V_hi, s_max, z[1], -1.0, k_t, strip.p_vector, gvec)[0] - F_hi)
    res_jac = ca.Function("band_newton", [z], [r, ca.jacobian(r, z)])
    zk = np.array([math.log(start), gap])
    for _ in range(iterations):
        rk, Jk = (np.asarray(a, float) for a in res_jac(zk))
        zk = zk - np.linalg.solve(Jk, rk.ravel())
    residual = float(np.max(np.abs(np.asarray(res_jac(zk)[0], float))))
    gap = float(zk[1])
    if vary == "width":
        width, tip = float(math.exp(zk[0])), None
    else:
        width, tip = strip.geometry.width, float(math.exp(zk[0]))

    new_strip = StripActuator(strip.geometry.replace(width=width), strip.params, strip.n_segments)
    message = "ok"
    feasible = True
    if gap <= s_max:
        feasible, message = False, (f"gap g_0 = {gap:.4g} m does not clear the largest object s_max = {s_max:.4g} m "
                                    "at 0 V: the band is too wide for this voltage range (lower F_max/F_min or V_hi/V_lo)")
    # An infeasible gap is kept in the record; the gripper object gets the smallest valid one.
    gripper = Microgripper(new_strip, max(gap, 1e-12), tip_stiffness=tip)
    corners = {}
    for V in (V_lo, V_hi):
        for tag, s in (("min", s_min), ("max", s_max)):
            corners[f"V={V:g},s={tag}"] = gripper.grip_force(V, s)
    # Check the band over the interior too (monotonicity is physics, not an assumption here).
    grid = gripper.force_map(np.linspace(V_lo, V_hi, 11), np.linspace(s_min, s_max, 5))
    lo, hi = float(np.min(grid)), float(np.max(grid))
    if feasible and not (lo >= F_min * (1 - 1e-9) and hi <= F_max * (1 + 1e-9)):
        feasible, message = False, f"grip force range [{lo:.3g}, {hi:.3g}] N leaves the band"
    design = GripperDesign(width=width, tip_stiffness=tip, gap=gap, k_b=new_strip.k_b, force_band=(F_min, F_max),
                           voltage_range=(V_lo, V_hi), size_range=(s_min, s_max), corner_forces=corners,
                           min_force=lo, max_force=hi, feasible=feasible, message=message,
                           newton_residual=residual)
    return gripper, design


# ---------------------------------------------------------------------------------
@lru_cache(maxsize=None)
def _grip_function(n: int) -> ca.Function:
    # Built once per segment count (a dict.setdefault here used to rebuild the graph on every call).
    return _build_grip(n)


def _jaw_force(y_free, k_b, g0, s, k_o, k_t):
    """Grip force of one jaw and its travel to contact (d = (g_0 - s)/2), CasADi expressions."""
    d = (g0 - s) / 2
    excess = ca.fmax(y_free - d, 0)
    # k <= 0 encodes rigid; compliances in series add, then the model's contact law.
    compliance = ca.if_else(k_o > 0, 1 / (2 * ca.fmax(k_o, 1e-300)), 0) + ca.if_else(k_t > 0, 1 / ca.fmax(k_t, 1e-300), 0)
    _, F_soft = eq.contact_force(excess, k_b, 1 / ca.fmax(compliance, 1e-300))
    return ca.if_else(compliance > 0, F_soft, k_b * excess), d


def _build_grip(n: int) -> ca.Function:
    from .strip import static_function

    V, s, g0, k_o, k_t = (ca.SX.sym(name) for name in ("V", "s", "g_0", "k_o", "k_t"))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    out = static_function(n).call({"V": V, "p": p, "g": g})
    F, d = _jaw_force(out["y_free"], out["k_b"], g0, s, k_o, k_t)
    return ca.Function("gripper", [V, s, g0, k_o, k_t, p, g], [F, d], ["V", "s", "g_0", "k_o", "k_t", "p", "g"],
                       ["F", "d"])
