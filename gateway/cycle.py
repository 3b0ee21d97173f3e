"""One control cycle: what the gateway does with one sensor sample. Pure.

The bus node (:mod:`gateway.node`), the closed loop without CAN
(:mod:`gateway.simulate`) and the offline replay of a log (:func:`gateway.analysis.replay`)
all hand their samples to a :class:`ControlCycle`, so each rule about a sample is
written here once:

1. :meth:`ControlCycle.sense`: the plausibility checks (range, jump, stuck), the supply
   check and the valve map's supply pressure, then the state estimate (observer, and the
   estimator's filters across samples lost on the bus) on the chamber pressures less any
   offset a step against the flow model showed (:class:`~gateway.supervision.
   PressureSteps`): every sample, in every mode.
2. :meth:`ControlCycle.supervise`: health into the gateway mode (RUN, SAFE with
   hysteresis on the way back).
3. :meth:`ControlCycle.step` (online): the reference (which advances only while in
   control, and after a safe state resumes from rest along a ramp; a setpoint from the
   bus, :meth:`ControlCycle.setpoint`, holds while its source is silent), the controller and
   its estimator, the soft limits and the ramp-in after arming; out of control, the
   valve at null while the estimator keeps watching.
4. :meth:`ControlCycle.follow` (offline): the same learning with the mode and the
   command taken from the log instead of the supervisor and the law.

No bus, no clock: time is the sample's ``t_s`` (s), counted in periods of the loop.
What went out to the valve is booked by the caller (:meth:`ControlCycle.sent`, and
:meth:`ControlCycle.applied` for what the valve holds), since only it knows.
"""

from __future__ import annotations

import importlib
from dataclasses import replace
from typing import Callable, NamedTuple

from hydraulic_hil_dbc.values import CommandMode, GatewayMode

from .actuator import Actuator
from .config import CONTROLLERS, GatewayConfig, tuning
from .controller import StateEstimate
from .measurement import Measurement, SampleFeed, StateObserver
from .supervision import CommandLimits, PressureSteps, SampleChecks, Supervisor, suspect_free
from .timing import MAX_DELTA_COUNTER
from .trajectory import (SEPTIC_PEAK_SLOPE, Limits, Reference, ReferenceKind,
                         ReferenceSpec, Streamed,
                         make_reference, resume)

#: Healthy samples in a row before the loop leaves a safe state (``gateway run
#: --recover-cycles``).
RECOVER_CYCLES = 20
#: A ramp onto the reference asks at most this share of the speed the valve's flow can
#: give (:func:`flow_limited_speed_rad_s`); the rest is the law's, to correct with.
RAMP_SPEED_SHARE = 0.5
#: A move of the cycle asks at most this share of it (the benchmark's 4 s move peaks at
#: 0.77 rad/s, 54 % of the default boom's 1.43 rad/s, with the command at 5.3 V at most;
#: a 2 s move asked 107 % and held the valve at +-10 V 5 % of the time; at 90 % the
#: realistic plant held the valve at its limit 0.17 % of the time): one asked faster is
#: slowed.
MOVE_SPEED_SHARE = 0.75
#: The boom further than this from the reference when the loop first takes control
#: (rad): it joins the reference along a ramp, as after a safe state, instead of the
#: law pulling it there at once (0.63 rad off: DARC never recovered).
START_RAMP_MIN_OFFSET_RAD = 0.01


#: A move or a sine asks at most this share of the acceleration and of the jerk the
#: cylinder can give (:meth:`~gateway.actuator.Actuator.response_limits`, under the
#: configured initial estimates: the default boom 74 rad/s^2 and 3e4 rad/s^3 at the worst
#: angle, where the benchmark's 4 s move asks 0.66 rad/s^2): the rest is the law's.
MOVE_RESPONSE_SHARE = 0.5


def reference_limits(cfg: GatewayConfig) -> Limits:
    """What the reference's moves may ask (:class:`~gateway.trajectory.Limits`): the
    shares :data:`MOVE_SPEED_SHARE` of the flow-limited speed and
    :data:`MOVE_RESPONSE_SHARE` of the acceleration and jerk the model gives at the full
    command, under ``[estimator] theta_initial``, over ``[safety]``'s range."""
    s = cfg.safety
    accel, jerk = Actuator(cfg.actuator).response_limits(
        cfg.estimator.theta_initial, s.command_limit_v, s.angle_min_rad, s.angle_max_rad)
    return Limits(MOVE_SPEED_SHARE * flow_limited_speed_rad_s(cfg),
                  MOVE_RESPONSE_SHARE * accel, MOVE_RESPONSE_SHARE * jerk)


def controller_class(name: str) -> type:
    """The class of the controller ``name`` (:data:`gateway.config.CONTROLLERS`)."""
    module, cls = CONTROLLERS[name].split(":")
    return getattr(importlib.import_module(module), cls)


def flow_limited_speed_rad_s(cfg: GatewayConfig) -> float:
    """The joint's speed (rad/s) at the full command (``[safety] command_limit_v``) over
    ``[safety]``'s range (:meth:`~gateway.actuator.Actuator.speed_limit_rad_s`): what
    the reference's moves and ramps are sized by."""
    s = cfg.safety
    return Actuator(cfg.actuator).speed_limit_rad_s(s.command_limit_v, s.angle_min_rad,
                                                    s.angle_max_rad)


# The records of a cycle are named tuples, as the measurement is: immutable as frozen
# dataclasses are, and built in a third of the time (each sample, on the critical path).
class Sensed(NamedTuple):
    """What :meth:`ControlCycle.sense` made of a sample."""

    implausible: str | None  # why the checks rejected it (range, jump, stuck), or None
    supply_low: bool  # below [supervision] supply_low_fraction: the valve map uses it
    supply_too_low: bool  # below supply_min_fraction: out of control
    state: StateEstimate | None  # None: implausible (not fed to observer or estimator)
    stepped: str | None = None  # the pressure reading found stepping now (its offset out)


class CycleOutput(NamedTuple):
    """One cycle's result: the command (V, after the soft limits and the DBC's
    resolution) and why it is what it is."""

    mode: GatewayMode
    command_mode: CommandMode
    command_v: float
    reference: Reference
    sensed: Sensed
    limited: str | None  # which soft limit acted (command, angle, ramp), or None
    entered_safe: bool  # this cycle left control


def with_period(cfg: GatewayConfig, period_s: float) -> GatewayConfig:
    """``cfg`` at the loop period the bus (the DBC's cycle time) or a log has: the
    estimator's filters and the fast compensation integrate over it too."""
    if abs(period_s - cfg.loop.period_s) <= 1e-9:
        return cfg
    return replace(cfg, loop=replace(cfg.loop, period_s=period_s))


class ControlCycle:
    """The gateway's per-sample logic: checks, supervisor, reference, observer,
    controller and estimator, limits.

    Parameters
    ----------
    cfg : GatewayConfig
        The configuration; its ``[loop] period_s`` is the sample period ``T`` (s).
    controller : str
        A name of :data:`gateway.config.CONTROLLERS` (``diarc``, ``darc``, ``pid``).
    recover_cycles : int
        Healthy samples in a row before leaving a safe state.
    as_sent : callable, optional
        The command as the frame carries it (V -> V: the DBC's resolution and range);
        the identity where no frame carries it.
    reference : optional
        The reference to follow, as :func:`gateway.trajectory.parse_reference` read
        ``--reference`` (None: the config's ``[trajectory]`` cycle).
    """

    def __init__(self, cfg: GatewayConfig, controller: str = "diarc",
                 recover_cycles: int = RECOVER_CYCLES,
                 as_sent: Callable[[float], float] | None = None,
                 reference: ReferenceSpec = None) -> None:
        self.cfg = cfg
        self.period_s = cfg.loop.period_s
        self.actuator = Actuator(cfg.actuator)
        self.controller = controller_class(controller)(cfg, self.actuator)
        self.observer = StateObserver(tuning(cfg).observer_hz, self.period_s)
        self.feed = SampleFeed(self.observer, self.controller, MAX_DELTA_COUNTER)
        #: The reference followed (:func:`~gateway.trajectory.make_reference`).
        self.trajectory = make_reference(cfg, reference, reference_limits(cfg))
        #: The reference where it comes from the bus (:meth:`setpoint`), else None.
        self.stream = self.trajectory if isinstance(self.trajectory, Streamed) else None
        self.supervisor = Supervisor(recover_cycles)
        self.limits = CommandLimits(cfg.safety)
        self.checks = SampleChecks(cfg.supervision, cfg.actuator.supply_pressure_pa,
                                   cfg.actuator.tank_pressure_pa, self.period_s)
        self.pressure = PressureSteps(cfg.supervision, self.period_s,
                                      cfg.safety.command_limit_v)
        self._as_sent = as_sent
        # The compiled functions a sample's Python path calls, compiled or loaded now,
        # not in the loop (the estimator's, by the estimator).
        self.pressure.prepare(self.actuator.constants)
        if self.trajectory.kind in (ReferenceKind.POINT_TO_POINT, ReferenceKind.SINE):
            self.trajectory.at(0.0)  # (a pure function of time)
        resume(lambda tau_s: Reference(0.0, 0.0, 0.0, 0.0), 0.0, 0.0, 1.0, 0.5)
        #: The last command that went out to the valve (V): the stuck-angle check's.
        self.last_command_v = 0.0
        self._accel = 0.0  # the model's acceleration at the last sample (rad/s^2)
        self._armed_t: float | None = None  # sample time of the first cycle in control
        self._t_ref = 0.0  # time along the reference trajectory (s)
        self._t_last = 0.0  # sample time of the last cycle (s)
        # The ramp onto the reference: (sample time it began, reference time, offset,
        # length), after a safe state or at the start.
        self._resume_from: tuple[float, float, float, float] | None = None
        self._ramp_speed = RAMP_SPEED_SHARE * flow_limited_speed_rad_s(cfg)
        #: Periods since the last sample fed to the observer and the estimator (those
        #: in between were implausible): the gap :class:`SampleFeed` bridges or restarts.
        self._unfed = 0

    # -- every sample ----------------------------------------------------------------
    def sense(self, s: Measurement) -> Sensed:
        """Check the sample, set the valve map's supply, estimate the state.

        The supply the valve map uses is the measured one only while it is low; a
        nominal supply is taken as it is configured (transmitters drift). The checks
        judge the readings as they came; the state has the chamber pressures less the
        offsets :class:`~gateway.supervision.PressureSteps` found, this sample's step
        included. The estimator learns only while no sensor is suspect
        (:func:`~gateway.supervision.suspect_free`). Samples not fed (implausible) are
        a gap the next one bridges, or restarts the filters after, as one lost on the
        bus.
        """
        nominal = self.cfg.actuator.supply_pressure_pa
        ps = s.pressure_supply_pa
        p1, p2 = s.pressure_a_pa, s.pressure_b_pa
        why = self.checks.sample(s.angle_rad, p1, p2, nominal if ps is None else ps,
                                 s.steps, self.last_command_v)
        low, too_low = (False, False) if ps is None else self.checks.supply(ps)
        self.actuator.supply_pressure_pa = ps if low else nominal
        if why is not None:
            self.pressure.gap()
            self._unfed += s.steps
            return Sensed(why, low, too_low, None)
        steps, self._unfed = s.steps + self._unfed, 0
        off_a, off_b = self.pressure.offsets_pa
        m = s if not (off_a or off_b) else s._replace(pressure_a_pa=p1 - off_a,
                                                      pressure_b_pa=p2 - off_b)
        x = self.feed.state(m, steps, self._accel)
        stepped, p1c, p2c = self.pressure.check(
            self.actuator.constants, p1, p2, x.angle_rad,
            self.controller.spool.start_v(self.controller._u_held),
            float(self.controller.theta[5]), self.actuator.supply_pressure_pa, steps,
            angle_unchanged=self.checks.angle_unchanged)
        if stepped is not None:
            x = self.feed.corrected(p1c, p2c)
        estimator = getattr(self.controller, "estimator", None)
        if estimator is not None:
            estimator.learning = suspect_free(self.pressure.pc, self.checks.angle_unchanged)
        return Sensed(why, low, too_low, x, stepped)

    def supervise(self, healthy: bool) -> tuple[GatewayMode, bool, bool]:
        """``(mode, entered_safe, was_run)`` after this judgement of the loop's health."""
        was_run = self.supervisor.mode == GatewayMode.RUN
        mode = self.supervisor.update(healthy)
        return mode, was_run and mode == GatewayMode.SAFE, was_run

    # -- online --------------------------------------------------------------------
    def step(self, s: Measurement, healthy: bool = True) -> CycleOutput:
        """One cycle on sample ``s``; ``healthy`` is what the caller knows of the loop's
        health apart from the sample itself (frames fresh, the valve following)."""
        sensed = self.sense(s)
        t_s = s.t_s
        if self.stream is not None:
            self.stream.check(t_s)  # a silent setpoint source: the reference holds
        mode, entered_safe, was_run = self.supervise(
            healthy and sensed.implausible is None and not sensed.supply_too_low)
        ref = self._reference(t_s, mode, was_run, s.angle_rad)
        limited = None
        x = sensed.state
        if mode == GatewayMode.RUN and x is not None:
            out = self.controller.step(ref, x, s.steps if s.steps <= MAX_DELTA_COUNTER else 1)
            self._accel = out.model_accel_rad_s2
            if self._armed_t is None:
                self._armed_t = t_s  # the first sample in control: the ramp-in starts
            u, limited = self.limits.apply(out.command_v, s.angle_rad, t_s - self._armed_t)
            if self._as_sent is not None:
                u = self._as_sent(u)
            cmd_mode = CommandMode.CONTROL
        else:  # valve at null; the estimator keeps watching (plausible samples only)
            if x is not None:
                self.controller.observe(x)
            self._accel = 0.0
            u, cmd_mode = 0.0, CommandMode.NULL
        return CycleOutput(mode, cmd_mode, u, ref, sensed, limited, entered_safe)

    def _reference(self, t_s: float, mode: GatewayMode, was_run: bool,
                   angle_rad: float) -> Reference:
        """The reference at sample time ``t_s``: it advances only while in control.

        Where the loop takes control, back from a safe state, or at the start with the
        boom more than :data:`START_RAMP_MIN_OFFSET_RAD` away or the reference not at
        rest (a sine), the reference starts where the boom stands, from rest, and joins
        the reference along a septic ramp
        (:func:`~gateway.trajectory.resume`) of ``[supervision] resume_ramp_s``, or
        longer where the offset needs it: at most :data:`RAMP_SPEED_SHARE` of the
        valve's flow-limited speed (a 0.63 rad offset: 2 s on the default boom).
        """
        if self.stream is not None and self._armed_t is None:
            self.stream.begin(angle_rad, self._t_ref)  # until the loop takes control
        if mode == GatewayMode.RUN and not was_run:
            paused = self.trajectory.at(self._t_ref)
            offset = angle_rad - paused.angle_rad
            moving = paused.velocity_rad_s or paused.accel_rad_s2 or paused.jerk_rad_s3
            if self.supervisor.safe_entries or abs(offset) > START_RAMP_MIN_OFFSET_RAD or \
                    moving or self.stream is not None:
                ramp = max(self.cfg.supervision.resume_ramp_s,
                           SEPTIC_PEAK_SLOPE * abs(offset) / self._ramp_speed)
                # At the start the command's ramp-in ([safety] ramp_in_s) limits the
                # valve: the reference holds where the boom stands until it is over.
                hold = self.cfg.safety.ramp_in_s if self._armed_t is None else 0.0
                self._resume_from = (t_s + hold, self._t_ref, offset, ramp)
        if mode == GatewayMode.RUN and self._resume_from is not None:
            t_resumed, tau0, offset, ramp = self._resume_from
            ref, self._t_ref = resume(self.trajectory.at, tau0, offset, ramp, t_s - t_resumed)
            if t_s - t_resumed >= ramp:
                self._resume_from = None
        else:
            if was_run:  # the motion profile runs only while in control
                self._t_ref += (t_s - self._t_last)
            ref = self.trajectory.at(self._t_ref)
        self._t_last = t_s
        return ref

    def setpoint(self, t_s: float, value: float) -> None:
        """A setpoint from the bus heard at sample time ``t_s`` (s): an angle (rad) or a
        velocity demand (rad/s), as :attr:`stream`'s spec says."""
        self.stream.on_setpoint(t_s, value)

    def sent(self, command_v: float) -> None:
        """Book the command that went out to the valve (V): the stuck-angle check and
        the valve-following check compare against it."""
        self.last_command_v = command_v
        self.checks.command(command_v)

    def applied(self, command_v: float) -> None:
        """Book the command the valve holds (V; 0 in a dry run or at null): the
        controller's spool model and the estimator's flow regressor run on it."""
        self.controller.applied(command_v)

    # -- offline -------------------------------------------------------------------
    def follow(self, s: Measurement, in_control: bool, held_command_v: float) -> Sensed:
        """A recorded sample: the command held over the last period and whether the
        loop was in control are the log's; the estimator learns as :meth:`step` made it
        learn (a DIARC controller), and the observer gets the model's acceleration."""
        self.last_command_v = held_command_v
        self.applied(held_command_v)
        sensed = self.sense(s)
        x = sensed.state
        if in_control and x is not None:
            self._accel = self.controller.replay(x)
        else:
            if x is not None:
                self.controller.observe(x)
            self._accel = 0.0
        return sensed
