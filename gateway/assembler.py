"""From decoded sensor frames to samples: one rule for the bus node and the log reader.

A sample is one Encoder frame and the Pressures frame of the same counter (or, with a
SYNC, the same SYNC), in either order. Each message has an alive counter of its own, so
"the same" is the two counters' difference the pairing last learned, 0 at the start: a
counter that skipped on one message only (``skip_counter`` on the Encoder) leaves the
two apart for good, and the pairing learns the new difference from the frames that come
back to back once the counter's jumps account for it (:data:`REALIGN_PAIRS`; a message
a period late is stale, not shifted). :class:`SampleAssembler` pairs them, holds the
last good pressures in for a Pressures frame that did not come, refuses a pair whose
second frame came more than half a period after the first (a stale sample, in real
time only), and numbers the samples by the Encoder's counter: the sample index ``k``
steps by the counter's difference modulo 16, by the clock only after a silence long
enough for the counter to have wrapped; a counter not newer than the last one is a
duplicate.

:class:`gateway.node.GatewayNode` feeds it the frames as it receives them and
:mod:`gateway.recording` the frames of a log in file order, so a log is rebuilt into
the samples the gateway cycled on. Pure: times are arguments, no bus, no clock.
"""

from __future__ import annotations

from collections.abc import Callable, MutableMapping
from typing import Any, Generic, NamedTuple, Protocol, TypeVar

from hydraulic_hil_dbc.e2e import COUNTER_MODULO

from .timing import MAX_DELTA_COUNTER

#: Periods an Encoder frame waits for its Pressures frame (in real time): they are sent
#: back to back; in-process threads (the virtual bus) can part them by 0.3 T.
PAIR_WAIT_PERIODS = 0.45
#: Periods of silence after which the 4-bit counter may have wrapped: the clock says
#: how many samples passed (in real time only).
WRAP_PERIODS = 15.5
#: Halves of a sample that do not pair but came back to back (the second within half a
#: period of the first, and less than half as far from it as the first from the frame
#: before it; in lockstep too, where the plant sends them together), this many in a row
#: with one counter difference, which the counter of the message ahead jumped to: that
#: difference is the pairing's from then on (the last of them pairs). One message's
#: counter skipping alone shifts it once and for good.
REALIGN_PAIRS = 3


class Counted(Protocol):
    counter: int


E = TypeVar("E", bound=Counted)
P = TypeVar("P", bound=Counted)


class Sample(NamedTuple, Generic[E, P]):
    """One assembled sample.

    ``t_s`` is the receive time (s) of its first frame, ``ref`` what the caller passed
    with the frame that completed it (the Encoder frame's for held pressures), ``k`` the
    sample index from the first sample and ``steps`` the periods since the last sample
    (1 at the first); ``held`` whether the pressures are older ones held in.
    """

    encoder: E
    pressures: P
    t_s: float
    ref: Any
    k: int
    steps: int
    held: bool


class SampleAssembler(Generic[E, P]):
    """Pair sensor frames into samples and number them.

    Parameters
    ----------
    period_s : float
        The sample period (s).
    hold_samples : int
        How many samples old held pressures may be (``[supervision]
        pressure_hold_samples``).
    counts : mutable mapping
        Where the events are counted (``incomplete_samples``, ``held_pressures``,
        ``late_samples``, ``duplicate_samples``, ``samples_lost``,
        ``pairing_realigned``); the caller's.
    on_event : callable, optional
        Called with ``"late_sample"``, ``"samples_lost"`` or ``"pairing_realigned"``
        when one happens.

    Attributes
    ----------
    lockstep : bool
        The plant runs in lockstep (it waits for the gateway): no pair is stale and the
        counter alone numbers the samples. Set by the caller when the plant says so.
    k : int
        The last sample's index (-1 before the first), stepped by the Encoder's counter.
    offset : int
        The Pressures frame's counter minus the Encoder frame's (modulo 16) in one
        sample: 0 until one message's counter skipped alone.
    pending_since : float or None
        Receive time (s) of an Encoder frame still waiting for its pressures.
    last_counter, last_t_s, first_t_s
        The last sample's counter and receive time, the first sample's receive time.
    """

    def __init__(self, period_s: float, hold_samples: int,
                 counts: MutableMapping[str, int],
                 on_event: Callable[[str], None] | None = None) -> None:
        self.period_s = period_s
        self.hold_samples = hold_samples
        self.counts = counts
        self.on_event = on_event or (lambda kind: None)
        self.lockstep = False
        self.k = -1
        self.last_counter: int | None = None
        self.last_t_s = 0.0
        self.first_t_s: float | None = None
        self.offset = 0
        # A half waiting for the other: (frame, receive time, ref, time since the sensor
        # frame before it; None for the first frame).
        self._enc: tuple[E, float, Any, float | None] | None = None
        self.pending_since: float | None = None
        self._prs: tuple[P, float, Any, float | None] | None = None
        self._last_rx_s: float | None = None  # the last sensor frame's receive time
        self._shift: tuple[int, int] | None = None  # (counter difference, times in a row)
        # Per message (Encoder, Pressures): its last counter, and the steps its counter
        # jumped beyond one a frame since the last pair that came together.
        self._last_c: list[int | None] = [None, None]
        self._jumped = [0, 0]
        #: The last good pressures (held in for a Pressures frame that does not come).
        self.last_pressures: P | None = None

    @property
    def waiting(self) -> bool:
        """Whether half a sample waits for its other half."""
        return self._enc is not None or self._prs is not None

    def pressures(self, frame: P, t_s: float, ref: Any = None) -> list[Sample[E, P]]:
        """A fresh Pressures frame received at ``t_s``: the samples it completes."""
        self.last_pressures = frame
        gap = self._arrived(1, frame.counter, t_s)
        enc = self._enc
        if enc is not None and self._one_sample(enc[0].counter, frame.counter, enc[1], t_s,
                                                enc[3]):
            self._enc = self.pending_since = None
            return self._pair(enc[0], frame, enc[1], t_s, ref, False)
        if self._prs is not None:
            self.counts["incomplete_samples"] += 1  # its encoder never came
        self._prs = (frame, t_s, ref, gap)
        return []

    def encoder(self, frame: E, t_s: float, ref: Any = None) -> list[Sample[E, P]]:
        """A fresh Encoder frame received at ``t_s``: the samples it completes (one
        still waiting for its pressures is settled first)."""
        out = self.resolve() if self._enc is not None else []
        gap = self._arrived(0, frame.counter, t_s)
        prs, self._prs = self._prs, None
        if prs is not None and self._one_sample(frame.counter, prs[0].counter, prs[1], t_s,
                                                prs[3]):
            return out + self._pair(frame, prs[0], prs[1], t_s, ref, False)
        if prs is not None:
            self.counts["incomplete_samples"] += 1
        self._enc, self.pending_since = (frame, t_s, ref, gap), t_s
        return out

    def resolve(self) -> list[Sample[E, P]]:
        """Settle an Encoder frame whose Pressures frame did not come: with the last
        pressures if they are at most ``hold_samples`` old, else dropped."""
        if self._enc is None:
            return []
        enc, t_s, ref, _ = self._enc
        self._enc = self.pending_since = None
        held = self.last_pressures
        age = None if held is None else (enc.counter + self.offset - held.counter) % COUNTER_MODULO
        if age is not None and 1 <= age <= self.hold_samples:
            self.counts["held_pressures"] += 1
            return self._number(enc, held, t_s, ref, True)
        self.counts["incomplete_samples"] += 1
        return []

    def took(self, counter: int, t_s: float, offset: int = 0) -> None:
        """A sample paired and numbered elsewhere (the gateway's compiled pair path, on
        what this takes as the plain case: the Encoder's counter ``counter`` one more
        than the last sample's and each message's next, the Pressures frame's
        ``offset`` on from it (the kernel's pairing: 0), in time): booked as
        :meth:`_number` books it, that difference the pairing's. Its pressures are the
        caller's to set in :attr:`last_pressures` before this is asked to hold them
        in."""
        self.k += 1
        self.last_counter, self.last_t_s = counter, t_s
        self.offset, self._shift, self._last_rx_s = offset % COUNTER_MODULO, None, t_s
        self._last_c, self._jumped = [counter, (counter + offset) % COUNTER_MODULO], [0, 0]

    def _arrived(self, which: int, counter: int, t_s: float) -> float | None:
        """A frame of the Encoder (``which`` 0) or the Pressures (1) of ``counter``
        received at ``t_s``: its counter's jump booked; the time since the sensor frame
        before it."""
        last = self._last_c[which]
        if last is not None and 1 < (counter - last) % COUNTER_MODULO <= MAX_DELTA_COUNTER:
            self._jumped[which] += (counter - last) % COUNTER_MODULO - 1
        self._last_c[which] = counter
        last, self._last_rx_s = self._last_rx_s, t_s
        return None if last is None else t_s - last

    def _one_sample(self, c_enc: int, c_prs: int, t_first: float, t_s: float,
                    gap_before: float | None) -> bool:
        """Whether an Encoder frame of counter ``c_enc`` and a Pressures frame of
        ``c_prs`` are one sample's: the second received at ``t_s``, the first at
        ``t_first``, ``gap_before`` after the sensor frame before it.

        They are when their counters' difference is the pairing's (:attr:`offset`).
        Another difference counts when the two came together (within half a period,
        and less than half as far apart as the first from the frame before it) and the
        message ahead got there by its counter's jumps since the last pair (it skipped;
        a message late by a period, ``delay``, did not jump, and its stale frames never
        pair with the next period's): the :data:`REALIGN_PAIRS`-th in a row makes it
        the pairing's. A pair that came together resets the count; halves that did not
        neither count nor reset it (after a shift every other neighbour is of another
        period), nor pair while it runs, the second kept for the next frame: the old
        difference would pair each Encoder frame with the next period's Pressures
        frame for good (lockstep: no pair is stale) or take that frame from its own
        period's Encoder frame (real time, as a stale pair)."""
        d = (c_prs - c_enc) % COUNTER_MODULO
        near = t_s - t_first
        together = gap_before is not None and 0.0 <= near < 0.5 * gap_before and \
            near <= 0.5 * self.period_s
        if d == self.offset:
            if together:
                self._shift, self._jumped = None, [0, 0]
            if together or self._shift is None:
                return True  # (:meth:`_pair` refuses a stale one)
            if not self.lockstep and near > 0.5 * self.period_s:
                self.counts["late_samples"] += 1  # stale, as _pair says; its frame kept
                self.on_event("late_sample")
            return False
        ahead = (d - self.offset) % COUNTER_MODULO  # the Pressures' counter this much further on
        if not together or (self._jumped[1] < ahead and self._jumped[0] < 16 - ahead):
            return False  # (a message late by a period: its counter did not jump)
        n = self._shift[1] + 1 if self._shift is not None and self._shift[0] == d else 1
        if n < REALIGN_PAIRS:
            self._shift = (d, n)
            return False
        self.offset, self._shift, self._jumped = d, None, [0, 0]
        self.counts["pairing_realigned"] += 1
        self.on_event("pairing_realigned")
        return True

    def _pair(self, enc: E, prs: P, t_first: float, t_last: float, ref: Any,
              held: bool) -> list[Sample[E, P]]:
        if not self.lockstep and t_last - t_first > 0.5 * self.period_s:
            self.counts["late_samples"] += 1  # sent together, one waited: stale
            self.on_event("late_sample")
            return []
        return self._number(enc, prs, t_first, ref, held)

    def _number(self, enc: E, prs: P, t_s: float, ref: Any,
                held: bool) -> list[Sample[E, P]]:
        """The sample's index from its counter; a duplicate is dropped."""
        if self.last_counter is None:
            step, self.k, self.first_t_s = 1, 0, t_s
        else:
            step = (enc.counter - self.last_counter) % COUNTER_MODULO
            gap, T = t_s - self.last_t_s, self.period_s
            if not self.lockstep and gap > WRAP_PERIODS * T:
                step = max(1, round(gap / T))  # the counter has wrapped: the clock says
            elif step == 0 or (step > MAX_DELTA_COUNTER and gap < 2 * T):
                self.counts["duplicate_samples"] += 1  # not newer than the last one
                return []
            # Otherwise the counter says how many samples passed: a sender catching up
            # after a stall bunches its frames, so arrival times cannot.
            self.k += step
        self.last_counter, self.last_t_s = enc.counter, t_s
        if step > 1:
            self.counts["samples_lost"] += step - 1
            self.on_event("samples_lost")
        return [Sample(enc, prs, t_s, ref, self.k, step, held)]
