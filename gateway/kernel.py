"""The loop's steady sample in one compiled call: from the sample to the command's bytes.

:class:`~gateway.cycle.ControlCycle` is the statement of what the gateway does with a
sample, and every path runs it: the simulation, the offline replay, and the bus node
whenever anything happens. While the loop is steady, in control and healthy, the bus
node hands its samples to a :class:`SampleKernel` instead: the same steps compiled
into one call, and the command frame written in it, so that what is left in Python
per sample is receiving the frames and sending one::

    checks (range, jump, stuck; supply) -> observer -> pressure steps (offsets out;
    a step is the Python path's) -> supervisor (healthy) ->
    reference -> DIARC (spool model, estimator, law, fast compensation) ->
    soft limits -> the DBC's resolution -> ValveCommand bytes (counter, CRC)

It runs only on what it can give exactly as the Python path does (``tests/
test_kernel.py`` holds the two equal byte for byte on recorded runs): a DIARC loop in
control with no fault flag up, the reference not resuming, the ramp-in armed, the
estimator's filters running, one period since the last sample, on a profile whose
valve command it can write in one call. A sample it cannot take (an implausible one,
a low supply) it leaves untouched and says so; the node then gives the state back to
the Python objects (:meth:`SampleKernel.release`) and runs :class:`ControlCycle` on it,
and takes the state again (:meth:`SampleKernel.take`) once the loop is steady again.

While it holds the state it also takes the plain sample from its two frames' bytes
(:func:`pair_step`, :meth:`SampleKernel.pair`): the length and CRC of each, their
counters against the frame monitor's and the sample assembler's last ones, the pair's
timing, the signals, then the step above, in one call; anything else it leaves to the
node's Python path as it came (:meth:`gateway.node.GatewayNode.on_message`).

While the kernel holds the state, the Python objects' copies of it are old: whoever
reads them (the node's health checks, its reports) releases it first. The estimator's
state vector, the control law's constants and the valve check's ring of recent
commands are shared arrays, never copied.
"""

from __future__ import annotations

import math

import numpy as np
from numba import carray, njit, types
from numba.extending import intrinsic

from hydraulic_hil_dbc.values import CommandMode, GatewayMode
from hydraulic_hil_dbc.e2e import COUNTER_MASK, COUNTER_MODULO

from .assembler import WRAP_PERIODS
from .codec import READ_OK, GatewayCodec, entry_point, read_frame, write_frame
from .controller import Diarc, backstepping_law
from .cycle import ControlCycle
from .estimator import _TH, update_step
from .measurement import StateEstimate
from .supervision import pressure_book, pressure_step, suspect_free
from .trajectory import ReferenceKind, reference_at

# The state the kernel holds (float64): the observer's [q, v, b]; the last sample's
# state (the sample feed's); the checks' last angle and raw readings, and the angle at
# which each pressure last changed; the cycle's last command, model acceleration,
# reference time, last sample time and arming time; DIARC's dc1, dc2 and command held;
# the spool model's states.
(F_OBS_Q, F_OBS_V, F_OBS_B, F_X_Q, F_X_V, F_X_P1, F_X_P2, F_LAST_ANGLE, F_RAW_Q, F_RAW_P1,
 F_RAW_P2, F_MOVED_P1, F_MOVED_P2, F_LAST_CMD, F_ACCEL, F_T_REF, F_T_LAST, F_ARMED_T,
 F_DC1, F_DC2, F_U_HELD, F_XI0, F_XI1, F_SPOOL_U, N_F) = range(25)
# (int64): samples the angle has not changed; the supervisor's healthy run; the position
# in the ring of recent commands; the valve command's alive counter (E2E's, the node's)
# and its counter of a width of its own (a device profile's, the codec's).
I_ANGLE_SAME, I_HEALTHY_RUN, I_RING, I_TX_COUNTER, I_CMD_COUNT, N_I = range(6)
# The constants (float64).
(K_T, K_SUP_QMIN, K_SUP_QMAX, K_PMAX, K_RATE_MAX, K_STUCK_CMD, K_STUCK_N, K_TANK,
 K_TRAVEL, K_SUPPLY, K_LOW_FRAC, K_MIN_FRAC, K_OBS0, K_OBS1, K_OBS2, K_REF_KIND, K_REF1,
 K_REF2, K_REF3, K_REF4, K_REF5, K_DC_W, K_G_DC1, K_G_DC2, K_DC1_MAX, K_DC2_MAX, K_ORDER,
 K_COMP, K_SPOOL_K, K_A1, K_A2, K_AF1, K_AF2, K_B1, K_B2, K_SPOOL_UMAX, K_CMD_LIMIT,
 K_SAFE_QMIN, K_SAFE_QMAX, K_RAMP_IN, K_SENT_RAW_LO, K_SENT_RAW_HI, K_SENT_GAIN,
 K_SENT_BIAS, K_SENT_SCALE, K_SENT_OFFSET, K_MODE_VALUE, K_SLOT_MODE, K_SLOT_SOURCE,
 K_SLOT_COUNTER, K_OWN_MODULUS, K_LENGTH, K_DATA_ID, N_K) = range(54)

#: :meth:`SampleKernel.step`: the sample left to the Python path (implausible, low
#: supply); otherwise the soft limit that acted: none, command, angle, ramp.
REFUSED, LIMIT_NONE, LIMIT_COMMAND, LIMIT_ANGLE, LIMIT_RAMP = -1, 0, 1, 2, 3
LIMITS = (None, "command", "angle", "ramp")
# The outputs: the reference angle (rad), the command sent (V), the estimator's change
# detector reset (1.0) or not.
O_REF, O_U, O_RESET, O_ANGLE, N_O = range(5)
# The receive side's constants (float64, :meth:`SampleKernel.reads`): each sensor
# frame's length and E2E data ID; the Encoder record's angle gain and bias, velocity
# slot (-1: none), gain and bias, validity slot (-1: none); the Pressures record's
# gains and biases of A and B, supply slot (-1: none), gain and bias; the period, half
# of it (a pair parted by more is stale) and the silence after which the counter may
# have wrapped (s), as the sample assembler has them.
(R_E_LEN, R_E_ID, R_P_LEN, R_P_ID, R_GA, R_BA, R_IV, R_GV, R_BV, R_IOK, R_GPA, R_BPA,
 R_GPB, R_BPB, R_JS, R_GS, R_BS, R_T, R_HALF_T, R_WRAP, N_R) = range(21)


@njit(cache=True)
def _as_sent(k: np.ndarray, u: float) -> float:  # pragma: no cover - compiled
    """:meth:`gateway.codec.GatewayCodec.command_as_sent`."""
    u = u if math.isfinite(u) else 0.0
    raw = ((u - k[K_SENT_BIAS]) / k[K_SENT_GAIN] - k[K_SENT_OFFSET]) / k[K_SENT_SCALE]
    x = np.rint(min(max(raw, k[K_SENT_RAW_LO]), k[K_SENT_RAW_HI])) * k[K_SENT_SCALE] + \
        k[K_SENT_OFFSET]
    return k[K_SENT_GAIN] * x + k[K_SENT_BIAS]


@njit(cache=True)
def sample_step(f, i, k, ring, est_st, est_c, act, law_act, gains, psi, spec, packing,
                values, frame, out, pc, t_s, q, w, has_w, p1, p2, ps, has_ps,
                counter):  # pragma: no cover - compiled
    """One steady sample, as :meth:`ControlCycle.step` and the node's command do it.

    ``f``, ``i``, ``k``: the state and constants above; ``ring``: the valve check's
    recent commands (shared); ``est_st``, ``est_c``: the estimator's state and
    constants (shared); ``act``: the actuator's constants (the estimator's), ``law_act``,
    ``gains``, ``psi``: the control law's; ``spec``, ``packing``, ``values``, ``frame``:
    the valve command's layout (:meth:`gateway.codec.FrameLayout.packed`), a scratch
    row and the frame written; ``out``: the outputs above; ``pc``: the pressure step
    check's (:class:`gateway.supervision.PressureSteps`, shared: a step found is the
    Python path's, the offsets in force are taken out here). The sample: time ``t_s``
    (s), angle ``q`` (rad), velocity ``w`` (rad/s; ``has_w`` False: none), chamber
    pressures ``p1``, ``p2`` and supply ``ps`` (Pa; ``has_ps`` False: none), its
    ``counter``. Returns :data:`REFUSED` with nothing changed, or the soft limit that
    acted.
    """
    T = k[K_T]
    # -- checks (SampleChecks.sample, steps 1), into locals until the sample is taken
    if not (math.isfinite(q) and math.isfinite(p1) and math.isfinite(p2)):
        return REFUSED
    if has_w and not math.isfinite(w):  # (no check judges it: the Python path's NaNs)
        return REFUSED
    if not k[K_SUP_QMIN] <= q <= k[K_SUP_QMAX] or not (
            0.0 <= p1 <= k[K_PMAX] and 0.0 <= p2 <= k[K_PMAX]):
        return REFUSED
    if abs(q - f[F_LAST_ANGLE]) > k[K_RATE_MAX] * T:  # one period since the last
        return REFUSED
    angle_same = i[I_ANGLE_SAME]
    if q != f[F_RAW_Q]:
        angle_same = 0
    elif abs(f[F_LAST_CMD]) >= k[K_STUCK_CMD]:
        angle_same += 1
        if angle_same >= k[K_STUCK_N]:
            return REFUSED
    supply_check = ps if has_ps else k[K_SUPPLY]
    moved1, moved2 = f[F_MOVED_P1], f[F_MOVED_P2]
    held = not k[K_TANK] * 1.01 < p1 < supply_check * 0.99
    if p1 != f[F_RAW_P1] or held:
        moved1 = q
    elif abs(q - moved1) >= k[K_TRAVEL]:
        return REFUSED
    held = not k[K_TANK] * 1.01 < p2 < supply_check * 0.99
    if p2 != f[F_RAW_P2] or held:
        moved2 = q
    elif abs(q - moved2) >= k[K_TRAVEL]:
        return REFUSED
    if has_ps:  # SampleChecks.supply: a low supply is the Python path's
        r = ps / k[K_SUPPLY] if math.isfinite(ps) else 0.0
        if r < k[K_LOW_FRAC] or r < k[K_MIN_FRAC]:
            return REFUSED
    # -- observer (StateObserver.update), into locals
    if has_w:
        oq, ov, ob = q, w, 0.0
    else:
        acc = f[F_ACCEL] + f[F_OBS_B]
        q_pred = f[F_OBS_Q] + T * f[F_OBS_V] + 0.5 * T * T * acc
        v_pred = f[F_OBS_V] + T * acc
        e = q - q_pred
        oq, ov, ob = (q_pred + k[K_OBS0] * e, v_pred + k[K_OBS1] * e,
                      f[F_OBS_B] + k[K_OBS2] * e)
    # -- the pressure step check (PressureSteps.check): a step is the Python path's;
    # the spool at the start of the period ending (SpoolModel.start_v)
    order = int(k[K_ORDER])
    if order == 0:
        spool_start = f[F_U_HELD]
    elif order == 1:
        spool_start = 0.0 + k[K_B1] * f[F_XI0]
    else:
        spool_start = 0.0 + k[K_B1] * f[F_XI1] + k[K_B2] * f[F_XI0]
    stepped, p1c, p2c, d, _, v1, v2 = pressure_step(
        pc, act, p1, p2, q, spool_start, est_st[_TH[0] + 5], k[K_SUPPLY], 1)
    if stepped != 0:
        return REFUSED
    # -- taken: the checks' state, the observer's, the pressure check's
    pressure_book(pc, 0, p1, p2, p1c, p2c, d, 0.0, v1, v2, k[K_SUPPLY], angle_same)
    f[F_LAST_ANGLE], f[F_RAW_Q], f[F_RAW_P1], f[F_RAW_P2] = q, q, p1, p2
    f[F_MOVED_P1], f[F_MOVED_P2] = moved1, moved2
    i[I_ANGLE_SAME] = angle_same
    f[F_OBS_Q], f[F_OBS_V], f[F_OBS_B] = oq, ov, ob
    v = ov
    p1, p2 = p1c, p2c
    f[F_X_Q], f[F_X_V], f[F_X_P1], f[F_X_P2] = q, v, p1, p2
    # -- supervisor: healthy, in control
    i[I_HEALTHY_RUN] += 1
    # -- reference: it advances while in control
    f[F_T_REF] += t_s - f[F_T_LAST]
    f[F_T_LAST] = t_s
    qd, wd, ad, jd = reference_at(k[K_REF_KIND], k[K_REF1], k[K_REF2], k[K_REF3],
                                  k[K_REF4], k[K_REF5], f[F_T_REF])
    # -- DIARC: the spool model over the period ending, the estimator, the law
    u_held = f[F_U_HELD]
    if order == 0:
        f[F_SPOOL_U] = u_held
        start = end = u_held
    else:
        xi0, xi1 = f[F_XI0], f[F_XI1]
        umax = k[K_SPOOL_UMAX]
        new = min(max(u_held, -umax), umax)
        if order == 1:
            start = 0.0 + k[K_B1] * xi0
            new -= k[K_A1] * xi0
            f[F_XI0] = new
            end = 0.0 + k[K_B1] * new
        else:
            start = 0.0 + k[K_B1] * xi1 + k[K_B2] * xi0
            new -= k[K_A1] * xi1
            new -= k[K_A2] * xi0
            f[F_XI0], f[F_XI1] = xi1, new
            end = 0.0 + k[K_B1] * new + k[K_B2] * xi1
    learn = suspect_free(pc, angle_same)  # (ControlCycle.sense)
    out[O_RESET] = 1.0 if update_step(est_st, est_c, act, q, v, p1, p2, start, end,
                                      k[K_SUPPLY], False, learn) else 0.0
    theta = est_st[_TH[0]:_TH[1]]
    res = backstepping_law(law_act, gains, qd, wd, ad, jd, q, v, p1, p2, theta, f[F_DC1],
                           f[F_DC2], k[K_SUPPLY], psi)
    u, z2, z3 = res[0], res[2], res[3]
    dc1, dc2 = f[F_DC1], f[F_DC2]
    wt = k[K_DC_W]
    if wt:
        dc1, dc2 = res[5], res[6]
    dt = T * (1 - wt)
    f[F_DC1] = min(max(dc1 + dt * k[K_G_DC1] * z2, -k[K_DC1_MAX]), k[K_DC1_MAX])
    f[F_DC2] = min(max(dc2 + dt * k[K_G_DC2] * z3, -k[K_DC2_MAX]), k[K_DC2_MAX])
    if k[K_COMP]:  # SpoolModel.command
        c = k[K_SPOOL_K] * u
        if order == 1:
            c += (k[K_A1] - k[K_AF1]) * f[F_XI0]
        else:
            c += (k[K_A1] - k[K_AF1]) * f[F_XI1]
            c += (k[K_A2] - k[K_AF2]) * f[F_XI0]
        u = min(max(c, -k[K_SPOOL_UMAX]), k[K_SPOOL_UMAX])
    f[F_ACCEL] = res[4]
    # -- the soft limits (CommandLimits.apply)
    why = LIMIT_NONE
    lim = k[K_CMD_LIMIT]
    v_lim = min(max(u, -lim), lim)
    if v_lim != u:
        why = LIMIT_COMMAND
    if (v_lim > 0.0 and q >= k[K_SAFE_QMAX]) or (v_lim < 0.0 and q <= k[K_SAFE_QMIN]):
        v_lim, why = 0.0, LIMIT_ANGLE
    armed_s = t_s - f[F_ARMED_T]
    if armed_s < k[K_RAMP_IN]:
        bound = lim * max(armed_s, 0.0) / k[K_RAMP_IN]
        if abs(v_lim) > bound:
            v_lim = math.copysign(bound, v_lim)
            if why == LIMIT_NONE:
                why = LIMIT_RAMP
    u = _as_sent(k, v_lim)
    # -- held and sent (ControlCycle.applied, .sent): the valve check's ring
    f[F_U_HELD] = u
    f[F_LAST_CMD] = u
    ring[i[I_RING]] = u
    i[I_RING] = (i[I_RING] + 1) % ring.shape[0]
    # -- the command frame (GatewayCodec.encode_command)
    values[0] = (_as_sent(k, u) - k[K_SENT_BIAS]) / k[K_SENT_GAIN]
    if k[K_SLOT_MODE] >= 0:
        values[int(k[K_SLOT_MODE])] = k[K_MODE_VALUE]
    if k[K_SLOT_SOURCE] >= 0:
        values[int(k[K_SLOT_SOURCE])] = counter & COUNTER_MASK
    tx = i[I_TX_COUNTER]
    if k[K_SLOT_COUNTER] >= 0:
        if k[K_OWN_MODULUS]:  # a counter of its own width, counting alone
            values[int(k[K_SLOT_COUNTER])] = i[I_CMD_COUNT]
            i[I_CMD_COUNT] = (i[I_CMD_COUNT] + 1) % int(k[K_OWN_MODULUS])
        else:
            values[int(k[K_SLOT_COUNTER])] = tx & COUNTER_MASK
    write_frame(int(k[K_LENGTH]), int(k[K_DATA_ID]), tx, spec, packing, values, frame)
    i[I_TX_COUNTER] = (tx + 1) & COUNTER_MASK
    out[O_REF], out[O_U] = qd, u
    return why


@njit(cache=True)
def pair_step(f, i, k, ring, est_st, est_c, act, law_act, gains, psi, spec, packing,
              values, frame, out, pc, r, e_spec, e_gains, p_spec, p_gains, read, data_e, data_p,
              t_e, t_p, k_last, last_ce, last_cp, last_c,
              last_t):  # pragma: no cover - compiled
    """A steady sample from its two frames' bytes, as the node's receive path, the frame
    monitor and the sample assembler take them, then :func:`sample_step`.

    ``r``: the receive side's constants above; ``e_spec``, ``e_gains``, ``p_spec``,
    ``p_gains``: the Encoder's and the Pressures' layouts (:meth:`gateway.codec.
    FrameLayout.packed`), ``read`` a scratch row; the rest before them as in
    :func:`sample_step`. The frames: ``data_e`` received at ``t_e`` and ``data_p`` at
    ``t_p`` (s). The state around it, the node's: the last sample's index ``k_last``,
    counter ``last_c`` and receive time ``last_t`` (s), the last counters of the two
    messages ``last_ce``, ``last_cp`` (-1: none yet). Only the plain case is taken: both
    frames whole and of the same alive counter, one more than each message's last and
    the last sample's, the second within half a period of the first, no silence long
    enough for the counter to have wrapped. Returns :data:`REFUSED` with nothing changed
    (the Python path's), or the soft limit that acted; the angle in ``out[O_ANGLE]``.
    """
    if read_frame(data_e, int(r[R_E_LEN]), int(r[R_E_ID]), e_spec, e_gains, read) != READ_OK:
        return REFUSED
    c = data_e[1] & COUNTER_MASK
    if last_ce < 0 or last_cp < 0 or last_c < 0 or (c - last_ce) % COUNTER_MODULO != 1 \
            or (c - last_cp) % COUNTER_MODULO != 1 or (c - last_c) % COUNTER_MODULO != 1:
        return REFUSED
    if t_p - t_e > r[R_HALF_T] or t_e - last_t > r[R_WRAP]:
        return REFUSED
    q = r[R_GA] * read[0] + r[R_BA]
    iv, iok = int(r[R_IV]), int(r[R_IOK])
    has_w = iv >= 0 and (iok < 0 or read[iok] != 0.0)
    w = r[R_GV] * read[iv] + r[R_BV] if has_w else 0.0
    if read_frame(data_p, int(r[R_P_LEN]), int(r[R_P_ID]), p_spec, p_gains, read) != READ_OK:
        return REFUSED
    if data_p[1] & COUNTER_MASK != c:
        return REFUSED
    p1 = r[R_GPA] * read[0] + r[R_BPA]
    p2 = r[R_GPB] * read[1] + r[R_BPB]
    js = int(r[R_JS])
    ps = r[R_GS] * read[js] + r[R_BS] if js >= 0 else 0.0
    out[O_ANGLE] = q
    return sample_step(f, i, k, ring, est_st, est_c, act, law_act, gains, psi, spec,
                       packing, values, frame, out, pc, (k_last + 1) * r[R_T], q, w, has_w,
                       p1, p2, ps, js >= 0, c)


# -- the arrays by address ------------------------------------------------------------
# numba's entry point unboxes every array argument (0.08 us each: the pair call, with
# 21 of them, took 2.5 us, 1.2 us with the table). The kernel's arrays are fixed for its
# life (it holds a reference to each, and the Python objects write into them in place),
# so the calls take one table of their addresses and shapes instead
# (:func:`address_table`), and the compiled side views them where they are (numba's
# ``carray``): the same arrays, the same code.

def _pointer_to(dtype: types.Type):
    @intrinsic
    def at(typingctx, address):  # pragma: no cover - compiled
        sig = types.CPointer(dtype)(types.int64)

        def codegen(context, builder, signature, args):
            return builder.inttoptr(args[0], context.get_value_type(sig.return_type))
        return sig, codegen
    return at


_F64_AT, _I64_AT, _U8_AT = (_pointer_to(t) for t in (types.float64, types.int64, types.uint8))
# Each slot's dtype and number of dimensions: sample_step's 16 arrays, then pair_step's
# 6 more.
_SLOTS = ((np.float64, 1), (np.int64, 1)) + ((np.float64, 1),) * 8 + \
    ((np.int64, 2), (np.float64, 2), (np.float64, 1), (np.uint8, 1), (np.float64, 1),
     (np.float64, 1), (np.float64, 1), (np.int64, 2), (np.float64, 2), (np.int64, 2),
     (np.float64, 2), (np.float64, 1))


def address_table(arrays: tuple[np.ndarray, ...]) -> np.ndarray:
    """The addresses and shapes of ``arrays`` (sample_step's or pair_step's, in order)
    for :func:`step_call` and :func:`pair_call`: three int64 per array. The caller keeps
    the arrays alive as long as the table is used."""
    table = np.zeros(3 * len(arrays), dtype=np.int64)
    for n, (a, (dtype, ndim)) in enumerate(zip(arrays, _SLOTS)):
        if a.dtype != dtype or a.ndim != ndim or not a.flags.c_contiguous:
            raise TypeError(f"kernel array {n}: {a.dtype} {a.shape} is not a contiguous "
                            f"{np.dtype(dtype)} array of {ndim} dimension(s)")
        table[3 * n] = a.ctypes.data
        table[3 * n + 1] = a.shape[0]
        table[3 * n + 2] = a.shape[1] if ndim == 2 else 1
    return table


@njit(cache=True)
def _f(a, n):  # pragma: no cover - compiled
    return carray(_F64_AT(a[3 * n]), (a[3 * n + 1],))


@njit(cache=True)
def _i(a, n):  # pragma: no cover - compiled
    return carray(_I64_AT(a[3 * n]), (a[3 * n + 1],))


@njit(cache=True)
def _u8(a, n):  # pragma: no cover - compiled
    return carray(_U8_AT(a[3 * n]), (a[3 * n + 1],))


@njit(cache=True)
def _f2(a, n):  # pragma: no cover - compiled
    return carray(_F64_AT(a[3 * n]), (a[3 * n + 1], a[3 * n + 2]))


@njit(cache=True)
def _i2(a, n):  # pragma: no cover - compiled
    return carray(_I64_AT(a[3 * n]), (a[3 * n + 1], a[3 * n + 2]))


@njit(cache=True)
def _step_arrays(a):  # pragma: no cover - compiled
    """:func:`sample_step`'s 16 arrays from the table ``a``."""
    return (_f(a, 0), _i(a, 1), _f(a, 2), _f(a, 3), _f(a, 4), _f(a, 5), _f(a, 6), _f(a, 7),
            _f(a, 8), _f(a, 9), _i2(a, 10), _f2(a, 11), _f(a, 12), _u8(a, 13), _f(a, 14),
            _f(a, 15))


@njit(cache=True)
def step_call(a, t_s, angle_rad, w, has_w, p1, p2, ps, has_ps,
              counter):  # pragma: no cover - compiled
    """:func:`sample_step` on the arrays of the table ``a`` (:func:`address_table`)."""
    return sample_step(*_step_arrays(a), t_s, angle_rad, w, has_w, p1, p2, ps, has_ps,
                       counter)


@njit(cache=True)
def pair_call(a, data_e, data_p, t_e, t_p, k_last, last_ce, last_cp, last_c,
              last_t):  # pragma: no cover - compiled
    """:func:`pair_step` on the arrays of the table ``a`` (:func:`address_table`)."""
    return pair_step(*_step_arrays(a), _f(a, 16), _i2(a, 17), _f2(a, 18), _i2(a, 19),
                     _f2(a, 20), _f(a, 21), data_e, data_p, t_e, t_p, k_last, last_ce,
                     last_cp, last_c, last_t)


def _compiled(call, arrays: tuple[np.ndarray, ...], *args):
    """The entry point of ``call`` (:func:`step_call` or :func:`pair_call`), compiled or
    loaded from numba's cache by one call on copies of ``arrays`` (the shared arrays
    untouched) and ``args``."""
    copies = tuple(a.copy() for a in arrays)
    return entry_point(call, address_table(copies), *args)


def unavailable(cycle: ControlCycle, codec: GatewayCodec) -> str | None:
    """Why the kernel cannot serve this loop (None: it can): what it does not compile."""
    if not isinstance(cycle.controller, Diarc):
        return f"controller {cycle.controller.name}"
    if not cycle.controller.estimator.compiled:
        return "the estimator on its Python path"
    if cycle.controller.spool.order > 2:
        return "a spool model above second order"
    if codec._cmd_packed is None:
        return "a valve command it cannot write in one call"
    if cycle._as_sent is None:
        return "no command frame's resolution"
    if cycle.trajectory.kind == ReferenceKind.RECORDED:
        return "a reference from a file"
    if cycle.trajectory.kind == ReferenceKind.STREAMED:
        return "a reference from the bus"
    return None


class SampleKernel:
    """The state of a steady loop and the compiled step that runs on it.

    Parameters
    ----------
    cycle : ControlCycle
        The loop's cycle: its objects keep the state while the kernel does not hold it.
    codec : GatewayCodec
        Writes the valve command (its layout, data ID and the DBC's resolution).
    """

    def __init__(self, cycle: ControlCycle, codec: GatewayCodec) -> None:
        why = unavailable(cycle, codec)
        if why is not None:
            raise ValueError(f"the compiled sample kernel does not serve {why}")
        self.cycle, self.codec = cycle, codec
        ctrl: Diarc = cycle.controller
        chk, spool, lim = cycle.checks, ctrl.spool, cycle.limits.cfg
        sup = chk.sup
        traj = cycle.trajectory
        cmd_names = [n for n in (codec._cmd.signal, codec._cmd_mode, codec._cmd_source,
                                 codec._cmd_counter) if n]
        slot = {n: j for j, n in enumerate(cmd_names)}
        a, af, b = (list(x) + [0.0, 0.0] for x in (spool._a, spool._af, spool._b))
        k = np.zeros(N_K)
        for index, value in (
                (K_T, cycle.period_s), (K_SUP_QMIN, sup.angle_min_rad),
                (K_SUP_QMAX, sup.angle_max_rad), (K_PMAX, sup.pressure_max_pa),
                (K_RATE_MAX, sup.angle_rate_max_rad_s), (K_STUCK_CMD, sup.stuck_command_v),
                (K_STUCK_N, sup.stuck_samples), (K_TANK, chk.tank_pa),
                (K_TRAVEL, sup.stuck_travel_rad), (K_SUPPLY, chk.supply_nominal_pa),
                (K_LOW_FRAC, sup.supply_low_fraction), (K_MIN_FRAC, sup.supply_min_fraction),
                (K_OBS0, cycle.observer.gain[0]), (K_OBS1, cycle.observer.gain[1]),
                (K_OBS2, cycle.observer.gain[2]),
                *zip((K_REF_KIND, K_REF1, K_REF2, K_REF3, K_REF4, K_REF5), traj.params()),
                (K_DC_W, ctrl.dc_weight), (K_G_DC1, ctrl.gamma_dc1),
                (K_G_DC2, ctrl.gamma_dc2), (K_DC1_MAX, ctrl.dc1_max),
                (K_DC2_MAX, ctrl.dc2_max), (K_ORDER, spool.order),
                (K_COMP, spool.compensating), (K_SPOOL_K, spool._k), (K_A1, a[0]),
                (K_A2, a[1]), (K_AF1, af[0]), (K_AF2, af[1]), (K_B1, b[0]), (K_B2, b[1]),
                (K_SPOOL_UMAX, spool.u_max), (K_CMD_LIMIT, lim.command_limit_v),
                (K_SAFE_QMIN, lim.angle_min_rad), (K_SAFE_QMAX, lim.angle_max_rad),
                (K_RAMP_IN, lim.ramp_in_s), (K_SENT_RAW_LO, codec._cmd_raw[0]),
                (K_SENT_RAW_HI, codec._cmd_raw[1]),
                (K_SENT_GAIN, codec._cmd.gain), (K_SENT_BIAS, codec._cmd.bias),
                (K_SENT_SCALE, codec._cmd_scale[0]), (K_SENT_OFFSET, codec._cmd_scale[1]),
                (K_MODE_VALUE, codec._mode_values[CommandMode.CONTROL]),
                (K_SLOT_MODE, slot.get(codec._cmd_mode, -1)),
                (K_SLOT_SOURCE, slot.get(codec._cmd_source, -1)),
                (K_SLOT_COUNTER, slot.get(codec._cmd_counter, -1)),
                (K_OWN_MODULUS, 0 if codec._cmd_e2e or not codec._cmd_counter
                 else codec._cmd_modulus),
                (K_LENGTH, codec._cmd_packed.length), (K_DATA_ID, codec._cmd_packed.data_id)):
            k[index] = value
        self.k = k
        self.f = np.zeros(N_F)
        self.i = np.zeros(N_I, dtype=np.int64)
        self.out = np.zeros(N_O)
        self._frame = np.zeros(codec._cmd_packed.length, dtype=np.uint8)
        self._values = np.zeros(len(cmd_names))
        est, law = ctrl.estimator, ctrl.law
        self._args = (self.f, self.i, k, chk._commands, est._st, est._c, est.act.constants,
                      law.constants, law._gains, law._psi, codec._cmd_packed.spec,
                      codec._cmd_packed.gains, self._values, self._frame, self.out,
                      cycle.pressure.pc)
        self._table = address_table(self._args)
        # Compiled (or loaded from numba's cache) now, not at the first steady sample.
        self._step = _compiled(step_call, self._args, 0.0, 0.0, 0.0, False, 1.0, 1.0, 1.0,
                               True, 0)
        #: Whether the kernel holds the loop's state (the Python objects' copy is old).
        self.held = False
        #: Samples it took (of them from their frames' bytes, :meth:`pair`); times it
        #: took and gave back the state.
        self.cycles = self.pairs = self.takes = 0

    def steady(self) -> bool:
        """Whether the loop is where the kernel gives what :class:`ControlCycle` would:
        in control, not resuming, armed, the estimator's filters running, no stuck
        reading, the nominal supply."""
        c = self.cycle
        ctrl, chk = c.controller, c.checks
        return (c.supervisor.mode == GatewayMode.RUN and c._resume_from is None
                and c._armed_t is not None and ctrl._started and not ctrl.estimator._first
                and c.observer._x is not None and c.feed._x is not None
                and not any(chk._stuck) and chk._last_angle is not None
                and None not in chk._last_raw
                and c.actuator.supply_pressure_pa == chk.supply_nominal_pa)

    def take(self, tx_counter: int) -> None:
        """Take the state from the Python objects (the loop is :meth:`steady`);
        ``tx_counter``: the valve command's next alive counter."""
        c = self.cycle
        ctrl, chk, f = c.controller, c.checks, self.f
        f[F_OBS_Q:F_OBS_B + 1] = c.observer._x
        f[F_X_Q:F_X_P2 + 1] = c.feed._x
        f[F_LAST_ANGLE] = chk._last_angle
        f[F_RAW_Q:F_RAW_P2 + 1] = chk._last_raw
        f[F_MOVED_P1], f[F_MOVED_P2] = chk._moved_from[1], chk._moved_from[2]
        f[F_LAST_CMD], f[F_ACCEL] = c.last_command_v, c._accel
        f[F_T_REF], f[F_T_LAST], f[F_ARMED_T] = c._t_ref, c._t_last, c._armed_t
        f[F_DC1], f[F_DC2], f[F_U_HELD] = ctrl.dc1, ctrl.dc2, ctrl._u_held
        spool = ctrl.spool
        if spool.order == 0:
            f[F_SPOOL_U] = spool._u
        else:
            f[F_XI0:F_XI0 + spool.order] = spool._xi
        self.i[:] = (chk._angle_same, c.supervisor._healthy_run, chk._ci, tx_counter,
                     self.codec._cmd_count)
        self.held = True
        self.takes += 1

    def release(self) -> int:
        """Give the state back to the Python objects; the valve command's next alive
        counter."""
        c = self.cycle
        ctrl, chk = c.controller, c.checks
        f = self.f.tolist()
        angle_same, healthy_run, ring, tx, self.codec._cmd_count = self.i.tolist()
        c.observer._x = (f[F_OBS_Q], f[F_OBS_V], f[F_OBS_B])
        c.feed._x = StateEstimate(f[F_X_Q], f[F_X_V], f[F_X_P1], f[F_X_P2])
        chk._last_angle = f[F_LAST_ANGLE]
        chk._last_raw = [f[F_RAW_Q], f[F_RAW_P1], f[F_RAW_P2]]
        chk._moved_from[1], chk._moved_from[2] = f[F_MOVED_P1], f[F_MOVED_P2]
        chk._angle_same, chk._ci = angle_same, ring
        c.last_command_v, c._accel = f[F_LAST_CMD], f[F_ACCEL]
        c._t_ref, c._t_last = f[F_T_REF], f[F_T_LAST]
        c.supervisor._healthy_run = healthy_run
        ctrl.dc1, ctrl.dc2, ctrl._u_held = f[F_DC1], f[F_DC2], f[F_U_HELD]
        spool = ctrl.spool
        if spool.order == 0:
            spool._u = f[F_SPOOL_U]
        else:
            spool._xi = f[F_XI0:F_XI0 + spool.order]
        self.held = False
        return tx

    def step(self, t_s: float, angle_rad: float, velocity_rad_s: float | None,
             pressure_a_pa: float, pressure_b_pa: float, pressure_supply_pa: float | None,
             counter: int) -> int:
        """One steady sample (one period after the last): :data:`REFUSED` (nothing
        changed: the Python path's), or the soft limit that acted (:data:`LIMITS`); the
        command is in :attr:`out` and its frame in :meth:`frame`."""
        why = self._step(self._table, t_s, angle_rad,
                         0.0 if velocity_rad_s is None else velocity_rad_s,
                         velocity_rad_s is not None, pressure_a_pa, pressure_b_pa,
                         0.0 if pressure_supply_pa is None else pressure_supply_pa,
                         pressure_supply_pa is not None, counter)
        if why != REFUSED:
            self.cycles += 1
            if self.out[O_RESET]:
                self.cycle.controller.estimator._count_change()
        return why

    def frame(self) -> bytes:
        """The valve command frame the last :meth:`step` or :meth:`pair` wrote."""
        return self._frame.tobytes()

    def reads(self, layouts: tuple | None, period_s: float) -> bool:
        """Set up :meth:`pair`, the steady sample from its frames' bytes, on the Encoder's
        and the Pressures' compiled layouts (:meth:`gateway.codec.GatewayCodec.
        sample_layouts`; None: not read so) and the sample period (s) the node's
        assembler numbers the samples by; whether it applies."""
        if layouts is None:
            return False
        (enc, e_slots), (prs, p_slots) = layouts
        (_, ga, ba), (iv, gv, bv), (iok, _, _) = e_slots
        (_, gpa, bpa), (_, gpb, bpb), (js, gs, bs), _ = p_slots
        r = np.array([enc.length, enc.data_id, prs.length, prs.data_id, ga, ba,
                      -1 if iv is None else iv, gv, bv, -1 if iok is None else iok,
                      gpa, bpa, gpb, bpb, -1 if js is None else js, gs, bs, period_s,
                      0.5 * period_s, WRAP_PERIODS * period_s], dtype=np.float64)
        assert r.shape == (N_R,)
        read = np.zeros(max(enc.spec.shape[0], prs.spec.shape[0]))
        self._pair_args = (*self._args, r, enc.spec, enc.gains, prs.spec, prs.gains, read)
        self._pair_table = address_table(self._pair_args)
        self._pair = _compiled(pair_call, self._pair_args, bytes(enc.length),
                               bytes(prs.length), 0.0, 0.0, 0, -1, -1, -1, 0.0)
        return True

    def pair(self, data_e: bytes, data_p: bytes, t_e: float, t_p: float, k_last: int,
             last_ce: int, last_cp: int, last_c: int, last_t: float) -> int:
        """One steady sample from its Encoder frame ``data_e`` received at ``t_e`` (s) and
        its Pressures frame ``data_p`` at ``t_p``, after the last sample ``k_last`` of
        counter ``last_c`` received at ``last_t`` and the messages' last counters
        ``last_ce``, ``last_cp`` (-1: none): :func:`pair_step`. :data:`REFUSED` (nothing
        changed: the frames are the Python path's), or the soft limit that acted; the
        command in :attr:`out`, its frame in :meth:`frame`."""
        why = self._pair(self._pair_table, data_e, data_p, t_e, t_p, k_last, last_ce,
                         last_cp, last_c, last_t)
        if why != REFUSED:
            self.cycles += 1
            self.pairs += 1
            if self.out[O_RESET]:
                self.cycle.controller.estimator._count_change()
        return why
