"""The pairing of Encoder and Pressures frames recovers from every transient (issue 28):
a counter that skipped on one message only, a lost frame, a duplicate, a reordered
frame, at any counter phase, in real time and in lockstep, all in simulated time.

The plant's stream is rebuilt as the emulator sends it (each period an Encoder and a
Pressures frame back to back, each message's alive counter of its own), through the
frame monitor as the node and the log reader take it, and the node's settling of a
half sample (real time: at its health check, 0.52 T; lockstep: half its lockstep
timeout). In lockstep the plant sends its next period once it has the command (a
sample came) or after its own timeout. Each frame names the period it was built for,
so that a sample is checked against the plant, not only against the counters.
"""

from __future__ import annotations

import dataclasses
import random
from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

import pytest

from gateway.assembler import REALIGN_PAIRS, SampleAssembler
from gateway.timing import FRAME_OLD, FRAME_REPEAT, FrameMonitor
from plant_emulator.faults import Fault
from simrig import SimRig

T = 1e-3
HOLD = 2  # [supervision] pressure_hold_samples
ENC, PRS = 0x101, 0x102
RX_DELAY_S, FRAME_GAP_S = 50e-6, 20e-6  # a period's first frame, and the one after it
HEALTH_AT = 0.52  # the node's health check in the period (after its pair wait)
ANSWER_S = 0.3e-3  # lockstep: the gateway's command, then the plant's next period
PLANT_TIMEOUT_S = 1.0  # lockstep: the plant's wait for a command (EmulatorOptions)
GATEWAY_PAIR_WAIT_S = 0.25  # lockstep: half the gateway's lockstep_timeout_s
N = 200
K0 = 100  # where the transient starts
SKIP_AT = 20  # "counters apart": skip_counter on the Encoder here, long before K0
MODES = pytest.mark.parametrize("lockstep", [False, True], ids=["realtime", "lockstep"])


class F(NamedTuple):
    counter: int
    period: int  # the plant's sample this frame was built for


Burst = list[tuple[int, int, int]]  # (frame id, counter before masking, period)


def plain(k: int) -> Burst:
    return [(ENC, k, k), (PRS, k, k)]


def drive(lockstep: bool, burst_of: Callable[[int], Burst], n: int = N, hold: int = HOLD):
    """The samples the assembler makes of ``n`` periods of ``burst_of(k)``, its counts
    and events."""
    counts: Counter = Counter()
    events: list[str] = []
    a = SampleAssembler(T, hold, counts, events.append)
    a.lockstep = lockstep
    monitor = FrameMonitor({ENC: ("Encoder", T), PRS: ("Pressures", T)}, 10)
    out = []
    t = 0.0
    for k in range(n):
        before = len(out)
        if not lockstep:
            t = k * T
        for i, (fid, c, period) in enumerate(burst_of(k)):
            ts = t + RX_DELAY_S + i * FRAME_GAP_S
            if monitor.on_frame(fid, ts, c % 16) in (FRAME_REPEAT, FRAME_OLD):
                continue  # not fresh: the node never acts on it
            f = F(c % 16, period)
            out += a.encoder(f, ts) if fid == ENC else a.pressures(f, ts)
        if not lockstep:
            if a.pending_since is not None and t + HEALTH_AT * T - a.pending_since >= 0.45 * T:
                out += a.resolve()
            continue
        wait = 0.0
        if len(out) == before and a.pending_since is not None:
            wait = GATEWAY_PAIR_WAIT_S  # the node settles the half sample
            out += a.resolve()
        t += wait + (ANSWER_S if len(out) > before else PLANT_TIMEOUT_S)
    return out, counts, events


def shifted(start: int, frames: int, fid: int = ENC) -> Callable[[int], Burst]:
    """``skip_counter`` on one message for ``frames`` frames from period ``start``: its
    counter one more step ahead per frame (the emulator's offset), for good after."""
    def burst(k: int) -> Burst:
        skip = max(0, min(frames, k - start + 1))
        return [(f, c + skip if f == fid else c, p) for f, c, p in plain(k)]
    return burst


def without(burst_of: Callable[[int], Burst], at: int, fid: int) -> Callable[[int], Burst]:
    """One frame of ``fid`` lost at period ``at``."""
    return lambda k: [f for f in burst_of(k) if not (k == at and f[0] == fid)]


def assert_back(samples, since: int, lead: int = 0, n: int = N):
    """From period ``since`` on every sample is complete, of one period's two frames,
    one period after the last, numbered ``lead`` ahead of the plant's sample."""
    after = [s for s in samples if s.encoder.period >= since]
    assert [s.encoder.period for s in after] == list(range(since, n))
    assert all(s.pressures.period == s.encoder.period and not s.held and s.steps == 1
               for s in after)
    assert all(s.k == s.encoder.period + lead for s in after)
    ks = [s.k for s in samples]
    assert ks == sorted(set(ks))  # numbered in order, never twice


def assert_physical(samples):
    """A complete sample is one period's two frames; held pressures are at most HOLD
    periods older (while a skip goes on, the last ones may be the sample's own)."""
    for s in samples:
        age = s.encoder.period - s.pressures.period
        assert (0 <= age <= HOLD) if s.held else age == 0, s


# -- the case: skip_counter on the Encoder, 4 frames once ----------------------

@MODES
def test_skip_counter_on_the_encoder_four_frames_once(lockstep):
    samples, counts, events = drive(lockstep, shifted(K0, 4))
    # The Encoder's counter is 4 ahead of the Pressures' for good: learned from the
    # frames that come back to back, REALIGN_PAIRS periods after the last skip.
    back = K0 + 4 + REALIGN_PAIRS - 1
    assert_back(samples, back, lead=4)  # the sample clock follows the counter (docs)
    assert counts["pairing_realigned"] == 1 and events.count("pairing_realigned") == 1
    # Before it: the samples up to K0 as they were, the 4 skipped counters booked lost.
    assert [s.k for s in samples if s.encoder.period < K0] == list(range(K0))
    assert counts["samples_lost"] == 4 + sum(1 for p in range(K0, back)
                                             if p not in {s.encoder.period for s in samples})
    assert counts["late_samples"] == counts["duplicate_samples"] == 0


@MODES
def test_skip_counter_on_the_pressures_and_a_single_skip(lockstep):
    samples, counts, _ = drive(lockstep, shifted(K0, 4, fid=PRS))
    assert_back(samples, K0 + 4 + REALIGN_PAIRS - 1)  # the Encoder numbers: no lead
    assert_physical(samples)
    samples, counts, _ = drive(lockstep, shifted(K0, 1))
    assert_back(samples, K0 + REALIGN_PAIRS, lead=1)
    assert counts["pairing_realigned"] == 1


@MODES
@pytest.mark.parametrize("fid", [ENC, PRS], ids=["Encoder", "Pressures"])
def test_skip_counter_on_one_message_at_random(lockstep, fid):
    """The test_faults scenario on one message: skips at random for 300 periods."""
    rng = random.Random(3)
    skip = Counter()

    def burst(k):
        if 50 <= k < 350 and rng.random() < 0.1:
            skip[k] = 1
        off = sum(skip.values())
        return [(f, c + off if f == fid else c, p) for f, c, p in plain(k)]
    samples, counts, _ = drive(lockstep, burst, n=400)
    assert sum(skip.values()) > 20
    after = [s for s in samples if s.encoder.period >= 350 + REALIGN_PAIRS]
    assert [s.encoder.period for s in after] == list(range(350 + REALIGN_PAIRS, 400))
    assert all(s.pressures.period == s.encoder.period and not s.held and s.steps == 1
               for s in after)
    assert len({s.k - s.encoder.period for s in after}) == 1  # one period a sample
    assert counts["pairing_realigned"] >= 2


# -- a lost frame, at offset 0 and with the counters apart -----------------------------

@MODES
@pytest.mark.parametrize("base", [0, 5], ids=["counters-together", "counters-apart"])
def test_a_single_lost_encoder_frame(lockstep, base):
    """``base``: the Encoder's counter ``base`` ahead of the Pressures' since a skip long
    before; the pairing has learned it before the loss (held pressures are aged by it)."""
    _, clean, _ = drive(lockstep, shifted(SKIP_AT, base))  # the same without the loss
    samples, counts, _ = drive(lockstep, without(shifted(SKIP_AT, base), K0, ENC))
    assert_physical(samples)
    assert K0 not in {s.encoder.period for s in samples}  # that sample is lost ...
    (s,) = [s for s in samples if s.encoder.period == K0 + 1]
    assert s.steps == 2 and not s.held  # ... booked so, and the next one is whole
    assert_back(samples, K0 + 2, lead=samples[-1].k - (N - 1))
    counts.subtract(clean)
    assert +counts == Counter(samples_lost=1, incomplete_samples=1)  # its pressures
    assert clean["pairing_realigned"] == (base != 0)


@MODES
@pytest.mark.parametrize("base", [0, 5], ids=["counters-together", "counters-apart"])
def test_a_single_lost_pressures_frame(lockstep, base):
    _, clean, _ = drive(lockstep, shifted(SKIP_AT, base))
    samples, counts, _ = drive(lockstep, without(shifted(SKIP_AT, base), K0, PRS))
    assert_physical(samples)
    (s,) = [s for s in samples if s.encoder.period == K0]
    assert s.held and s.pressures.period == K0 - 1  # the last pressures stand in
    assert_back(samples, K0 + 1, lead=samples[-1].k - (N - 1))
    counts.subtract(clean)
    assert +counts == Counter(held_pressures=1)
    assert clean["pairing_realigned"] == (base != 0)


@MODES
@pytest.mark.parametrize("fid", [ENC, PRS], ids=["Encoder", "Pressures"])
@pytest.mark.parametrize("counter", [15, 0], ids=["counter-15", "counter-0"])
@pytest.mark.parametrize("base", [0, 5], ids=["counters-together", "counters-apart"])
def test_a_lost_frame_while_the_counter_wraps(lockstep, fid, counter, base):
    """The frame of the lost message's counter 15 (or 0) lost: across the wrap."""
    at = K0 + (counter - K0 - (base if fid == ENC else 0)) % 16
    assert [c % 16 for f, c, _ in shifted(SKIP_AT, base)(at) if f == fid] == [counter]
    _, clean, _ = drive(lockstep, shifted(SKIP_AT, base))
    samples, counts, _ = drive(lockstep, without(shifted(SKIP_AT, base), at, fid))
    assert_physical(samples)
    settled = [s for s in samples if s.encoder.period >= K0 - 50]  # (after the skip)
    lead = settled[0].k - settled[0].encoder.period
    assert lead == base
    assert all(s.k == s.encoder.period + lead for s in settled)  # numbered across it
    assert_back(samples, at + 2, lead=lead)
    counts.subtract(clean)
    assert +counts == (Counter(samples_lost=1, incomplete_samples=1) if fid == ENC else
                       Counter(held_pressures=1))


@MODES
@pytest.mark.parametrize("fid", [ENC, PRS], ids=["Encoder", "Pressures"])
def test_a_message_late_by_a_period_is_not_taken_for_a_shift(lockstep, fid):
    """``delay``: one message's frames a period late, its counter on time. Its frame
    and the other message's of the next period come together with counters one apart,
    but no counter jumped: nothing pairs (stale), until the delay ends."""
    def burst(k):
        late = [(f, c, p) for f, c, p in plain(k - 1) if f == fid] if K0 < k <= K0 + 50 else []
        return [f for f in plain(k) if not (f[0] == fid and K0 <= k < K0 + 50)] + late
    samples, counts, _ = drive(lockstep, burst)
    assert counts["pairing_realigned"] == 0
    assert_physical(samples)
    assert not [s for s in samples if K0 < s.encoder.period < K0 + 50 and not s.held]
    after = [s for s in samples if s.encoder.period >= K0 + 51]
    assert [s.encoder.period for s in after] == list(range(K0 + 51, N))
    assert all(not s.held and s.steps == 1 for s in after[1:])


# -- duplicates and reordering, and losses at random: no false shift --------------------

TRANSIENTS = {
    "duplicate Encoder": lambda k: plain(k) + [(ENC, k, k)] if k == K0 else plain(k),
    "duplicate Pressures": lambda k: plain(k) + [(PRS, k, k)] if k == K0 else plain(k),
    "reordered Encoder": lambda k: [(PRS, k, k)] if k == K0 else
    plain(k) + [(ENC, K0, K0)] if k == K0 + 1 else plain(k),
    "reordered Pressures": lambda k: [(ENC, k, k)] if k == K0 else
    plain(k) + [(PRS, K0, K0)] if k == K0 + 1 else plain(k),
    "both frames lost": lambda k: [] if k == K0 else plain(k),
    "Pressures first": lambda k: plain(k)[::-1] if k == K0 else plain(k),
}


@MODES
@pytest.mark.parametrize("name", list(TRANSIENTS))
@pytest.mark.parametrize("base", [0, 6], ids=["counters-together", "counters-apart"])
def test_duplicates_and_reordering(lockstep, name, base):
    def burst(k):
        skip = max(0, min(base, k - SKIP_AT + 1))
        return [(f, c + skip if f == ENC else c, p) for f, c, p in TRANSIENTS[name](k)]
    samples, counts, _ = drive(lockstep, burst)
    assert_physical(samples)
    assert_back(samples, K0 + 2, lead=samples[-1].k - (N - 1))
    assert counts["pairing_realigned"] == (base != 0)


@MODES
@pytest.mark.parametrize("seed", range(4))
def test_frames_lost_at_random_never_shift_the_pairing(lockstep, seed):
    rng = random.Random(seed)

    def burst(k):
        return [f for f in plain(k) if rng.random() > 0.2]
    samples, counts, _ = drive(lockstep, burst, n=2000)
    assert counts["pairing_realigned"] == 0
    assert_physical(samples)
    lead = samples[0].k - samples[0].encoder.period
    assert all(s.k == s.encoder.period + lead for s in samples)
    assert len(samples) > 1500


# -- the node, on the virtual bus in simulated time -----------------------------------

@MODES
def test_the_gateway_recovers_from_skip_counter_on_the_encoder(lockstep):
    """The issue's run: ``skip_counter`` on the Encoder, 4 frames once. It counted 976
    incomplete samples, never a complete one again, and gave up after 5 s."""
    rig = SimRig((Fault("skip_counter", "Encoder", 1.0, 1.5, count=4),))
    if lockstep:  # the plant says so in its ValveStatus: the gateway runs in lockstep
        rig.emulator.opt = dataclasses.replace(rig.emulator.opt, mode="lockstep")
    rig.run(1.5)
    report = rig.report()
    rig.close()
    loop = report["loop"]
    assert report["plant_clock"] == ("lockstep" if lockstep else "realtime")
    assert report["error"] is None and loop["safe_state_entries"] == 0
    assert rig.node.samples.offset == 12 and rig.node.counts["pairing_realigned"] == 1
    assert loop["incomplete_samples"] <= 2 * (4 + REALIGN_PAIRS)
    assert set(rig.modes(0.5, 1.5)) == {"run"}
    assert rig.node.samples.k == rig.periods[-1].k + 4  # the counter's 4 skips
    # Every period after it has its command, computed from that period's sample.
    enc = rig.emulator.faults.counters[rig.codec.encoder.frame_id]
    assert rig.periods[-1].commands[-1][2] == enc
    assert all(len(p.commands) == 1 for p in rig.periods if p.k * T >= 1.01)
