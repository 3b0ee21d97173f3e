"""The sample assembler alone (pure, times as arguments): pairing in either order, held
pressures, stale pairs, duplicates, losses and a wrapped counter."""

from __future__ import annotations

from collections import Counter
from typing import NamedTuple

from gateway.assembler import SampleAssembler

T = 1e-3


class F(NamedTuple):
    counter: int
    name: str = ""


def make(hold: int = 2):
    counts: Counter = Counter()
    events: list[str] = []
    return SampleAssembler(T, hold, counts, events.append), counts, events


def test_pairs_in_either_order_and_numbers_by_the_counter():
    a, counts, _ = make()
    assert a.encoder(F(0, "e0"), 0.0, "p0") == []
    (s0,) = a.pressures(F(0, "p0"), 0.0001, "p1")
    assert (s0.encoder.name, s0.pressures.name, s0.t_s, s0.ref, s0.k, s0.steps, s0.held) == \
        ("e0", "p0", 0.0, "p1", 0, 1, False)
    assert a.pressures(F(1), T) == []
    (s1,) = a.encoder(F(1), T + 0.0001, "p3")
    assert (s1.k, s1.steps, s1.t_s, s1.ref) == (1, 1, T, "p3")  # the first frame's time
    assert a.first_t_s == 0.0 and a.last_counter == 1 and not a.waiting
    assert sum(counts.values()) == 0


def test_a_lost_pressures_frame_holds_the_last_pressures_or_drops_the_sample():
    a, counts, _ = make(hold=1)
    a.encoder(F(0), 0.0)
    a.pressures(F(0, "p0"), 0.0)
    a.encoder(F(1, "e1"), T, "ref1")
    assert a.pending_since == T
    (held,) = a.resolve()  # its pressures never came: one sample old, held
    assert (held.encoder.name, held.pressures.name, held.held, held.ref, held.k) == \
        ("e1", "p0", True, "ref1", 1)
    a.encoder(F(2), 2 * T)
    assert a.encoder(F(3), 3 * T) == []  # settles 2 with pressures two samples old: dropped
    assert counts["held_pressures"] == 1 and counts["incomplete_samples"] == 1


def test_a_pair_parted_by_more_than_half_a_period_is_stale_but_not_in_lockstep():
    a, counts, events = make()
    a.encoder(F(0), 0.0)
    assert a.pressures(F(0), 0.6 * T) == []
    assert counts["late_samples"] == 1 and events == ["late_sample"]
    a.lockstep = True
    a.encoder(F(1), 1.0)
    assert len(a.pressures(F(1), 3.0)) == 1  # the plant waits for the gateway


def test_duplicates_losses_and_a_wrapped_counter():
    a, counts, events = make()

    def sample(c, t):
        a.encoder(F(c), t)
        return a.pressures(F(c), t)

    assert sample(5, 0.0)[0].k == 0
    assert sample(5, T) == []  # not newer: a duplicate
    (s,) = sample(8, 2 * T)  # 6 and 7 lost
    assert (s.k, s.steps) == (3, 3) and counts["samples_lost"] == 2
    assert sample(0, 3 * T) == []  # 8 steps back inside two periods: a duplicate
    (s,) = sample(9, 2 * T + 40 * T)  # 40 periods of silence: the counter wrapped
    assert (s.k, s.steps) == (43, 40)
    assert counts["duplicate_samples"] == 2 and events == ["samples_lost", "samples_lost"]


def test_a_counter_shift_between_the_messages_is_learned_from_frames_sent_together():
    """The Encoder's counter 4 ahead of the Pressures' from sample 1 on (skip_counter on
    it alone): the pairing learns the difference from frames that come back to back,
    on the third such pair, numbers by the Encoder's counter, and ages held pressures
    by the new difference."""
    a, counts, events = make()

    def period(k, ce, cp=None):  # the Encoder frame, then its Pressures frame 20 us on
        out = a.encoder(F(ce, f"e{k}"), k * T)
        return out if cp is None else out + a.pressures(F(cp, f"p{k}"), k * T + 2e-5)

    assert [s.k for s in period(0, 0, 0)] == [0]
    assert period(1, 5, 1) == [] and period(2, 6, 2) == []
    (s,) = period(3, 7, 3)  # the third pair 12 apart: the pairing's from now on
    assert (s.encoder.name, s.pressures.name, s.k, s.steps, s.held) == ("e3", "p3", 7, 7, False)
    assert a.offset == 12 and events == ["pairing_realigned", "samples_lost"]
    assert counts["pairing_realigned"] == 1 and counts["samples_lost"] == 6
    assert counts["incomplete_samples"] == 4  # periods 1 and 2, each frame of them
    assert [s.k for s in period(4, 8, 4)] == [8]
    assert period(5, 9) == []  # its pressures lost: the last ones, one sample old
    (held, s) = period(6, 10, 6)
    assert (held.encoder.name, held.pressures.name, held.held, held.k) == ("e5", "p4", True, 9)
    assert (s.encoder.name, s.pressures.name, s.k, s.held) == ("e6", "p6", 10, False)


def test_lost_frames_are_not_taken_for_a_shift():
    """An Encoder frame lost: its Pressures frame and the next period's Encoder frame are
    a period apart, not a pair sent together, however often it happens."""
    a, counts, _ = make()
    ks = []
    for k in range(40):
        if k % 2 == 0:  # every other Encoder frame lost
            a.pressures(F(k % 16), k * T + 2e-5)
        else:
            a.encoder(F(k % 16), k * T)
            ks += [s.k for s in a.pressures(F(k % 16), k * T + 2e-5)]
    assert ks == list(range(0, 39, 2)) and a.offset == 0  # k from sample 1
    assert counts["pairing_realigned"] == 0 and counts["samples_lost"] == 19
