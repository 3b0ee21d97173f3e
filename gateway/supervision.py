"""What the loop does about its health; pure: every call takes what it judges.

:class:`SampleChecks` judges each sensor sample (range, jumps, stuck signals), the supply
and whether the valve follows; :class:`Supervisor` turns health into the gateway mode,
with hysteresis on the way back; :class:`CommandLimits` holds each command within the
``[safety]`` soft limits. How the frames and the loop keep time is :mod:`gateway.timing`.
"""

from __future__ import annotations

import math

import numpy as np

from hydraulic_hil_dbc.values import GatewayMode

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
