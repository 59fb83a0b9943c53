"""Bio-inspired compliant stepper motor: IPMC strips turning a ratchet wheel (docs/devices.md (a)).

Mechanism (a standard ratchet drive; the book's exact geometry is not
available). A toothed wheel of radius R_w with N_t teeth (pitch P = 2 pi/N_t)
is turned by n_a strips. The tip of strip i carries a compliant pawl (stiffness
k_p, in series with the strip: k_eff = k_b k_p/(k_b + k_p)) whose rest position
sits i/n_a of a pitch after strip 0, so the pawls engage the teeth in turn and
one stroke advances the wheel by the step angle Delta = 2 pi/(n_a N_t).

Pawl i pushes the tooth face at rim arc ``f_i`` from its rest position with
the strip's force-displacement law while it is compressed and the face has
not passed the pawl's stroke stop ``s_stop = (1 + overtravel) R_w Delta``:

    F_i = k_eff * softplus(y_free_i - f_i) * sigmoid((s_stop - f_i)/w)

(softplus and sigmoid of width w keep the chain differentiable), where the
face is the first tooth face at or ahead of the pawl tip: the tip is a state
that follows the strip between a rest stop at 0 and the stroke stop, and is
blocked by a face, so a pawl must retract behind a tooth before it can push
it (the one-way action of a ratchet). A passive holding pawl keeps the wheel
from turning back.
Wheel: ``J theta'' = R_w sum F_i - b theta' - tau_load``.

Each strip's free deflection y_free_i(t) comes from the strip's own fixed-step
model (`StripActuator.dynamic_step`), so the maximum step rate is limited by
the charging time the model predicts; the wheel is integrated with
semi-implicit Euler sub-steps inside each strip sample, all in one SX graph
repeated with ``mapaccum``: the whole voltage -> strip -> pawl -> wheel chain
is differentiable.

Static figures use the force law directly: stall torque at the engagement
point ``tau_stall = R_w k_eff y_free(V)`` (the torque of an energised strip
with the wheel held), and running torque ``tau_run = R_w k_eff (y_free(V) -
R_w Delta)``, the largest load under which a stroke still completes a step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ipmc_opt.errors import InputError, check_positive, check_range
from ipmc_opt.fileio import JSONResultMixin
from ipmc_opt.parameters import PARAM_NAMES

from .device import SampledDevice
from .strip import StripActuator, _dynamic_step, smooth_positive, static_function

__all__ = ["STEPPER_FIELDS", "SUBSTEPS", "SteppingResponse", "StepperFigures", "StepperMotor", "stepper_outputs"]

#: Order of the mechanism vector ``m`` of the stepper's CasADi functions.
STEPPER_FIELDS = ("wheel_radius", "n_teeth", "inertia", "damping", "load_torque", "pawl_stiffness",
                  "overtravel", "smoothing")
#: Wheel sub-steps per strip sample.
SUBSTEPS = 5


@dataclass
class SteppingResponse:
    """Time response of the stepper (SI).

    Attributes
    ----------
    t : ndarray
        Sample times [s].
    voltage : ndarray
        Drive voltages, shape (N, n_a) [V].
    angle, angular_velocity : ndarray
        Wheel angle [rad] and rate [rad/s] at the samples.
    pawl_force : ndarray
        Pawl force on the teeth, shape (N, n_a) [N].
    current : ndarray
        Signed sum of the strip currents [A] (antiphase drives cancel in it:
        use `peak_supply_current` for what the supply must deliver).
    step_angle : float
        Nominal step angle 2 pi / (n_a N_t) [rad].
    strip_current : ndarray
        Current of each strip, shape (N, n_a) [A].
    """

    t: np.ndarray
    voltage: np.ndarray
    angle: np.ndarray
    angular_velocity: np.ndarray
    pawl_force: np.ndarray
    current: np.ndarray
    step_angle: float
    strip_current: np.ndarray | None = None

    @property
    def peak_strip_current(self) -> np.ndarray:
        """Peak current magnitude of each strip, max_t |I_i(t)| [A], shape (n_a,)."""
        return np.max(np.abs(self.strip_current), axis=0)

    @property
    def peak_supply_current(self) -> float:
        """Peak total current drawn from the supply, max_t sum_i |I_i(t)| [A].

        Each strip's driver channel draws the magnitude of its current from
        the supply whatever its sign, so the supply sees the sum of the
        magnitudes (the signed sum `current` of antiphase strips is near 0).
        """
        return float(np.max(np.sum(np.abs(self.strip_current), axis=1)))

    @property
    def steps(self) -> np.ndarray:
        """Wheel angle in units of the step angle."""
        return self.angle / self.step_angle

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}


@dataclass
class StepperFigures(JSONResultMixin):
    """Static design figures of a stepper at one drive voltage (SI).

    Attributes
    ----------
    n_strips, n_teeth : int
        n_a and N_t.
    voltage : float
        Drive voltage [V].
    step_angle : float
        2 pi / (n_a N_t) [rad].
    stroke : float
        Rim travel per step R_w * step_angle [m].
    y_free : float
        Strip free deflection at the pawl [m].
    k_eff : float
        Strip and pawl in series [N/m].
    stall_torque : float
        Torque of one energised strip with the wheel held at engagement [N m].
    running_torque : float
        Largest load torque under which a stroke completes a step [N m] (< 0: cannot step).
    charge_time : float
        Time from rest after a voltage step for y_free to pass the stroke stop
        plus the load deflection, from the strip's dynamic model [s] (inf if never).
    release_time : float
        Time after switching such a pulse off (to minus the retract voltage)
        for y_free to fall back behind half the over-travel, where the pawl
        catches its next tooth [s].
    max_step_rate : float
        Largest step rate at which a strip driven by its periodic firing
        pulses (on for one step slot, off for n_a - 1; one strip: half a step
        each) still reaches the stop and retracts in every cycle, from the
        strip's dynamic model [steps/s]. The charging time of the strip sets
        it; the wheel's own inertia can only lower it (`step_rate_sweep`).
    """

    n_strips: int
    n_teeth: int
    voltage: float
    step_angle: float
    stroke: float
    y_free: float
    k_eff: float
    stall_torque: float
    running_torque: float
    charge_time: float
    release_time: float
    max_step_rate: float

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)

    def __str__(self) -> str:
        return "\n".join([
            f"Stepper motor: n_a = {self.n_strips} strips, N_t = {self.n_teeth} teeth, V = {self.voltage:g} V",
            f"  step angle       = {math.degrees(self.step_angle):.4g} deg (stroke {1e3 * self.stroke:.4g} mm)",
            f"  free deflection  = {1e3 * self.y_free:.4g} mm, k_eff = {self.k_eff:.4g} N/m",
            f"  stall torque     = {1e6 * self.stall_torque:.4g} uN m",
            f"  running torque   = {1e6 * self.running_torque:.4g} uN m",
            f"  charge / release = {self.charge_time:.4g} s / {self.release_time:.4g} s "
            f"-> max step rate {self.max_step_rate:.4g} steps/s",
        ])


class StepperMotor(SampledDevice):
    """Ratchet-wheel stepper driven by ``n_strips`` IPMC strips.

    Parameters
    ----------
    strip : StripActuator
        The strip (all n_a strips are identical; contact = its force position).
    n_strips : int
        Number of strips n_a (>= 1).
    n_teeth : int
        Number of teeth N_t (>= 1).
    wheel_radius : float
        R_w [m].
    inertia : float
        Wheel (and load) inertia J [kg m^2].
    damping : float
        Viscous damping b [N m s/rad].
    load_torque : float
        Constant load torque tau_load [N m] opposing forward rotation.
    pawl_stiffness : float
        Stiffness of each compliant pawl k_p [N/m].
    overtravel : float
        Pawl stroke stop beyond one step, as a fraction of the step (default 0.2).
    smoothing : float
        Width of the smoothed contact, as a fraction of the stroke (default 0.01).
    retract_voltage : float
        Voltage magnitude applied (negative) to strips that are not firing, to
        pull their pawls back faster (default 0: short-circuit).

    Notes
    -----
    A `design.device.SampledDevice` with ``n_strips`` drive inputs;
    `simulate` takes voltages of shape (N, n_strips) (e.g. `voltage_sequence`).
    """

    substeps = SUBSTEPS

    def __init__(self, strip: StripActuator, n_strips: int = 2, n_teeth: int = 30, wheel_radius: float = 10e-3,
                 inertia: float = 1.5e-9, damping: float = 1e-7, load_torque: float = 0.0,
                 pawl_stiffness: float = 1.0, overtravel: float = 0.2, smoothing: float = 0.01,
                 retract_voltage: float = 0.0) -> None:
        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        for name, val in (("n_strips", n_strips), ("n_teeth", n_teeth)):
            if not isinstance(val, (int, np.integer)) or val < 1:
                raise InputError(f"{name} = {val!r} is out of range; it must be an integer >= 1")
        self.strip = strip
        self.n_strips = int(n_strips)
        self.n_teeth = int(n_teeth)
        self.wheel_radius = check_positive("wheel_radius", wheel_radius, "m")
        self.inertia = check_positive("inertia", inertia, "kg m^2")
        self.damping = check_range("damping", damping, 0.0, math.inf, unit="N m s/rad")
        self.load_torque = check_range("load_torque", load_torque, -math.inf, math.inf, unit="N m")
        self.pawl_stiffness = check_positive("pawl_stiffness", pawl_stiffness, "N/m")
        self.overtravel = check_range("overtravel", overtravel, 0.0, 1.0, high_open=True)
        self.smoothing = check_range("smoothing", smoothing, 1e-6, 0.2)
        self.retract_voltage = check_range("retract_voltage", retract_voltage, 0.0, 3.0, unit="V")

    def __repr__(self) -> str:
        return f"StepperMotor(n_strips={self.n_strips}, n_teeth={self.n_teeth}, wheel_radius={self.wheel_radius!r})"

    @property
    def step_angle(self) -> float:
        """Step angle 2 pi / (n_a N_t) [rad]."""
        return 2 * math.pi / (self.n_strips * self.n_teeth)

    @property
    def m_vector(self) -> np.ndarray:
        """Mechanism vector in `STEPPER_FIELDS` order."""
        return np.array([float(getattr(self, f)) for f in STEPPER_FIELDS])

    @property
    def k_eff(self) -> float:
        """Strip and pawl in series [N/m]."""
        k_b = self.strip.k_b
        return k_b * self.pawl_stiffness / (k_b + self.pawl_stiffness)

    # ---- statics -------------------------------------------------------------------
    def torque_function(self) -> ca.Function:
        """CasADi Function ``(V, n_a, m[8], p, g) -> (step_angle, stall_torque, running_torque)``.

        ``n_a`` enters as a number here (the static figures are smooth in it),
        so resolution and torque against the number of strips is one call.
        """
        return _torque_function(self.strip.n_segments)

    def figures(self, voltage: float = 1.5, n_strips: int | None = None, dt: float = 2e-3) -> StepperFigures:
        """Static design figures and the charging-limited step rate at ``voltage`` [V].

        Parameters
        ----------
        voltage : float
            Drive voltage of a firing strip [V] (> 0).
        n_strips : int, optional
            Evaluate for another number of strips (default this motor's).
        dt : float
            Sampling step of the charging simulation [s].
        """
        V = check_range("voltage", voltage, 1e-9, 3.0, unit="V")
        n_a = self.n_strips if n_strips is None else int(n_strips)
        if n_a < 1:
            raise InputError(f"n_strips = {n_strips!r} must be >= 1")
        step, stall, run = (float(x) for x in self.torque_function()(V, n_a, self.m_vector, self.strip.p_vector,
                                                                       self.strip.g_vector))
        y_free = float(self.strip.static_response(V).y_free)
        stroke = self.wheel_radius * step
        reach, retract = self._pawl_levels(stroke)
        tc = self.strip.params["r_c"] * self.strip.geometry.thickness * self.strip.params["c_A"]
        t = np.arange(0.0, 30 * tc + 10 * dt, dt)
        y = self.strip.simulate(t, np.full(t.size, V)).blocked_force / self.strip.k_b
        charge = _first_crossing(t, y, reach, rising=True)
        release = math.inf
        if math.isfinite(charge):
            on = max(charge, dt)
            y = self.strip.simulate(t, np.where(t < on, V, -self.retract_voltage)).blocked_force / self.strip.k_b
            after = t >= on
            release = _first_crossing(t[after], y[after], retract, rising=False) - on
        rate = self._max_rate(V, n_a, stroke) if math.isfinite(charge) else 0.0
        return StepperFigures(n_strips=n_a, n_teeth=self.n_teeth, voltage=V, step_angle=step, stroke=stroke,
                              y_free=y_free, k_eff=self.k_eff, stall_torque=stall, running_torque=run,
                              charge_time=charge, release_time=release, max_step_rate=rate)

    def _pawl_levels(self, stroke: float) -> tuple[float, float]:
        # To finish a step the free deflection must pass the stroke stop plus the
        # pawl deflection the load needs; to catch the next tooth (waiting about
        # the over-travel ahead of the rest position) it must fall back below half of it.
        load = max(self.load_torque, 0.0) / (self.wheel_radius * self.k_eff)
        return (1 + self.overtravel) * stroke + load, 0.5 * self.overtravel * stroke

    def _max_rate(self, V: float, n_a: int, stroke: float, samples_per_slot: int = 40, periods: int = 4) -> float:
        """Largest step rate at which one strip, driven by its periodic firing pulses, meets both pawl levels."""
        reach, retract = self._pawl_levels(stroke)
        slots = n_a if n_a > 1 else 2  # one strip: on for half of each step
        n = slots * samples_per_slot
        phase = np.arange(periods * n) % n
        u = np.where(phase < samples_per_slot, V, -self.retract_voltage)

        def ok(rate: float) -> bool:
            dt = (1.0 / rate) * (1 if n_a > 1 else 0.5) / samples_per_slot
            t = dt * np.arange(u.size)
            y = self.strip.simulate(t, u).blocked_force / self.strip.k_b
            last = slice((periods - 1) * n, periods * n)
            y_last, ph = y[last], phase[last]
            before_next = y[(periods - 1) * n - 1]
            return bool(np.max(y_last[ph < samples_per_slot]) >= reach and before_next <= retract)

        lo, hi = 1e-3, 1e3
        if not ok(lo):
            return 0.0
        for _ in range(30):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if ok(mid) else (lo, mid)
            if hi / lo < 1.01:
                break
        return lo

    def many_strip_table(self, n_values, voltage: float = 1.5) -> list[StepperFigures]:
        """`figures` for each number of strips in ``n_values`` (resolution and torque against n_a)."""
        return [self.figures(voltage, int(n)) for n in n_values]

    # ---- dynamics (the `SampledDevice` protocol) ---------------------------------------
    def structure(self) -> tuple:
        """Segments and Newton iterations of the strip, and the number of strips."""
        return (self.strip.n_segments, self.strip.model.newton_iterations, self.n_strips)

    @staticmethod
    def build_step(n: int, iterations: int, n_a: int) -> ca.Function:
        """One sample of the motor ``(x, u[n_a], m[8], p, g, dt) -> (x_next, y)``.

        State: n_a strip states, n_a pawl-tip positions, then theta and
        theta'. ``y = [theta, theta', current, F_1..F_na, I_1..I_na]`` at the
        start of the interval (``current`` the signed sum of the strip
        currents ``I_i``). Pure SX.
        """
        return _stepper_step(n, iterations, n_a)

    @classmethod
    def output_names(cls, n: int, iterations: int, n_a: int) -> tuple[str, ...]:
        """Output names: wheel angle and rate, total current, pawl forces, strip currents."""
        return stepper_outputs(n_a)

    @property
    def outputs(self) -> tuple[str, ...]:
        """Output names of this motor (`output_names` of its structure)."""
        return stepper_outputs(self.n_strips)

    @property
    def output_units(self) -> tuple[str, ...]:
        """SI units of `outputs`."""
        return ("rad", "rad/s", "A") + ("N",) * self.n_strips + ("A",) * self.n_strips

    @property
    def n_inputs(self) -> int:
        """One drive voltage per strip."""
        return self.n_strips

    def constants(self) -> np.ndarray:
        """Mechanism vector in `STEPPER_FIELDS` order."""
        return self.m_vector

    @property
    def natural_frequency(self) -> float:
        """Wheel on an engaged pawl, sqrt(k_eff R_w^2 / J) [rad/s]."""
        return math.sqrt(self.k_eff * self.wheel_radius**2 / self.inertia)

    def _response(self, t, u, Y, x_final, **options) -> SteppingResponse:
        super()._response(t, u, Y, x_final, **options)  # rejects unknown options
        n_a = self.n_strips
        return SteppingResponse(t=t, voltage=u.reshape(t.size, n_a), angle=Y[0], angular_velocity=Y[1], current=Y[2],
                                pawl_force=Y[3:3 + n_a].T.copy(), strip_current=Y[3 + n_a:].T.copy(),
                                step_angle=self.step_angle)

    def voltage_sequence(self, t, step_rate: float, amplitude: float = 1.5, duty: float | None = None) -> np.ndarray:
        """Firing sequence: strip ``j mod n_a`` is driven during step j.

        Parameters
        ----------
        t : array_like
            Sample times [s].
        step_rate : float
            Commanded steps per second [1/s].
        amplitude : float
            Pulse voltage [V] (|V| <= 3).
        duty : float, optional
            Fraction of its step slot a strip is on (default 1 for n_a >= 2,
            0.5 for a single strip, which must retract before the next tooth).

        Returns
        -------
        ndarray
            Voltages, shape (N, n_a) [V].
        """
        t = np.asarray(t, dtype=float)
        rate = check_positive("step_rate", step_rate, "1/s")
        amp = check_range("amplitude", amplitude, -3.0, 3.0, unit="V")
        duty = (1.0 if self.n_strips > 1 else 0.5) if duty is None else check_range("duty", duty, 1e-6, 1.0)
        phase = t * rate
        j = np.floor(phase + 1e-9).astype(int)
        on = (phase - j) < duty
        u = np.full((t.size, self.n_strips), -self.retract_voltage)
        u[np.arange(t.size), j % self.n_strips] = np.where(on, amp, -self.retract_voltage)
        return u

    def step_rate_sweep(self, rates, amplitude: float = 1.5, n_steps: int = 8, dt: float = 2e-3) -> np.ndarray:
        """Steps achieved per commanded step, for each commanded rate [1/s].

        Runs ``n_steps`` commanded steps at each rate with the dynamic model and
        returns the final angle divided by ``n_steps`` step angles (1 = every
        step made; it falls once the strips cannot charge within a step).
        """
        out = []
        for rate in np.asarray(rates, dtype=float):
            T = n_steps / rate
            t = np.arange(0.0, T + 0.5 * dt, dt)
            # Let the last stroke finish before counting.
            t = np.concatenate([t, t[-1] + dt * np.arange(1, int(0.5 / dt) + 1)])
            u = self.voltage_sequence(t, rate, amplitude)
            u[t > T] = -self.retract_voltage
            res = self.simulate(t, u)
            out.append(res.angle[-1] / (n_steps * self.step_angle))
        return np.array(out)


# ---------------------------------------------------------------------------------
def _first_crossing(t: np.ndarray, y: np.ndarray, level: float, rising: bool) -> float:
    """First time y crosses ``level`` (upwards if rising), linearly interpolated; inf if never."""
    hit = np.flatnonzero(y >= level if rising else y <= level)
    if hit.size == 0:
        return math.inf
    k = int(hit[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


def stepper_outputs(n_a: int) -> tuple[str, ...]:
    """Output names of a stepper with ``n_a`` strips (rows of its step's ``y``)."""
    return (("angle", "angular_velocity", "current") + tuple(f"pawl_force_{i + 1}" for i in range(n_a))
            + tuple(f"strip_current_{i + 1}" for i in range(n_a)))


def _k_eff(k_b, k_p):
    return k_b * k_p / (k_b + k_p)


@lru_cache(maxsize=None)
def _torque_function(n: int) -> ca.Function:
    V, n_a = ca.SX.sym("V"), ca.SX.sym("n_a")
    m = ca.SX.sym("m", len(STEPPER_FIELDS))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    st = static_function(n).call({"V": V, "p": p, "g": g})
    R, N_t, k_p = m[0], m[1], m[5]
    k = _k_eff(st["k_b"], k_p)
    step = 2 * ca.pi / (n_a * N_t)
    stall = R * k * st["y_free"]
    run = R * k * (st["y_free"] - R * step)
    return ca.Function("stepper_torques", [V, n_a, m, p, g], [step, stall, run],
                       ["V", "n_a", "m", "p", "g"], ["step_angle", "stall_torque", "running_torque"])


@lru_cache(maxsize=None)
def _stepper_step(n: int, iterations: int, n_a: int) -> ca.Function:
    strip_step = _dynamic_step(n, iterations)
    ns = strip_step.size1_in(0)
    nw = n_a * ns            # strip states, then n_a pawl tips, theta, theta'
    x = ca.SX.sym("x", nw + n_a + 2)
    u = ca.SX.sym("u", n_a)
    m = ca.SX.sym("m", len(STEPPER_FIELDS))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    R, N_t, J, b, tau_load, k_p, over, smooth = (m[i] for i in range(len(STEPPER_FIELDS)))
    k_b = static_function(n).call({"V": 0, "p": p, "g": g})["k_b"]
    k = _k_eff(k_b, k_p)
    pitch = 2 * ca.pi / N_t
    step = pitch / n_a
    stroke = R * step
    rim_pitch = R * pitch
    w_c = smooth * stroke
    s_stop = (1 + over) * stroke
    guard = 1e-3 * stroke  # faces this far behind a tip still count as touching it (round-off)

    x_next, y_free, currents = [], [], []
    for i in range(n_a):
        xn, yf, _, cur = strip_step(x[i * ns:(i + 1) * ns], u[i], p, g, dt)
        x_next.append(xn)
        y_free.append(yf)
        currents.append(cur)
    current = sum(currents)
    tips = [x[nw + i] for i in range(n_a)]
    theta, w = x[nw + n_a], x[nw + n_a + 1]

    def pawls(th, tips):
        forces, new_tips = [], []
        for i in range(n_a):
            # First tooth face at or ahead of the pawl tip (rim arc from the pawl's rest position).
            rel = R * (th - i * step) - tips[i] + guard
            face = tips[i] + ca.fmod(ca.fmod(rel, rim_pitch) + rim_pitch, rim_pitch) - guard
            gate = 0.5 * (1 + ca.tanh((s_stop - face) / (2 * w_c)))
            forces.append(k * smooth_positive(y_free[i] - face, w_c) * gate)
            # The tip moves to its target (free deflection between the rest stop at 0 and the
            # stroke stop) unless a face blocks it.
            new_tips.append(ca.fmin(ca.fmin(ca.fmax(y_free[i], 0), s_stop), face))
        return forces, new_tips

    F0, _ = pawls(theta, tips)
    h = dt / SUBSTEPS
    for _ in range(SUBSTEPS):
        forces, tips = pawls(theta, tips)
        torque = R * sum(forces) - tau_load
        w = (w + h * torque / J) / (1 + h * b / J)
        w = ca.fmax(w, 0)   # passive holding pawl (backstop): the wheel turns forward only
        theta = theta + h * w
    y = ca.vertcat(x[nw + n_a], x[nw + n_a + 1], current, *F0, *currents)
    return ca.Function("stepper_step", [x, u, m, p, g, dt], [ca.vertcat(*x_next, *tips, theta, w), y],
                       ["x", "u", "c", "p", "g", "dt"], ["x_next", "y"])
