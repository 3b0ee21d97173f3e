"""What the loop does about its health; pure: every call takes what it judges.

:class:`SampleChecks` judges each sensor sample (range, jumps, stuck signals), the supply
and whether the valve follows; :class:`PressureSteps` finds a pressure transmitter's
reading that stepped against the flow model and takes the step back out; :class:`Supervisor` turns health into the gateway mode,
with hysteresis on the way back; :class:`CommandLimits` holds each command within the
``[safety]`` soft limits. How the frames and the loop keep time is :mod:`gateway.timing`.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hydraulic_hil_dbc.values import GatewayMode

from .actuator import _KQ, _PT, chamber_roots, kinematics
from .config import SafetyConfig, SupervisionConfig
from .timing import MAX_DELTA_COUNTER


class CommandLimits:
    """The soft limits of ``[safety]`` on each command the controller computes. Pure.

    In order: ``|u| <= command_limit_v`` (V); no command driving the boom further out
    of ``[angle_min_rad, angle_max_rad]`` (a positive command extends the rod, which
    raises the angle; the other sign still brings the boom back); and over the first
    ``ramp_in_s`` after arming a limit that rises from 0 to ``command_limit_v`` in
    proportion to the time, so the valve never jumps to what a just-started controller
    asks. (A limit, not a scaling: the command that holds the boom at rest is small and
    passes; scaling every command down made the loop's gain ramp too, and the fast
    compensation's integrators wound up against it, 5e-5 rad at rest in the first 0.2 s
    with realistic sensing.)
    """

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg

    def apply(self, command_v: float, angle_rad: float, armed_s: float) -> tuple[float, str | None]:
        """``(command, why)``: the limited command (V) and which limit acted (``command``,
        ``angle`` or ``ramp``), or None. ``armed_s`` is the time since arming (s)."""
        c = self.cfg
        why = None
        u = min(max(command_v, -c.command_limit_v), c.command_limit_v)
        if u != command_v:
            why = "command"
        if (u > 0.0 and angle_rad >= c.angle_max_rad) or (u < 0.0 and angle_rad <= c.angle_min_rad):
            u, why = 0.0, "angle"
        if armed_s < c.ramp_in_s:
            bound = c.command_limit_v * max(armed_s, 0.0) / c.ramp_in_s
            if abs(u) > bound:
                u, why = math.copysign(bound, u), why or "ramp"
        return u, why


class Supervisor:
    """Gateway mode: RUN while healthy, SAFE when not, RUN again after
    ``recover_cycles`` healthy cycles in a row."""

    def __init__(self, recover_cycles: int) -> None:
        self.recover_cycles = recover_cycles
        self.mode = GatewayMode.INIT
        self.safe_entries = 0
        self._healthy_run = 0

    def update(self, healthy: bool) -> GatewayMode:
        if self.mode == GatewayMode.STOPPED:
            return self.mode
        if healthy:
            self._healthy_run += 1
            if self.mode == GatewayMode.INIT or (self.mode == GatewayMode.SAFE and
                                          self._healthy_run >= self.recover_cycles):
                self.mode = GatewayMode.RUN
        else:
            self._healthy_run = 0
            if self.mode == GatewayMode.RUN:
                self.mode = GatewayMode.SAFE
                self.safe_entries += 1
        return self.mode

    def stop(self) -> None:
        self.mode = GatewayMode.STOPPED


class SampleChecks:
    """Plausibility of each sensor sample, the supply, and whether the valve follows.

    Pure: every call takes what it judges as arguments. Limits come from the
    configuration's ``[supervision]`` section (angles in rad, pressures in Pa, commands
    in V). A reading is implausible when it is

    - out of range: angle outside ``[angle_min_rad, angle_max_rad]``, a pressure outside
      ``[0, pressure_max_pa]`` or not finite;
    - jumping: ``|q_k - q_(k-n)| / (n T) > angle_rate_max_rad_s`` over the ``n`` periods
      since the last sample (an offset appearing, a burst of noise);
    - stuck: an angle unchanged for ``stuck_samples`` samples in a row while the valve is
      open by at least ``stuck_command_v``, or a pressure unchanged while the boom
      travelled ``stuck_travel_rad`` (gravity's load, hence the pressure, changes with
      the angle); stuck until the value changes. A pressure at the supply or tank
      pressure (a relief or anti-cavitation valve open) is not taken as stuck. Only
      an angle that was read is travel: one out of range measures none (the travel
      counts again from the next angle in range), and a jump restarts it from where the
      angle jumped to. (An angle reading 3 rad for 0.2 s otherwise took the boom at rest
      for 2.8 rad of travel with its pressures unchanged, twice: both pressures
      "stuck", the loop safe for the rest of the run.)
    """

    def __init__(self, sup: SupervisionConfig, supply_nominal_pa: float, tank_pa: float,
                 period_s: float) -> None:
        self.sup = sup
        self.tank_pa = tank_pa
        self.supply_nominal_pa = supply_nominal_pa
        self.period_s = period_s
        self._last_angle: float | None = None
        self._angle_same = 0  # samples the angle has not changed with the valve open
        self._moved_from = [0.0, 0.0, 0.0]  # the angle when each pressure last changed
        self._last_raw: list[float | None] = [None, None, None]
        self._stuck = [False, False, False]
        self._valve_mismatch = self._valve_ok = 0
        self._valve_fault = False
        # An array: the compiled sample kernel (gateway.kernel) books into it too.
        self._commands = np.zeros(max(1, round(sup.valve_response_s / period_s)))
        self._ci = 0

    def sample(self, angle_rad: float, p1_pa: float, p2_pa: float, supply_pa: float,
               steps: int, command_v: float) -> str | None:
        """Why the sample is implausible (``range``, ``jump``, ``stuck``), or None."""
        s = self.sup
        values = (angle_rad, p1_pa, p2_pa)
        if not all(math.isfinite(v) for v in values):
            return "range"
        why = None
        angle_read = s.angle_min_rad <= angle_rad <= s.angle_max_rad
        if not angle_read or \
                not (0.0 <= p1_pa <= s.pressure_max_pa and 0.0 <= p2_pa <= s.pressure_max_pa):
            why = "range"
        last, self._last_angle = self._last_angle, angle_rad
        if why is None and last is not None and steps <= MAX_DELTA_COUNTER and \
                abs(angle_rad - last) > s.angle_rate_max_rad_s * steps * self.period_s:
            why = "jump"
        # The angle: unchanged while the valve is open. A pressure: unchanged while the
        # boom travelled stuck_travel_rad (the load, hence the pressure, changes with it).
        if angle_rad != self._last_raw[0]:
            self._angle_same, self._stuck[0] = 0, False
        elif abs(command_v) >= s.stuck_command_v:
            self._angle_same += 1
            self._stuck[0] = self._stuck[0] or self._angle_same >= s.stuck_samples
        # Travel is that of an angle read: none across one out of range (NaN: from the
        # next one in range), none in a jump (from where it jumped to). The compiled
        # kernel takes only samples in range and not jumping, after one of these has
        # set a number again (the first sample in range after one out of range is
        # flagged, so the Python path's): there the rule is the one it states.
        start = angle_rad if angle_read else math.nan
        for i, v in ((1, p1_pa), (2, p2_pa)):
            held = not self.tank_pa * 1.01 < v < supply_pa * 0.99
            if v != self._last_raw[i] or held:
                self._moved_from[i], self._stuck[i] = start, False
            elif not angle_read or why == "jump" or math.isnan(self._moved_from[i]):
                self._moved_from[i] = start
            elif abs(angle_rad - self._moved_from[i]) >= s.stuck_travel_rad:
                self._stuck[i] = True
        self._last_raw = [angle_rad, p1_pa, p2_pa]
        if why is None and any(self._stuck):
            why = "stuck"
        return why

    @property
    def angle_unchanged(self) -> int:
        """Samples in a row the angle has not changed with the valve open (a stuck
        encoder is flagged at ``stuck_samples``; learning stops at the first)."""
        return self._angle_same

    def supply(self, supply_pa: float) -> tuple[bool, bool]:
        """``(low, too_low)``: below ``supply_low_fraction`` and ``supply_min_fraction``."""
        r = supply_pa / self.supply_nominal_pa if math.isfinite(supply_pa) else 0.0
        return r < self.sup.supply_low_fraction, r < self.sup.supply_min_fraction

    def command(self, command_v: float) -> None:
        """Book the command sent this cycle (V), for the valve check."""
        self._commands[self._ci] = command_v
        self._ci = (self._ci + 1) % len(self._commands)

    def valve(self, following: bool, spool_v: float, commanding: bool) -> bool:
        """Book one ValveStatus; True from ``valve_fault_frames`` frames in a row in which
        the valve did not follow until as many in a row in which it did. The spool must lie within
        ``valve_tolerance_v`` of the range of the commands sent over the last
        ``valve_response_s`` (a spool takes that long to get there), and the valve must
        say it follows while ``commanding``."""
        tol = self.sup.valve_tolerance_v
        lo, hi = float(self._commands.min()), float(self._commands.max())
        ok = lo - tol <= spool_v <= hi + tol and (following or not commanding)
        if ok:
            self._valve_ok += 1
            self._valve_mismatch = 0
        else:
            self._valve_mismatch += 1
            self._valve_ok = 0
        n = self.sup.valve_fault_frames
        if self._valve_mismatch >= n:
            self._valve_fault = True
        elif self._valve_ok >= n:
            self._valve_fault = False
        return self._valve_fault


# The pressure step check's array (PressureSteps.pc), float64: its state, then its
# constants. State: the offsets taken out of A and B (Pa) and their variances (Pa^2:
# what the steps that made them leave uncertain); the last corrected readings (Pa),
# chamber volumes (m^3) and the valve map's supply (Pa); whether there is a last reading (1.0) to difference against;
# the mean square of the disagreement over the recent past (V^2) and the samples it
# has seen; the steps found on A and on B. Constants: the period (s); the
# disagreement, in its standard deviations, above which a sample is a step; the
# smallest step taken (Pa; 0: the check off); the mean square's weight per sample; the
# samples it must have seen first; the share of the supply pressure at either rail in
# which no step is looked for. Then the drift check's (pressure_drift): the last judged
# sample's openings xv_A, xv_B (V), edge pressure drops r1^2, r2^2 (Pa) and modelled
# spool (V); for each direction of the spool (+, -) the moving samples seen and the
# running means of each side's ratio xv/spool and of its edge's pressure drop (Pa); the
# running means of the disagreement not yet taken out (V) and of the sensitivities hA,
# hB (V/Pa); the moving samples seen; the drift the means say before one is taken out
# (Pa); the side whose drift is being taken out (0 none, 1 A, 2 B) and the drifts found
# on A and on B.
# Its constants: the smallest drift taken (Pa; 0: off), the running means' weight per
# moving sample, the smallest spool opening judged (V).
(PC_OFF_A, PC_OFF_B, PC_OFF_VAR_A, PC_OFF_VAR_B, PC_P1, PC_P2, PC_V1, PC_V2, PC_PS,
 PC_HAS_LAST, PC_VAR, PC_SEEN, PC_STEPS_A, PC_STEPS_B, PC_T, PC_SIGMAS, PC_MIN_STEP,
 PC_WEIGHT, PC_WARMUP, PC_MARGIN,
 PC_X1, PC_X2, PC_R1SQ, PC_R2SQ, PC_SPOOL, PC_DR_N, _, PC_DR_RA, _, PC_DR_RB, _, PC_DR_Q1, _,
 PC_DR_Q2, _, PC_DR_D, PC_DR_HA, PC_DR_HB, PC_DR_SEEN, PC_DR_EST, PC_DR_SIDE, PC_DRIFTS_A,
 PC_DRIFTS_B, PC_DR_MIN, PC_DR_WEIGHT, PC_DR_SPOOL_MIN, N_PC) = range(47)
#: The time over which the disagreement's mean square is taken (s).
PRESSURE_NOISE_WINDOW_S = 0.5
#: Samples of the disagreement seen before a step is looked for.
PRESSURE_WARMUP_SAMPLES = 100
#: Within this share of the supply pressure of the tank or of the supply a metering
#: edge's root is small and the flow it says is noise (and relief or anti-cavitation
#: valves may be open): no step is looked for there.
PRESSURE_RAIL_MARGIN = 0.05
#: An offset left after a step within this many of its standard deviations (those of
#: the steps that made it) is taken as none: the reading is back (a 0.5 MPa offset that
#: went away otherwise left 9 to 69 kPa, the noise of two steps' estimates, for the rest
#: of the run).
PRESSURE_ZERO_SIGMAS = 3.0
#: The drift check judges only samples whose modelled spool opens at least this share
#: of the command limit: near null and at a reversal the spool's lag and the roots'
#: regularisation make the openings disagree more than a drift does (-0.018 V at 1.3 V
#: against +-0.002 V mid-move on the realistic boom).
PRESSURE_DRIFT_SPOOL_SHARE = 0.2
#: The drift check judges only samples whose chambers' compressibility flow, ``(V/beta)
#: dp``, is at most this share of their displacement flow, ``dV``, on both sides: where
#: the pressures swing (a limit cycle, a hard stop) the estimate of ``1/beta`` carries
#: the openings, and an estimate off by a third (DARC's, at its bound) read as drifts of
#: 0.1-0.3 MPa on the realistic boom in 3 of 10 seeds of DARC's limit cycle.
PRESSURE_DRIFT_COMPRESSION_SHARE = 0.5
#: The time constant of the drift check's running means, over the moving samples (s).
PRESSURE_DRIFT_WINDOW_S = 0.5
#: Which side drifted is taken only where the two directions say so clearly: the
#: drifting side's ratio of opening to modelled spool must differ between the spool's
#: directions by at least this share of what its drift makes, the other side's by less.
PRESSURE_DRIFT_SIDE_SHARE = 0.5
#: A drift found is taken out at most ``pressure_drift_min_pa`` per this long (s).
PRESSURE_DRIFT_RAMP_S = 0.25
#: A drift of this share of ``pressure_drift_min_pa`` makes the readings suspect: the
#: estimator holds before the drift is large enough to be taken out (the pressure
#: block's ``1/beta`` learns a drift's rate of 20 kPa/s as -50 %).
PRESSURE_DRIFT_SUSPECT_SHARE = 0.5
#: The sensors a step is found on (:meth:`PressureSteps.check`'s ``which``).
STEPPED = (None, "pressure_a", "pressure_b")


@njit(cache=True)
def pressure_step(pc, act, p1, p2, q, spool_v, inv_beta, supply_pa,
                  steps):  # pragma: no cover - compiled
    """``(which, p1, p2, d, var, v1, v2)``: whether a chamber pressure reading stepped
    (0: no, 1: A, 2: B), the readings with the offsets taken out (and this sample's
    step), the disagreement ``d`` (V; NaN: not judged), the stepped sensor's offset's
    variance after the step (Pa^2) and the chamber volumes (m^3). Changes nothing but
    the judged sample's openings, which :func:`pressure_book` books with the sample
    (for :func:`pressure_drift`).

    Each chamber's continuity equation over the period ending says what volume its
    metering edge passed, and hence the mean spool opening (V, as the valve map takes
    it) that passed it, from each transmitter alone::

        xv_A = ((V1/beta) (p1_k - p1_k-1) + (V1_k - V1_k-1)) / (T kq r1)
        xv_B = (-(V2/beta) (p2_k - p2_k-1) - (V2_k - V2_k-1)) / (T kq r2)

    (``r1``, ``r2``: :func:`~gateway.actuator.chamber_roots` at the last sample's
    readings, which a step of this one cannot bend: at the stepped ones a 0.5 MPa step
    on B mid-move was taken as 0.55; the volumes from the angle ``q`` (rad) through the
    linkage: the period's exact displacement, no velocity needed). One spool feeds both edges, so ``d = xv_A - xv_B`` is noise whatever the
    spool did (neither its position nor ``kq`` is needed), while a reading that steps
    by ``delta`` in one period adds ``(V/beta) delta / (T kq r)`` to its own side: 17 V
    for 0.5 MPa on the default boom, against a noise of 0.4 V rms with 10 kPa
    transmitter noise. A sample whose ``|d|`` passes ``PC_SIGMAS`` standard deviations
    of its recent past and whose step is at least ``PC_MIN_STEP`` is a step of the
    side whose opening lies further from the modelled spool ``spool_v`` (V), by
    ``delta = d kq r T beta / V``: what the reading changed by beyond what the other
    chamber's flow explains (``beta`` and ``kq`` cancel), with the variance of ``d``'s
    noise times the same scale squared; an offset left within
    :data:`PRESSURE_ZERO_SIGMAS` of its standard deviation is none. Judged only one
    period after the last sample (``steps`` 1), with both readings and the last ones
    clear of the rails, and under the supply of the last sample (one that changed, a
    low supply measured, is no longer the period's: a 7 to 3 MPa drop read as a step).
    ``inv_beta`` (1/Pa): the estimate of ``1/beta``; ``supply_pa``: the valve map's
    supply.
    """
    raw1, raw2 = p1, p2
    p1 = p1 - pc[PC_OFF_A]
    p2 = p2 - pc[PC_OFF_B]
    _, _, v1, v2 = kinematics(act, q)
    if pc[PC_MIN_STEP] <= 0.0 or steps != 1 or pc[PC_HAS_LAST] == 0.0 or \
            supply_pa != pc[PC_PS]:
        return 0, p1, p2, math.nan, 0.0, v1, v2
    margin = pc[PC_MARGIN] * supply_pa
    lo, hi = act[_PT] + margin, supply_pa - margin
    if not (lo < p1 < hi and lo < p2 < hi and lo < pc[PC_P1] < hi and lo < pc[PC_P2] < hi):
        return 0, p1, p2, math.nan, 0.0, v1, v2
    t = pc[PC_T]
    r1, r2 = chamber_roots(act, spool_v >= 0.0, pc[PC_P1], pc[PC_P2], supply_pa)
    kq = act[_KQ]
    c1, c2 = v1 * inv_beta * (p1 - pc[PC_P1]), v2 * inv_beta * (p2 - pc[PC_P2])
    m1, m2 = v1 - pc[PC_V1], v2 - pc[PC_V2]
    xv1 = (c1 + m1) / (t * kq * r1)
    xv2 = (-c2 - m2) / (t * kq * r2)
    d = xv1 - xv2
    # The spool the drift check judges by; 0 (not judged) where compressibility carries
    # the flows (PRESSURE_DRIFT_COMPRESSION_SHARE).
    share = PRESSURE_DRIFT_COMPRESSION_SHARE
    steady = abs(c1) <= share * abs(m1) and abs(c2) <= share * abs(m2)
    pc[PC_X1], pc[PC_X2], pc[PC_R1SQ], pc[PC_R2SQ], pc[PC_SPOOL] = xv1, xv2, r1 * r1, \
        r2 * r2, spool_v if steady else 0.0
    if pc[PC_SEEN] < pc[PC_WARMUP] or d * d <= pc[PC_SIGMAS] ** 2 * pc[PC_VAR]:
        return 0, p1, p2, d, 0.0, v1, v2
    a = abs(xv1 - spool_v) >= abs(xv2 - spool_v)
    scale = kq * t / inv_beta * (r1 / v1 if a else r2 / v2)  # Pa per V of d
    delta = d * scale
    if abs(delta) < pc[PC_MIN_STEP]:
        return 0, p1, p2, d, 0.0, v1, v2
    # Back to no offset when what is left is within the noise of the steps that made it.
    off = (pc[PC_OFF_A] if a else pc[PC_OFF_B]) + delta
    var = (pc[PC_OFF_VAR_A] if a else pc[PC_OFF_VAR_B]) + pc[PC_VAR] * scale * scale
    if off * off <= PRESSURE_ZERO_SIGMAS ** 2 * var:  # none: the reading as it came
        if a:
            return 1, raw1, p2, d, 0.0, v1, v2
        return 2, p1, raw2, d, 0.0, v1, v2
    if a:
        return 1, p1 - delta, p2, d, var, v1, v2
    return 2, p1, p2 - delta, d, var, v1, v2


@njit(cache=True)
def pressure_drift(pc, d):  # pragma: no cover - compiled
    """Book a judged sample's disagreement ``d`` (V) in the drift check and take out a
    drift found: a transmitter whose reading wanders slowly off (temperature, ageing)
    or was off from the start, which no step shows. Called by :func:`pressure_book`,
    with the openings :func:`pressure_step` left in ``pc``.

    A reading off by ``delta`` bends its own side's opening through the metering edge's
    root, not through the difference of readings: ``xv = Q / (kq sqrt(dp))`` with
    ``dp`` the edge's pressure drop (``r1^2``, ``r2^2``), so ``d`` moves by ``h delta``
    with ``h = |xv| / (2 dp)``, of the same sign for either side and either direction
    of the spool (a reading too high on A or on B makes ``d`` positive). On a sample
    whose modelled spool opens at least ``PC_DR_SPOOL_MIN``, and whose flows are more
    the cylinder's displacement than the oil's compressibility
    (:data:`PRESSURE_DRIFT_COMPRESSION_SHARE`), the running means (time
    constant :data:`PRESSURE_DRIFT_WINDOW_S` of moving samples) of ``d`` and of ``hA``,
    ``hB`` say the drift, ``mean d / mean h`` of the side (the 0.5 MPa that the
    difference of readings cannot see is 0.27 V of ``d`` on the realistic boom
    mid-move, against +-0.002 V with the transmitters right).

    ``d`` cannot tell the side; the directions can. The drifting side's opening over
    the modelled spool is ``(1 + delta / (2 dp+))`` of the true ratio with the spool
    positive and ``(1 - delta / (2 dp-))`` with it negative on A (the other way round
    on B), while the other side's ratio is the valve's, the same both ways (one ``kq``:
    a flow gain or bandwidth told wrong moves both sides alike). So the side is the one
    whose ratio differs between the directions, with the sign and at least
    :data:`PRESSURE_DRIFT_SIDE_SHARE` of what its drift makes, the other's by less;
    until both directions say so, the drift is not taken out (the estimator holds from
    half of ``PC_DR_MIN``: :func:`suspect_free`). A drift at least ``PC_DR_MIN`` (Pa)
    on a side is taken out, at most ``PC_DR_MIN`` per :data:`PRESSURE_DRIFT_RAMP_S`,
    and from then on the offset follows the running mean; it returns to none when the
    reading's offset falls under half of ``PC_DR_MIN``. Like the step check it takes the
    edges as matched.
    """
    sp = pc[PC_SPOOL]
    if pc[PC_DR_MIN] <= 0.0 or abs(sp) < pc[PC_DR_SPOOL_MIN]:
        return
    x1, x2 = pc[PC_X1], pc[PC_X2]
    j = 0 if sp > 0.0 else 1
    w = pc[PC_DR_WEIGHT]
    pc[PC_DR_N + j] += 1.0
    wj = max(w, 1.0 / pc[PC_DR_N + j])  # (the plain mean until a window is full)
    pc[PC_DR_RA + j] += wj * (x1 / sp - pc[PC_DR_RA + j])
    pc[PC_DR_RB + j] += wj * (x2 / sp - pc[PC_DR_RB + j])
    pc[PC_DR_Q1 + j] += wj * (pc[PC_R1SQ] - pc[PC_DR_Q1 + j])
    pc[PC_DR_Q2 + j] += wj * (pc[PC_R2SQ] - pc[PC_DR_Q2 + j])
    pc[PC_DR_SEEN] += 1.0
    wd = max(w, 1.0 / pc[PC_DR_SEEN])
    pc[PC_DR_D] += wd * (d - pc[PC_DR_D])
    pc[PC_DR_HA] += wd * (abs(x1) / (2.0 * pc[PC_R1SQ]) - pc[PC_DR_HA])
    pc[PC_DR_HB] += wd * (abs(x2) / (2.0 * pc[PC_R2SQ]) - pc[PC_DR_HB])
    if pc[PC_DR_SEEN] * w < 1.0:  # the means span a window first
        return
    side = pc[PC_DR_SIDE]
    if side == 0.0:
        ha, hb = pc[PC_DR_HA], pc[PC_DR_HB]
        if not (ha > 0.0 and hb > 0.0):
            return
        da, db = pc[PC_DR_D] / ha, pc[PC_DR_D] / hb  # the drift, were it A's or B's
        pc[PC_DR_EST] = max(abs(da), abs(db))
        if not pc[PC_DR_EST] >= pc[PC_DR_MIN] or pc[PC_DR_N] * w < 1.0 or \
                pc[PC_DR_N + 1] * w < 1.0:
            return
        # Each side's ratio, spool + less spool -, against what a drift of it makes.
        gain = 0.25 * (pc[PC_DR_RA] + pc[PC_DR_RA + 1] + pc[PC_DR_RB] + pc[PC_DR_RB + 1])
        if not gain > 0.0:  # openings against the spool: nothing to judge the side by
            return
        make_a = gain * da * (0.5 / pc[PC_DR_Q1] + 0.5 / pc[PC_DR_Q1 + 1])
        make_b = -gain * db * (0.5 / pc[PC_DR_Q2] + 0.5 / pc[PC_DR_Q2 + 1])
        score_a = (pc[PC_DR_RA] - pc[PC_DR_RA + 1]) / make_a
        score_b = (pc[PC_DR_RB] - pc[PC_DR_RB + 1]) / make_b
        share = PRESSURE_DRIFT_SIDE_SHARE
        if score_a >= share > score_b:
            side = 1.0
        elif score_b >= share > score_a:
            side = 2.0
        else:
            return  # not clear yet: held, not taken out
        pc[PC_DR_SIDE] = side
        pc[PC_DRIFTS_A if side == 1.0 else PC_DRIFTS_B] += 1.0
    h = pc[PC_DR_HA] if side == 1.0 else pc[PC_DR_HB]
    if not h > 0.0:
        return
    off = PC_OFF_A if side == 1.0 else PC_OFF_B
    # The drift so far is taken out, at most PC_DR_MIN per PRESSURE_DRIFT_RAMP_S (a
    # sudden 60 kPa is a step of the force the law sees); the means' past is re-read
    # as corrected.
    most = pc[PC_DR_MIN] * pc[PC_T] / PRESSURE_DRIFT_RAMP_S
    change = min(max(pc[PC_DR_D] / h, -most), most)
    pc[off] += change
    pc[PC_DR_D] -= change * h
    pc[PC_DR_EST] = 0.0
    if abs(pc[off] + pc[PC_DR_D] / h) < 0.5 * pc[PC_DR_MIN]:  # back: the reading is right
        pc[off] = 0.0
        pc[PC_DR_SIDE] = 0.0
        pc[PC_DR_D] = 0.0


@njit(cache=True)
def pressure_book(pc, which, p1_raw, p2_raw, p1, p2, d, var, v1, v2, supply_pa,
                  angle_unchanged):  # pragma: no cover - compiled
    """Book a sample :func:`pressure_step` judged: a step's offset and its variance,
    else the noise of ``d`` and the drift check's means (:func:`pressure_drift`; not on a
    sample whose angle did not change with the valve open, ``angle_unchanged`` > 0:
    :attr:`SampleChecks.angle_unchanged`); the corrected readings ``p1``, ``p2`` (Pa),
    the volumes ``v1``, ``v2`` (m^3) and the supply (Pa) are the next sample's last
    ones."""
    if which == 1:
        pc[PC_OFF_A] = p1_raw - p1
        pc[PC_OFF_VAR_A] = var
        pc[PC_STEPS_A] += 1.0
    elif which == 2:
        pc[PC_OFF_B] = p2_raw - p2
        pc[PC_OFF_VAR_B] = var
        pc[PC_STEPS_B] += 1.0
    elif math.isfinite(d):
        pc[PC_SEEN] += 1.0
        pc[PC_VAR] += max(pc[PC_WEIGHT], 1.0 / pc[PC_SEEN]) * (d * d - pc[PC_VAR])
        if angle_unchanged == 0:  # (a stuck encoder's volumes stand: d is its, 84 kPa)
            pressure_drift(pc, d)
            p1, p2 = p1_raw - pc[PC_OFF_A], p2_raw - pc[PC_OFF_B]  # a drift's correction
    pc[PC_P1], pc[PC_P2], pc[PC_V1], pc[PC_V2], pc[PC_PS] = p1, p2, v1, v2, supply_pa
    pc[PC_HAS_LAST] = 1.0


@njit(cache=True)
def suspect_free(pc, angle_unchanged) -> bool:  # pragma: no cover - compiled
    """Whether the estimator may learn from this sample: no pressure offset taken out
    (``pc``: :attr:`PressureSteps.pc`; what is left of a step's estimate, 1 to 10 % of
    it, drew 1/beta to 2.5 times its value and the loop into a limit cycle in one run of
    ten), and the angle changed since the last sample or the valve was not open
    (``angle_unchanged``: :attr:`SampleChecks.angle_unchanged`; a stuck encoder is
    flagged after ``stuck_samples``, and the estimator learnt from those samples:
    1/beta +124 %), and no drift half-way to being taken out (:func:`pressure_drift`).
    A drift's offset holds it as a step's does: learning from the readings less an
    offset that lags the drift took 1/beta 40 to 50 % off in 20 s, and less one that
    stood (an offset from the start, found within 1 %) drove the loop into a limit
    cycle (1e-2 rad) in two cases of three."""
    drifting = pc[PC_DR_MIN] > 0.0 and \
        abs(pc[PC_DR_EST]) >= PRESSURE_DRIFT_SUSPECT_SHARE * pc[PC_DR_MIN]
    return pc[PC_OFF_A] == 0.0 and pc[PC_OFF_B] == 0.0 and angle_unchanged == 0 and \
        not drifting


class PressureSteps:
    """A chamber pressure reading that steps against the flow model, found and taken
    back out (:func:`pressure_step`): a transmitter's offset appearing (or going), the
    commonest fault of a pressure transmitter in service, which every range and rate
    check passes. From the step on, the reading is used less the offset, so the law
    and the estimator see the pressure, not the fault; the offset stays until the
    reading steps back. Pure: its state is one float64 array (:attr:`pc`), which the
    compiled sample kernel (:mod:`gateway.kernel`) shares.

    Parameters
    ----------
    sup : SupervisionConfig
        ``pressure_step_min_pa`` (Pa; 0 switches the check off) and
        ``pressure_step_sigmas``; ``pressure_drift_min_pa`` (Pa; 0: no drift check,
        :func:`pressure_drift`).
    period_s : float
        The loop's period (s).
    command_limit_v : float
        The valve command's limit (V): the drift check judges openings of at least
        :data:`PRESSURE_DRIFT_SPOOL_SHARE` of it.
    """

    def __init__(self, sup: SupervisionConfig, period_s: float,
                 command_limit_v: float) -> None:
        self.pc = np.zeros(N_PC)
        self.pc[PC_T] = period_s
        self.pc[PC_SIGMAS] = sup.pressure_step_sigmas
        self.pc[PC_MIN_STEP] = sup.pressure_step_min_pa
        self.pc[PC_WEIGHT] = 1.0 - math.exp(-period_s / PRESSURE_NOISE_WINDOW_S)
        self.pc[PC_WARMUP] = PRESSURE_WARMUP_SAMPLES
        self.pc[PC_MARGIN] = PRESSURE_RAIL_MARGIN
        self.pc[PC_DR_MIN] = sup.pressure_drift_min_pa
        self.pc[PC_DR_WEIGHT] = 1.0 - math.exp(-period_s / PRESSURE_DRIFT_WINDOW_S)
        self.pc[PC_DR_SPOOL_MIN] = PRESSURE_DRIFT_SPOOL_SHARE * command_limit_v
        self._drifts_told = 0.0

    def check(self, act: np.ndarray, p1_pa: float, p2_pa: float, angle_rad: float,
              spool_v: float, inv_beta: float, supply_pa: float, steps: int, *,
              angle_unchanged: int = 0) -> tuple[str | None, float, float]:
        """``(which, p1, p2)``: the sensor whose reading stepped at this sample
        (``pressure_a``, ``pressure_b``) or None, and the chamber pressures (Pa) with
        the offsets taken out. ``act``: :attr:`gateway.actuator.Actuator.constants`;
        ``angle_unchanged``: :attr:`SampleChecks.angle_unchanged`."""
        which, p1, p2, d, var, v1, v2 = pressure_step(
            self.pc, act, p1_pa, p2_pa, angle_rad, spool_v, inv_beta, supply_pa, steps)
        pressure_book(self.pc, which, p1_pa, p2_pa, p1, p2, d, var, v1, v2, supply_pa,
                      angle_unchanged)
        return STEPPED[which], p1, p2

    def prepare(self, act: np.ndarray) -> None:
        """Compile (or load from numba's cache) now, not in the loop's first sample, what
        :meth:`check` and :func:`suspect_free` run, on a scratch copy of the state (a
        compile in the loop stalled a realtime run's first second by 0.8 s). ``act``:
        :attr:`gateway.actuator.Actuator.constants`."""
        pc = self.pc.copy()
        for _ in range(2):  # the second with a last reading
            which, p1, p2, d, var, v1, v2 = pressure_step(pc, act, 1e7, 5e6, 0.0, 0.0,
                                                          1e-9, 2e7, 1)
            pressure_book(pc, which, 1e7, 5e6, p1, p2, d, var, v1, v2, 2e7, 0)
        suspect_free(pc, 0)

    def gap(self) -> None:
        """A sample not judged (implausible): the next one has no last reading."""
        self.pc[PC_HAS_LAST] = 0.0

    @property
    def offsets_pa(self) -> tuple[float, float]:
        """The offsets taken out of the A and B readings now (Pa)."""
        return float(self.pc[PC_OFF_A]), float(self.pc[PC_OFF_B])

    @property
    def steps(self) -> dict[str, int]:
        """Steps found so far, by sensor."""
        return {"pressure_a": int(self.pc[PC_STEPS_A]), "pressure_b": int(self.pc[PC_STEPS_B])}

    @property
    def drifts(self) -> dict[str, int]:
        """Drifts found so far, by sensor (:func:`pressure_drift`)."""
        return {"pressure_a": int(self.pc[PC_DRIFTS_A]),
                "pressure_b": int(self.pc[PC_DRIFTS_B])}

    @property
    def drifting(self) -> str | None:
        """The sensor whose drift is being taken out now, or None."""
        return STEPPED[int(self.pc[PC_DR_SIDE])]

    def new_drift(self) -> str | None:
        """The sensor whose drift was found since the last call, else None: the bus node
        and the closed loop ask after each sample (the compiled kernel finds drifts
        too)."""
        n = self.pc[PC_DRIFTS_A] + self.pc[PC_DRIFTS_B]
        if n == self._drifts_told:
            return None
        self._drifts_told = n
        return self.drifting
