"""The controller's nominal model of the actuator: kinematics, chambers and valve map.

This is what the gateway knows of the machine, from its configuration; it never sees
the plant emulator's model. Conventions (shared with the DBC contract):

- joint angle ``q`` (rad), positive lifts the boom; rod fully retracted at ``q = 0``;
- chamber A is the piston side (area ``S1``), B the rod side (``S2``);
- ``FL = P1 S1 - P2 S2`` (N) is the cylinder force, positive extends the rod;
- valve command ``u`` (V), positive connects A to supply and B to tank.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import ActuatorConfig


@dataclass(frozen=True)
class Kinematics:
    """Linkage geometry at one angle.

    Attributes
    ----------
    jx : float
        ``dLc/dq`` (m/rad), the joint Jacobian of paper eq. (1).
    djx : float
        ``d Jx / dq`` (m/rad^2).
    v1, v2 : float
        Chamber volumes (m^3).
    """

    jx: float
    djx: float
    v1: float
    v2: float
    gravity_nm: float
    dgravity_nm_rad: float


class Actuator:
    """Nominal actuator model; all methods are pure functions of their arguments and of
    :attr:`supply_pressure_pa`."""

    def __init__(self, cfg: ActuatorConfig) -> None:
        self.cfg = cfg
        self.s1 = cfg.area_a_m2
        self.s2 = cfg.area_b_m2
        self.kq = cfg.valve_flow_gain_m3_s_v_sqrtpa
        self.u_max = cfg.command_limit_v
        self._ab = cfg.linkage_a_m * cfg.linkage_b_m
        self._a2b2 = cfg.linkage_a_m**2 + cfg.linkage_b_m**2
        self._lc0 = math.sqrt(self._a2b2 - 2 * self._ab * math.cos(cfg.linkage_phi0_rad))
        self._pcr2 = cfg.valve_transition_pressure_pa**2
        #: Supply pressure (Pa) of the valve map: the configured one, or the measured one
        #: while the gateway runs degraded on a low supply.
        self.supply_pressure_pa = cfg.supply_pressure_pa
        self._kin_q: float | None = None
        self._kin: Kinematics | None = None

    def kinematics(self, q: float) -> Kinematics:
        """Jacobian, its derivative, chamber volumes and gravity torque at angle ``q``.

        The last result is kept: the estimator and the control law ask for the same
        angle in each cycle."""
        if q == self._kin_q:
            return self._kin
        self._kin_q, self._kin = q, self._kinematics(q)
        return self._kin

    def _kinematics(self, q: float) -> Kinematics:
        c = self.cfg
        phi = q + c.linkage_phi0_rad
        lc = math.sqrt(self._a2b2 - 2 * self._ab * math.cos(phi))
        jx = self._ab * math.sin(phi) / lc
        djx = (self._ab * math.cos(phi) - jx * jx) / lc
        x = lc - self._lc0
        g0 = c.gravity_torque_nm
        return Kinematics(jx, djx, c.dead_volume_a_m3 + self.s1 * x,
                          c.dead_volume_b_m3 - self.s2 * x, g0 * math.cos(q), -g0 * math.sin(q))

    def volume_potential(self, kin: Kinematics) -> float:
        """``Lambda(q) = S1 ln V1 - S2 ln V2`` (m^2) at ``kin = kinematics(q)``.

        Its time derivative is ``dLambda/dt = Jx f1 q'``.

        ``f1 = S1^2/V1 + S2^2/V2`` is paper eq. (11)'s; this lets the estimator take the
        compressibility-free flow ``Jx f1 q'`` as an exact derivative of the angle,
        without a velocity estimate.
        """
        return self.s1 * math.log(kin.v1) - self.s2 * math.log(kin.v2)

    def _fp(self, dp: float) -> float:
        return dp / (dp * dp + self._pcr2) ** 0.25

    def flow_map(self, positive: bool, p1: float, p2: float, v1: float, v2: float) -> float:
        """``g`` (m^2 / (s V)) such that the load flow is ``QL = kq u g`` for that sign of ``u``.

        ``QL = S1 Q1 / V1 + S2 Q2 / V2`` with paper eq. (5) and the regularised root.
        """
        c = self.cfg
        if positive:
            return self.s1 * self._fp(self.supply_pressure_pa - p1) / v1 + \
                self.s2 * self._fp(p2 - c.tank_pressure_pa) / v2
        return self.s1 * self._fp(p1 - c.tank_pressure_pa) / v1 + \
            self.s2 * self._fp(self.supply_pressure_pa - p2) / v2

    def load_flow(self, u: float, p1: float, p2: float, v1: float, v2: float) -> float:
        """``QL`` (m^2/s) for command ``u`` (V, saturated) at pressures ``p1``, ``p2`` (Pa)."""
        u = min(max(u, -self.u_max), self.u_max)
        return self.kq * u * self.flow_map(u >= 0.0, p1, p2, v1, v2)

    def command_for_flow(self, q_ld: float, p1: float, p2: float, v1: float, v2: float) -> float:
        """Invert the valve map: the command (V, saturated) that gives load flow ``q_ld``."""
        g = self.flow_map(q_ld >= 0.0, p1, p2, v1, v2)
        if g <= 0.0:
            return 0.0
        u = q_ld / (self.kq * g)
        return min(max(u, -self.u_max), self.u_max)
