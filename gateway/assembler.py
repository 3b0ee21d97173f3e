"""From decoded sensor frames to samples: one rule for the bus node and the log reader.

A sample is one Encoder frame and the Pressures frame of the same counter (or, with a
SYNC, the same SYNC), in either order. :class:`SampleAssembler` pairs them, holds the
last good pressures in for a Pressures frame that did not come, refuses a pair whose
second frame came more than half a period after the first (a stale sample, in real
time only), and numbers the samples by their counter: the sample index ``k`` steps by
the counter's difference modulo 16, by the clock only after a silence long enough for
the counter to have wrapped; a counter not newer than the last one is a duplicate.

:class:`gateway.node.GatewayNode` feeds it the frames as it receives them and
:mod:`gateway.recording` the frames of a log in file order, so a log is rebuilt into
the samples the gateway cycled on. Pure: times are arguments, no bus, no clock.
"""

from __future__ import annotations

from collections.abc import Callable, MutableMapping
from typing import Any, Generic, NamedTuple, Protocol, TypeVar

from .timing import MAX_DELTA_COUNTER

#: Periods an Encoder frame waits for its Pressures frame (in real time): they are sent
#: back to back; in-process threads (the virtual bus) can part them by 0.3 T.
PAIR_WAIT_PERIODS = 0.45
#: Periods of silence after which the 4-bit counter may have wrapped: the clock says
#: how many samples passed (in real time only).
WRAP_PERIODS = 15.5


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
        ``late_samples``, ``duplicate_samples``, ``samples_lost``); the caller's.
    on_event : callable, optional
        Called with ``"late_sample"`` or ``"samples_lost"`` when one happens.

    Attributes
    ----------
    lockstep : bool
        The plant runs in lockstep (it waits for the gateway): no pair is stale and the
        counter alone numbers the samples. Set by the caller when the plant says so.
    k : int
        The last sample's index (-1 before the first).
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
        self._enc: tuple[E, float, Any] | None = None  # waiting for its pressures
        self.pending_since: float | None = None
        self._prs: tuple[P, float, Any] | None = None  # waiting for its encoder
        #: The last good pressures (held in for a Pressures frame that does not come).
        self.last_pressures: P | None = None

    @property
    def waiting(self) -> bool:
        """Whether half a sample waits for its other half."""
        return self._enc is not None or self._prs is not None

    def pressures(self, frame: P, t_s: float, ref: Any = None) -> list[Sample[E, P]]:
        """A fresh Pressures frame received at ``t_s``: the samples it completes."""
        self.last_pressures = frame
        enc = self._enc
        if enc is not None and enc[0].counter == frame.counter:
            self._enc = self.pending_since = None
            return self._pair(enc[0], frame, enc[1], t_s, ref, False)
        if self._prs is not None:
            self.counts["incomplete_samples"] += 1  # its encoder never came
        self._prs = (frame, t_s, ref)
        return []

    def encoder(self, frame: E, t_s: float, ref: Any = None) -> list[Sample[E, P]]:
        """A fresh Encoder frame received at ``t_s``: the samples it completes (one
        still waiting for its pressures is settled first)."""
        out = self.resolve() if self._enc is not None else []
        prs, self._prs = self._prs, None
        if prs is not None and prs[0].counter == frame.counter:
            return out + self._pair(frame, prs[0], prs[1], t_s, ref, False)
        if prs is not None:
            self.counts["incomplete_samples"] += 1
        self._enc, self.pending_since = (frame, t_s, ref), t_s
        return out

    def resolve(self) -> list[Sample[E, P]]:
        """Settle an Encoder frame whose Pressures frame did not come: with the last
        pressures if they are at most ``hold_samples`` old, else dropped."""
        if self._enc is None:
            return []
        enc, t_s, ref = self._enc
        self._enc = self.pending_since = None
        held = self.last_pressures
        age = None if held is None else (enc.counter - held.counter) % 16
        if age is not None and 1 <= age <= self.hold_samples:
            self.counts["held_pressures"] += 1
            return self._number(enc, held, t_s, ref, True)
        self.counts["incomplete_samples"] += 1
        return []

    def took(self, counter: int, t_s: float) -> None:
        """A sample paired and numbered elsewhere (the gateway's compiled pair path, on
        what this takes as the plain case: the next counter, in time): booked as
        :meth:`_number` books it. Its pressures are the caller's to set in
        :attr:`last_pressures` before this is asked to hold them in."""
        self.k += 1
        self.last_counter, self.last_t_s = counter, t_s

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
            step = (enc.counter - self.last_counter) % 16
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
