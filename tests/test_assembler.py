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
