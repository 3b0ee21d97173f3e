"""The wire-time model against arithmetic, and a loop on a bus it does not fit.

    python benchmarks/bench_wire.py [--frames 400] [--json out/wire.json] [--demo-s 5]

1. Frame times: ``--frames`` 8-byte frames (an Encoder frame's bytes, 11-bit ID) sent
   back to back through :class:`plant_emulator.bus.WireTimeBus` on a virtual bus at
   125, 250, 500 and 1000 kbit/s; the wall time from the first send to the last frame
   received, per frame, against the hand-computed ``frame_bits / bitrate`` (the exact
   bits: 47 + 64 before stuffing, plus the stuff bits of those bytes and their CRC).
2. Load: the project DBC's periodic messages at their cycle times, the worst case of
   each frame (135 bits for 8 bytes and an 11-bit ID) over the bitrate, against the
   same sum done by hand here from the DBC's table (3 x 1 kHz, 3 x 100 Hz, 1 x 10 Hz).
3. A loop past 100 %: ``gateway demo --wire-bitrate B`` with B chosen so the DBC's messages
   need 125 % of it (worst case), ``--demo-s`` seconds; the queued frames, the frames
   the full transmit queue refused, the wire's load and the gateway's deadline misses,
   from its ``report.json``. Then the same at 1 Mbit/s (45 %) for comparison.

Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from hydraulic_hil_dbc import DBC_DIR
from hydraulic_hil_dbc.wire import frame_bits, planned_load

ENCODER_DATA = bytes.fromhex("5a1c40420f0000e8")  # an Encoder frame's bytes (any will do)
BITRATES = (125_000, 250_000, 500_000, 1_000_000)


def frame_times(n: int) -> list[dict]:
    from plant_emulator.bus import WireTimeBus

    out = []
    bits = frame_bits(0x101, ENCODER_DATA)
    for bitrate in BITRATES:
        channel = f"bench-wire-{bitrate}"
        wired = WireTimeBus(can.Bus(interface="virtual", channel=channel), bitrate,
                            tx_queue=n)
        peer = can.Bus(interface="virtual", channel=channel)
        try:
            t0 = time.monotonic()
            for _ in range(n):
                wired.send(can.Message(arbitration_id=0x101, data=ENCODER_DATA,
                                       is_extended_id=False))
            for _ in range(n):
                if peer.recv(timeout=5.0) is None:
                    raise RuntimeError("a frame did not come")
            per_frame = (time.monotonic() - t0) / n
        finally:
            wired.shutdown()
            peer.shutdown()
        hand = bits / bitrate
        out.append({"bitrate_bps": bitrate, "bits": bits, "hand_us": 1e6 * hand,
                    "measured_us": 1e6 * per_frame,
                    "error_percent": 100.0 * (per_frame - hand) / hand})
    return out


def loads() -> list[dict]:
    from gateway.check import planned_messages
    from gateway.codec import load_dbc

    msgs = planned_messages(load_dbc(DBC_DIR / "hydraulic_hil.dbc"))
    # by hand: 8-byte frames, 11-bit IDs, 47 + 64 + floor((34 + 64 - 1) / 4) = 135 bits;
    # Encoder, Pressures, ValveCommand at 1 kHz; ValveStatus, GatewayStatus,
    # ParameterEstimate at 100 Hz; PlantTruth at 10 Hz
    hand_bps = 135 * (3 * 1000 + 3 * 100 + 10)
    out = []
    for bitrate in BITRATES:
        plan = planned_load(msgs, bitrate)
        hand = hand_bps / bitrate
        out.append({"bitrate_bps": bitrate, "load_percent": 100.0 * plan.load,
                    "hand_percent": 100.0 * hand, "fits": plan.fits,
                    "error_percent": 100.0 * (plan.load - hand) / hand})
    return out


def demo(bitrate: int, duration_s: float) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        run = subprocess.run([sys.executable, "-m", "gateway", "demo", "--duration",
                              str(duration_s), "--mode", "realtime", "--wire-bitrate",
                              str(bitrate), "--channel",
                              "no-such-can", "--out", tmp], capture_output=True, text=True)
        report = json.loads((Path(tmp) / "report.json").read_text())
    wire, loop = report["bus"]["wire"], report["loop"]
    return {"bitrate_bps": bitrate, "rc": run.returncode,
            "planned_percent": report["bus"]["planned_load"]["load_percent"],
            "carried_percent": wire["load_percent"], "max_pending": wire["max_pending"],
            "queue_full": wire["queue_full"] + wire["queue_full_other"],
            "queue_delay_us": wire["queue_delay_us"],
            "cycles": loop["cycles"], "deadline_misses": loop["deadline_misses"],
            "samples_lost": loop["samples_lost"], "late_samples": loop["late_samples"],
            "safe_state_entries": loop["safe_state_entries"],
            "max_abs_error_rad": report["tracking"]["max_abs_error_rad"],
            "verdict": report["verdict"]["line"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--demo-s", type=float, default=5.0)
    ap.add_argument("--json")
    args = ap.parse_args()
    times = frame_times(args.frames)
    print(f"{'bitrate':>10s} {'bits':>5s} {'hand us':>9s} {'measured us':>12s} {'error':>8s}")
    for r in times:
        print(f"{r['bitrate_bps']:10d} {r['bits']:5d} {r['hand_us']:9.2f} "
              f"{r['measured_us']:12.2f} {r['error_percent']:+7.2f}%")
    load = loads()
    print(f"\n{'bitrate':>10s} {'DBC load':>9s} {'by hand':>8s} {'fits':>5s}")
    for r in load:
        print(f"{r['bitrate_bps']:10d} {r['load_percent']:8.1f}% {r['hand_percent']:7.1f}% "
              f"{'yes' if r['fits'] else 'no':>5s}")
    need_bps = load[0]["load_percent"] / 100.0 * BITRATES[0]
    runs = [demo(round(need_bps / 1.25), args.demo_s), demo(1_000_000, args.demo_s)]
    print(f"\n{'bitrate':>10s} {'planned':>8s} {'carried':>8s} {'queued':>7s} {'refused':>8s} "
          f"{'delay p99 us':>13s} {'misses':>7s} {'lost':>6s} {'max |e| rad':>12s}")
    for r in runs:
        print(f"{r['bitrate_bps']:10d} {r['planned_percent']:7.0f}% "
              f"{r['carried_percent']:7.0f}% {r['max_pending']:7d} {r['queue_full']:8d} "
              f"{r['queue_delay_us']['p99']:13.0f} {r['deadline_misses']:7d} "
              f"{r['samples_lost']:6d} {r['max_abs_error_rad']:12.3e}")
        print(f"{'':10s} verdict: {r['verdict']}")
    doc = {"frame_times": times, "loads": load, "demos": runs}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
