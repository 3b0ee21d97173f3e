"""The benchmark suite: where a cycle's time goes, beside the peers, as JSON and a table.

    python benchmarks/suite.py [--quick] [--json out/bench.json] [--only NAME[,NAME]]

Every micro figure is the median and p99 of many single calls after a warm-up, timed
with ``time.perf_counter_ns``; each comes with its peer measured in the same run, and
the ratio (peer / ours) holds on a noisy machine where the absolute figures do not.

- ``cycle``: the gateway's whole cycle without I/O: an Encoder and a Pressures frame
  (recorded from a real run) handed to ``GatewayNode.on_message``: decode and check,
  plausibility, observer, DIARC with the estimator, encode the command with counter and
  CRC, hand it to a bus whose ``send`` does nothing (what a real bus's send costs is
  ``io``'s), then the trace and, on one sample in five, a diagnostic frame
  (GatewayStatus or ParameterEstimate); ``to_command``: the same samples up to the
  command handed to the bus. The steady samples run in the compiled sample kernel
  (``gateway.kernel``) from their two frames' bytes to the command's (``kernel_pairs``);
  beside it, in turns on the same samples, the same cycle all on the Python path, which
  gives the same bytes.
- ``io``: python-can's own cost per frame, the rest of a cycle: ``send`` and ``recv``
  of one 8-byte frame between two buses of one channel, on the virtual bus, on
  udp_multicast (in a network namespace of its own) and on SocketCAN's vcan0 where
  the kernel has it; and the ``can.Message`` the node builds for each frame it sends.
- ``decode`` / ``encode``: the gateway's codec against cantools' own
  ``Database.decode_message`` / ``encode_message`` by name (plus the CRC the gateway adds).
- ``estimator``: ``Estimator.update`` (compiled step) against the same update written
  as straightforward numpy (``regression_step_numpy``).
- ``controller``: ``Diarc.step`` (estimator included) and the control law alone.
- ``plant_step``: the emulator's plant over one 1 ms period (all RK4 sub-steps) and its
  frame encoding, against cantools' encode.
- ``simulate``: a 20 s closed-loop simulation, wall time and real-time factor.
- ``loop_virtual``: the realtime loop on the in-process virtual bus at 1 kHz and 2 kHz,
  on one CPU as ``gateway demo`` runs it (and at 2 kHz on all CPUs, ``_all_cpus``):
  latency as the valve sees it (its Encoder frame sent -> the command naming that
  sample received, measured by the emulator) and deadline misses (answers later than a
  period, or none), beside the gateway's own rx -> tx view.
- ``loop_udp``: the same between two processes over python-can's udp_multicast, inside
  a network namespace the benchmark makes (``unshare``), so no multicast leaves it;
  once as ``gateway run`` does by default, once with ``--busy-poll``.
- ``floor``: the loops' peer, the machine itself: a process doing nothing but wake at
  absolute 1 ms (``floor_1khz``) or 0.5 ms (``floor_2khz``) deadlines, and how often it
  wakes more than 0.8 period late.
- ``periodic``: the emulator's absolute-deadline sender against python-can's
  ``send_periodic`` (thread based): jitter of the frames' arrival.
- ``analyze``: log analysis throughput (frames/s) on a recorded run.

``--load N`` runs another plan: the two-process loop (``loop_udp``, 1 kHz) beside N
CPU-bound processes at normal priority (and, with ``--flood HZ``, a third node sending
frames of unknown IDs at that rate), once by default, once with ``--realtime`` on both
processes, once with ``--realtime --busy-poll`` (downgraded on a machine without an
isolated core), once with ``--realtime --wake-early 300`` on both (asleep until 300 us
before their frames are due, polling from then), once with ``--realtime --python-cycle``
(every sample on the Python cycle: what the compiled kernel buys), once with
``--realtime`` and each process on a CPU of its own (``--cpu``: the gateway on 1, the
emulator on 0), each beside the machine's floor under the same load (the 1 ms sleeper,
at normal priority and under SCHED_FIFO); ``--cases`` picks some of them. ``--runs N``
runs the plan N times over and gives each case's median and worst over the runs
(misses, latency p99, the emulator's late periods, the host's steal) beside each run's
table: on a shared host one run says little.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from simrig import SimRig  # noqa: E402

from gateway.actuator import Actuator  # noqa: E402
from gateway.codec import GatewayCodec, load_dbc  # noqa: E402
from gateway.config import load_config  # noqa: E402
from gateway.controller import Diarc, StateEstimate  # noqa: E402
from gateway.estimator import Estimator  # noqa: E402
from gateway.node import GatewayNode, GatewayOptions  # noqa: E402
from gateway.trajectory import PointToPoint  # noqa: E402
from hydraulic_hil_dbc import realtime  # noqa: E402


def machine() -> dict:
    return {"python": platform.python_version(), "machine": platform.machine(),
            "processor": platform.processor() or _cpu_model(), "cpus": os.cpu_count(),
            "system": f"{platform.system()} {platform.release()}"}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


def timeit(fn, reps: int, warmup: int = 200) -> dict:
    """Median and p99 (us) of ``reps`` single calls of ``fn(i)``."""
    for i in range(warmup):
        fn(i)
    out = np.empty(reps)
    clock = time.perf_counter_ns
    for i in range(reps):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return {"median_us": float(np.median(out)) / 1e3,
            "p99_us": float(np.percentile(out, 99)) / 1e3, "reps": reps}


def pair(ours: dict, peer: dict) -> dict:
    return {"ours": ours, "peer": peer, "ratio": peer["median_us"] / ours["median_us"]}


def _recorded_frames(seconds: float = 3.0) -> list[can.Message]:
    """Frames of a short run, both nodes in simulated time (what a bus would carry)."""
    msgs: list[can.Message] = []

    class Keep(can.Listener):
        def on_message_received(self, msg):
            msgs.append(msg)

    rig = SimRig(traffic_log=Keep())
    rig.run(seconds)
    rig.close()
    return msgs


class NullBus(can.BusABC):
    """A bus whose ``send`` does nothing and whose ``recv`` finds nothing: the cycle
    without python-can's I/O (``bench_io`` measures that). ``first_send_ns``: when
    ``send`` was first called since it was last set to None (``perf_counter_ns``)."""

    def __init__(self) -> None:
        super().__init__(channel="null")
        self.channel_info = "null"
        self.first_send_ns: int | None = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.first_send_ns is None:
            self.first_send_ns = time.perf_counter_ns()

    def _recv_internal(self, timeout: float | None):
        return None, False


def bench_cycle(reps: int, warmup: int = 2000, block: int = 500) -> dict:
    """The node's cycle on a recorded run as long as the repetitions: every sample is a
    fresh, plausible one in control (a recording replayed from its start again would
    jump and put the node in its safe state, a cheaper path). Two nodes take the same
    samples in turns of ``block``: one as ``gateway run`` does (the steady samples
    through the compiled kernel, the frames through the codec's compiled reader and
    writer), one all on the Python path (``python``), so that both see the same
    machine: on this VM the same figure moved by 1.5x from one minute to the next."""
    seconds = (reps + warmup) * 1e-3 + 0.5
    frames = [m for m in _recorded_frames(seconds) if m.arbitration_id in (0x101, 0x102)]
    pairs = [(frames[i], frames[i + 1]) for i in range(0, len(frames) - 1, 2)]
    now = [0.0]
    nodes = [GatewayNode(NullBus(), GatewayCodec(load_dbc(), compiled=compiled), load_config(),
                         GatewayOptions(duration_s=1e9, compiled_cycle=compiled),
                         clock=lambda: now[0]) for compiled in (True, False)]
    times = [np.empty(reps), np.empty(reps)]
    to_command = [np.empty(reps), np.empty(reps)]
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()  # as GatewayNode.run has it: collected between cycles, not inside one
    for start in range(0, warmup + reps, block):
        gc.collect(0)
        for node, out, cmd in zip(nodes, times, to_command):
            bus = node.bus
            for i in range(start, min(start + block, warmup + reps)):
                enc, prs = pairs[i]
                now[0] = enc.timestamp
                bus.first_send_ns = None
                t0 = clock()
                node.on_message(enc)
                node.on_message(prs)
                t1 = clock()
                if i >= warmup:
                    out[i - warmup] = t1 - t0
                    cmd[i - warmup] = (bus.first_send_ns or t1) - t0
    gc.enable()
    res = {}
    for node, out, cmd, key in zip(nodes, times, to_command, ("ours", "python")):
        res[key] = {"median_us": float(np.median(out)) / 1e3,
                    "p99_us": float(np.percentile(out, 99)) / 1e3, "reps": reps,
                    "to_command": {"median_us": float(np.median(cmd)) / 1e3,
                                   "p99_us": float(np.percentile(cmd, 99)) / 1e3},
                    "cycles": node.stats.cycles,
                    "kernel_cycles": node.kernel.cycles if node.kernel is not None else 0,
                    "kernel_pairs": node.kernel.pairs if node.kernel is not None else 0,
                    "implausible_samples": sum(v for k, v in node.counts.items()
                                               if k.startswith("implausible_")),
                    "safe_entries": node.supervisor.safe_entries}
        node.bus.shutdown()
    return {**res["ours"], "python": res["python"],
            "ratio": res["python"]["median_us"] / res["ours"]["median_us"]}


_IO_CHILD = """
import json, sys, time
import can
import numpy as np
reps, setups = int(sys.argv[1]), json.loads(sys.argv[2])
out = {}
for name, kwargs in setups.items():
    try:
        tx, rx = can.Bus(**kwargs), can.Bus(**kwargs)
    except Exception as exc:  # no such interface here: say why
        out[name] = {"error": f"{type(exc).__name__}: {exc}"}
        continue
    msg = can.Message(arbitration_id=0x101, data=bytes(range(8)), is_extended_id=False)
    send, recv, clock = np.empty(reps), np.empty(reps), time.perf_counter_ns
    for i in range(reps + 200):
        t0 = clock()
        tx.send(msg)
        t1 = clock()
        while rx.recv(timeout=0) is None:  # python-can's own path, not the wait
            t1 = clock()
        t2 = clock()
        if i >= 200:
            send[i - 200], recv[i - 200] = t1 - t0, t2 - t1
    tx.shutdown()
    rx.shutdown()
    out[name] = {k: {"median_us": float(np.median(v)) / 1e3,
                     "p99_us": float(np.percentile(v, 99)) / 1e3}
                 for k, v in (("send", send), ("recv", recv))}
print(json.dumps(out))
"""


def bench_io(reps: int) -> dict:
    """python-can's cost per frame, ``send`` and ``recv`` (the second timed from the
    first poll that found the frame, so not the wait for it), in a network namespace
    of its own (``unshare --net``: no multicast leaves it): the virtual bus,
    udp_multicast, and SocketCAN's vcan0 where the kernel has CAN."""
    message = timeit(lambda i: can.Message(arbitration_id=0x080, data=b"12345678",
                                           is_extended_id=False, is_rx=False, channel=None),
                     reps)
    setups = {"virtual": {"interface": "virtual", "channel": "io"},
              "udp_multicast": {"interface": "udp_multicast", "channel": "239.74.163.9"},
              "socketcan_vcan0": {"interface": "socketcan", "channel": "vcan0"}}
    script = ("ip link set lo up && ip link set lo multicast on && "
              "ip route add 224.0.0.0/4 dev lo && "
              "{ ip link add dev vcan0 type vcan 2>/dev/null && ip link set vcan0 up || true; } "
              '&& exec "$0" -c "$1" "$2" "$3"')
    run = subprocess.run(["unshare", "--net", "sh", "-c", script, sys.executable, _IO_CHILD,
                          str(min(reps, 20000)), json.dumps(setups)],
                         capture_output=True, text=True, timeout=600)
    if run.returncode != 0:
        return {"error": (run.stderr.strip().splitlines() or ["failed"])[-1],
                "can_message": message}
    return {**json.loads(run.stdout), "can_message": message}


def bench_codec(reps: int) -> dict:
    db = load_dbc()
    codec = GatewayCodec(db)
    frames = _recorded_frames(0.5)
    enc = next(bytes(m.data) for m in frames if m.arbitration_id == 0x101)
    prs = next(bytes(m.data) for m in frames if m.arbitration_id == 0x102)
    decode = timeit(lambda i: (codec.decode(0x101, enc), codec.decode(0x102, prs)), reps)
    peer_decode = timeit(lambda i: (db.decode_message("Encoder", enc),
                                    db.decode_message("Pressures", prs)), reps)
    encode = timeit(lambda i: codec.encode_command(i & 15, 1, 1.234, i & 15), reps)
    values = {"ValveCommand_CRC": 0, "ValveCommand_Counter": 3, "CommandMode": 1, "Command": 1.234, "SourceCounter": 3}
    peer_encode = timeit(lambda i: db.encode_message("ValveCommand", values), reps)
    return {"decode_encoder_and_pressures": pair(decode, peer_decode),
            "encode_command": pair(encode, peer_encode)}


def _state_sequence(n: int = 4000):
    """Samples of a simulated run: (reference, state, command) per period."""
    from plant_emulator.sensors import make_plant

    from gateway.measurement import Measurement, StateObserver
    cfg = load_config()
    plant = make_plant("dbc", 0)
    ctrl = Diarc(cfg, Actuator(cfg.actuator))
    obs = StateObserver(cfg.observer.bandwidth_hz, 1e-3)
    traj = PointToPoint(cfg.trajectory)
    seq, acc = [], 0.0
    for k in range(n):
        r = plant.read()
        x = obs.update(Measurement(k * 1e-3, r.angle_rad, r.velocity_rad_s, r.pressure_a_pa,
                                   r.pressure_b_pa), acc)
        ref = traj.at(k * 1e-3)
        out = ctrl.step(ref, x)
        acc = out.model_accel_rad_s2
        seq.append((ref, x, out.command_v))
        plant.advance(out.command_v, 1e-3)
    return cfg, seq


def bench_controller(reps: int) -> dict:
    cfg, seq = _state_sequence()
    act = Actuator(cfg.actuator)
    n = len(seq)
    ctrl = Diarc(cfg, act)
    step = timeit(lambda i: ctrl.step(seq[i % n][0], seq[i % n][1]), reps)
    law = ctrl.law
    theta = np.array(cfg.estimator.theta_initial, dtype=float)
    compute = timeit(lambda i: law.compute(seq[i % n][0], seq[i % n][1], theta, 0.0, 0.0), reps)
    out = {"diarc_step": step, "control_law": compute}
    for compiled, key in ((True, "ours"), (False, "peer")):
        est = Estimator(cfg.estimator, act, 1e-3, compiled=compiled)

        def upd(i: int, est=est) -> None:
            x: StateEstimate = seq[i % n][1]
            est.update(x.angle_rad, x.velocity_rad_s, x.pressure_a_pa, x.pressure_b_pa,
                       seq[i % n - 1][2])
        out.setdefault("estimator_update", {})[key] = timeit(upd, reps)
    e = out["estimator_update"]
    e["ratio"] = e["peer"]["median_us"] / e["ours"]["median_us"]
    e["peer_is"] = "the same update in straightforward numpy (regression_step_numpy)"
    return out


def bench_plant(reps: int) -> dict:
    from plant_emulator.codec import PlantCodec
    from plant_emulator.codec import load_dbc as plant_dbc
    from plant_emulator.sensors import make_plant

    plant = make_plant("dbc", 0)
    step = timeit(lambda i: plant.advance(0.5 if (i // 500) % 2 else -0.5, 1e-3), reps)
    db = plant_dbc()
    codec = PlantCodec(db)
    r = plant.read()
    frames = timeit(lambda i: (codec.encode_encoder(i & 15, r.angle_rad, r.velocity_rad_s),
                               codec.encode_pressures(i & 15, r.pressure_a_pa,
                                                      r.pressure_b_pa, 7.0e6)), reps)
    values = {"Encoder_CRC": 0, "Encoder_Counter": 1, "VelocityValid": 1, "Angle": r.angle_rad,
              "Velocity": r.velocity_rad_s}
    pvalues = {"Pressures_CRC": 0, "Pressures_Counter": 1, "PressureA": r.pressure_a_pa,
               "PressureB": r.pressure_b_pa, "PressureSupply": 7.0e6}
    peer = timeit(lambda i: (db.encode_message("Encoder", values),
                             db.encode_message("Pressures", pvalues)), reps)
    return {"plant_period_1ms": step, "sensor_frames_encode": pair(frames, peer)}


def bench_simulate() -> dict:
    from plant_emulator.sensors import make_plant

    from gateway.simulate import simulate
    simulate(load_config(), "diarc", make_plant("ideal", 0), 1.0)  # compile, caches
    walls = []
    for _ in range(3):
        res = simulate(load_config(), "diarc", make_plant("ideal", 0), 20.0)
        walls.append(res.wall_time_s)
    wall = statistics.median(walls)
    return {"duration_s": 20.0, "wall_s_median_of_3": wall, "real_time_factor": 20.0 / wall}


def bench_analyze() -> dict:
    from gateway.analysis import analyze_log

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.blf"
        with can.Logger(str(path)) as log:
            rig = SimRig(traffic_log=log)
            rig.run(20.0)
            rig.close()
        start = time.perf_counter()
        res = analyze_log(str(path))
        wall = time.perf_counter() - start
    return {"frames": res.frames, "wall_s": wall, "frames_per_s": res.frames / wall}


def _loop_figures(report: dict, round_trip: dict, plant: dict | None = None) -> dict:
    """The loop's figures: ``latency_us`` and ``miss_percent`` as the valve sees them
    (its Encoder frame sent -> the first command naming that sample received, from the
    emulator's ``round_trip_us``; a miss is an answer later than one period or none),
    beside the gateway's own view (sensor frame received -> command sent)."""
    loop = report["loop"]
    samples = round_trip["answered"] + round_trip["unanswered"]
    missed = round_trip["late"] + round_trip["unanswered"]
    return {"samples": samples, "latency_us": {k: round_trip[k] for k in ("p50", "p99", "max")},
            "misses": missed, "miss_percent": 100.0 * missed / max(samples, 1),
            "gateway": {"cycles": loop["cycles"], "latency_us": loop["latency_us"],
                        "compute_us": loop["compute_us"], "period_us": loop["period_us"],
                        "deadline_misses": loop["deadline_misses"]},
            "safe_state_entries": loop["safe_state_entries"],
            "max_abs_error_rad": report["tracking"]["max_abs_error_rad"],
            "samples_read_late": loop.get("samples_read_late"),
            "read_delay_us": loop.get("read_delay_us"),
            "error": report.get("error"),
            "verdict": (report.get("verdict") or {}).get("line"),
            "realtime": report.get("realtime"),
            "plant": None if plant is None else {"own_timing": plant.get("own_timing"),
                                                 "realtime": plant.get("realtime")}}


def bench_floor(duration_s: float, period_s: float = 1e-3, priority: int | None = None) -> dict:
    """The machine's own floor, the loops' peer: a process that does nothing but wait for
    absolute 1 ms deadlines (as the emulator's clock does). Its wake-up overshoot, and
    the share of periods it woke more than 0.8 period late: a loop whose own work takes
    the other 0.2 would miss its deadline in those. ``priority``: under SCHED_FIFO."""
    code = f"""
import json, time
from hydraulic_hil_dbc import realtime
realtime.apply(realtime.RealtimeRequest(priority={priority!r}))
T, n = {period_s!r}, int({duration_s!r} / {period_s!r})
late = []
t = time.perf_counter()
for _ in range(n):
    t += T
    d = t - time.perf_counter()
    if d > 0:
        time.sleep(d)
    late.append(time.perf_counter() - t)
late.sort()
print(json.dumps({{"periods": n, "p50_us": late[n // 2] * 1e6,
                  "p99_us": late[int(n * 0.99)] * 1e6, "max_us": late[-1] * 1e6,
                  "over_0.8_period_percent": 100.0 * sum(x > 0.8 * T for x in late) / n}}))
"""
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=duration_s * 3 + 60)
    return json.loads(run.stdout) if run.returncode == 0 else {"error": run.stderr[-200:]}


def bench_loop_virtual(duration_s: float, dbc: str | None, *args: str) -> dict:
    """Both nodes in one process (separate threads), realtime, on the virtual bus, at the
    rate of ``dbc``, on one CPU as ``gateway demo`` runs them (``"--all-cpus"`` in
    ``args``: where the kernel puts them); run as a child process so that nothing else
    shares its interpreter."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "loop.json"
        cmd = [sys.executable, str(ROOT / "benchmarks" / "bench_loop.py"), "--duration",
               str(duration_s), "--sensing", "dbc", "--json", str(out), *args]
        if dbc:
            cmd += ["--dbc", dbc]
        run = subprocess.run(cmd, capture_output=True, text=True, timeout=duration_s * 5 + 120)
        if run.returncode:
            return {"error": (run.stderr.strip().splitlines() or ["failed"])[-1]}
        doc = json.loads(out.read_text())
        return _loop_figures(doc["report"], doc["round_trip_us"])


def bench_periodic(duration_s: float) -> dict:
    """Arrival jitter of the 1 ms Encoder frame: the emulator's own realtime sender
    (absolute deadlines, waiting in ``recv``) against python-can's thread-based
    ``send_periodic`` of the same frame; both on the virtual bus, one receiver thread
    time-stamping arrivals."""
    from plant_emulator.node import start_in_thread

    results = {}
    for key in ("ours", "peer"):
        channel = f"periodic-{key}-{os.getpid()}"
        tx = can.Bus(interface="virtual", channel=channel)
        rx = can.Bus(interface="virtual", channel=channel)
        stamps: list[float] = []
        stop = threading.Event()

        def receive() -> None:
            while not stop.is_set():
                m = rx.recv(timeout=0.05)
                if m is not None and m.arbitration_id == 0x101:
                    stamps.append(time.perf_counter())
        reader = threading.Thread(target=receive, daemon=True)
        reader.start()
        if key == "peer":
            task = tx.send_periodic(can.Message(arbitration_id=0x101, data=bytes(8),
                                                is_extended_id=False), 1e-3)
            time.sleep(duration_s)
            task.stop()
        else:
            thread, plant_stop, _ = start_in_thread(tx, mode="realtime", duration_s=duration_s)
            thread.join(timeout=duration_s + 30)
        stop.set()
        reader.join()
        tx.shutdown()
        rx.shutdown()
        d = np.abs(np.diff(np.array(stamps)) * 1e6 - 1000.0)
        results[key] = {"frames": len(stamps), "jitter_p50_us": float(np.median(d)),
                        "jitter_p99_us": float(np.percentile(d, 99)),
                        "jitter_max_us": float(d.max())}
    results["ratio_p99"] = results["peer"]["jitter_p99_us"] / results["ours"]["jitter_p99_us"]
    return results


#: Issues 6's and 15's figures: (label, result key, path into it, limit).
TARGETS = [
    ("cycle median (us)", "cycle", ("median_us",), 40.0),
    ("cycle p99 (us)", "cycle", ("p99_us",), 100.0),
    ("plant 1 ms period median (us)", "plant", ("plant_period_1ms", "median_us"), 40.0),
    ("20 s simulation wall (s)", "simulate", ("wall_s_median_of_3",), 1.0),
    ("virtual 1 kHz latency p50 (us)", "loop_virtual_1khz", ("latency_us", "p50"), 150.0),
    ("virtual 1 kHz latency p99 (us)", "loop_virtual_1khz", ("latency_us", "p99"), 400.0),
    ("virtual 1 kHz misses (%)", "loop_virtual_1khz", ("miss_percent",), 0.1),
    ("virtual 2 kHz misses (%)", "loop_virtual_2khz", ("miss_percent",), 1.0),
    ("udp 1 kHz latency p50 (us)", "loop_udp_1khz", ("latency_us", "p50"), 200.0),
    ("udp 1 kHz latency p99 (us)", "loop_udp_1khz", ("latency_us", "p99"), 600.0),
    ("udp 1 kHz misses (%)", "loop_udp_1khz", ("miss_percent",), 0.1),
    ("udp 1 kHz --busy-poll latency p50 (us)", "loop_udp_1khz_busy_poll", ("latency_us", "p50"),
     200.0),
    ("udp 1 kHz --busy-poll latency p99 (us)", "loop_udp_1khz_busy_poll", ("latency_us", "p99"),
     600.0),
    ("udp 1 kHz --busy-poll misses (%)", "loop_udp_1khz_busy_poll", ("miss_percent",), 0.1),
    # Issue 15's: the cycle close to its compiled cost, the loops at the machine's floor.
    # The cycle as the issue states it, from the sensor frames' bytes to the command's
    # (handed to the bus), and the sample's whole work: with the diagnostic frames that
    # follow the command on one sample in five.
    ("cycle median, issue 15: frames -> command (us)", "cycle", ("to_command", "median_us"),
     10.0),
    ("cycle p99, issue 15: frames -> command (us)", "cycle", ("to_command", "p99_us"), 25.0),
    ("cycle median, issue 15: with the diagnostic frames (us)", "cycle", ("median_us",), 10.0),
    ("cycle p99, issue 15: with the diagnostic frames (us)", "cycle", ("p99_us",), 25.0),
    ("udp 1 kHz misses, issue 15 (%)", "loop_udp_1khz", ("miss_percent",), 0.25),
    ("virtual 2 kHz misses, issue 15 (%)", "loop_virtual_2khz", ("miss_percent",), 0.5),
]


def verdicts(results: dict) -> list[dict]:
    """Each target figure measured in this run, against its limit."""
    out = []
    for label, key, path, limit in TARGETS:
        value = results.get(key)
        for p in path:
            value = value.get(p) if isinstance(value, dict) else None
        if value is not None:
            out.append({"figure": label, "measured": value, "limit": limit,
                        "met": value <= limit})
    return out


def table(doc: dict) -> str:
    rows = [("figure", "ours", "peer", "peer/ours")]

    def us(d):
        return f"{d['median_us']:.1f} / {d['p99_us']:.1f} us"

    r = doc["results"]
    if "cycle" in r:
        c = r["cycle"]
        rows.append(("gateway cycle without I/O (median / p99)", us(c),
                     us(c["python"]) + " all Python", f"{c['ratio']:.1f}x"))
        rows.append(("  of it: sensor frames -> command handed to the bus", us(c["to_command"]),
                     us(c["python"]["to_command"]) + " all Python",
                     f"{c['python']['to_command']['median_us'] / c['to_command']['median_us']:.1f}x"))
    if "io" in r:
        for name, v in r["io"].items():
            if name == "can_message":
                rows.append(("python-can: can.Message for one frame sent", us(v), "", ""))
            elif "error" in v:
                rows.append((f"python-can {name}", v["error"][:60], "", ""))
            else:
                rows.append((f"python-can {name}: send / recv one frame (median)",
                             f"{v['send']['median_us']:.1f} / {v['recv']['median_us']:.1f} us",
                             "", ""))
    if "codec" in r:
        for k, v in r["codec"].items():
            rows.append((k, us(v["ours"]), us(v["peer"]) + " cantools", f"{v['ratio']:.1f}x"))
    if "controller" in r:
        c = r["controller"]
        rows.append(("DIARC step (estimator included)", us(c["diarc_step"]), "", ""))
        rows.append(("control law alone", us(c["control_law"]), "", ""))
        e = c["estimator_update"]
        rows.append(("estimator update", us(e["ours"]), us(e["peer"]) + " numpy",
                     f"{e['ratio']:.1f}x"))
    if "plant" in r:
        p = r["plant"]
        rows.append(("plant: one 1 ms period (RK4 sub-steps)", us(p["plant_period_1ms"]), "",
                     ""))
        f = p["sensor_frames_encode"]
        rows.append(("plant: Encoder + Pressures frames", us(f["ours"]),
                     us(f["peer"]) + " cantools", f"{f['ratio']:.1f}x"))
    if "simulate" in r:
        s = r["simulate"]
        rows.append(("20 s closed-loop simulation", f"{s['wall_s_median_of_3']:.2f} s wall, "
                     f"{s['real_time_factor']:.0f}x real time", "", ""))
    floors = {rate: r.get(f"floor_{rate}", {}) for rate in ("1khz", "2khz")}
    sleeps = {"1khz": "1 ms", "2khz": "0.5 ms"}
    for key in ("loop_virtual_1khz", "loop_virtual_2khz", "loop_virtual_2khz_all_cpus",
                "loop_udp_1khz", "loop_udp_1khz_busy_poll"):
        if key in r and "latency_us" in r[key]:
            lp, gw = r[key], r[key]["gateway"]
            peer = ratio = ""
            floor = floors["2khz" if "2khz" in key else "1khz"]
            if "over_0.8_period_percent" in floor:
                f = floor["over_0.8_period_percent"]
                peer = f"{f:.3f} % idle loop woke > 0.8 period late"
                ratio = f"{f / lp['miss_percent']:.1f}x" if lp["miss_percent"] else "inf"
            rows.append((key.replace("_", " "), f"latency {lp['latency_us']['p50']:.0f} / "
                         f"{lp['latency_us']['p99']:.0f} us, misses {lp['miss_percent']:.3f} %"
                         f" of {lp['samples']} (gateway rx->tx {gw['latency_us']['p50']:.0f} / "
                         f"{gw['latency_us']['p99']:.0f} us)", peer, ratio))
        elif key in r:
            rows.append((key.replace("_", " "), r[key].get("error", "?"), "", ""))
    for rate, floor in floors.items():
        if "p50_us" in floor:
            rows.append((f"machine floor: idle {sleeps[rate]} sleeper overshoot "
                         "(p50 / p99 / max)", f"{floor['p50_us']:.0f} / {floor['p99_us']:.0f}"
                         f" / {floor['max_us']:.0f} us", "", ""))
    if "periodic" in r:
        p = r["periodic"]
        rows.append(("1 ms sender jitter (p50 / p99)",
                     f"{p['ours']['jitter_p50_us']:.0f} / {p['ours']['jitter_p99_us']:.0f} us",
                     f"{p['peer']['jitter_p50_us']:.0f} / {p['peer']['jitter_p99_us']:.0f} us "
                     "send_periodic", f"{p['ratio_p99']:.1f}x"))
    if "analyze" in r:
        a = r["analyze"]
        rows.append(("log analysis", f"{a['frames_per_s']:.0f} frames/s", "", ""))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, short loops")
    ap.add_argument("--json", help="write the JSON document to this file")
    ap.add_argument("--only", help="comma-separated subset of the figures")
    ap.add_argument("--load", type=int, metavar="N", default=None,
                    help="the load plan instead: the two-process loop beside N CPU hogs")
    ap.add_argument("--flood", type=float, metavar="HZ", default=0.0,
                    help="with --load: a third node floods the bus at this many frames/s")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="seconds per loop (default 60; --quick 5)")
    ap.add_argument("--runs", type=int, default=1, metavar="N",
                    help="with --load: the plan N times over; each case's median and "
                         "worst over the runs beside the runs (default 1)")
    ap.add_argument("--cases", metavar="NAMES",
                    help="with --load: comma-separated setups of the plan (default all: "
                         f"{','.join(LOAD_CASES)})")
    args = ap.parse_args()
    reps = 5000 if args.quick else 30000
    loop_s = args.duration or (5.0 if args.quick else 60.0)
    if args.load is not None:
        if args.runs < 1:
            ap.error(f"--runs must be 1 or more, got {args.runs}")
        cases = tuple(args.cases.split(",")) if args.cases else tuple(LOAD_CASES)
        if unknown := [c for c in cases if c not in LOAD_CASES]:
            ap.error(f"unknown --cases {','.join(unknown)}; the plan's: {','.join(LOAD_CASES)}")
        doc = {"machine": machine(), "when": time.strftime("%Y-%m-%d %H:%M:%S"),
               "duration_s": loop_s, "runs": []}
        for run in range(args.runs):
            print(f"  load plan, run {run + 1} of {args.runs} ...", file=sys.stderr, flush=True)
            doc["runs"].append({"when": time.strftime("%Y-%m-%d %H:%M:%S"),
                                "results": bench_load(loop_s, args.load, args.flood, cases)})
        doc["results"] = doc["runs"][-1]["results"]
        doc["over_runs"] = over_runs([r["results"] for r in doc["runs"]])
        for j, r in enumerate(doc["runs"]):
            print(f"run {j + 1} ({r['when']}):")
            print(load_table(r))
        if args.runs > 1:
            print(f"over the {args.runs} runs:")
            print(over_runs_table(doc["over_runs"]))
        _write(doc, args.json)
        return
    only = set(args.only.split(",")) if args.only else None
    plan = {
        "cycle": lambda: bench_cycle(reps),
        "io": lambda: bench_io(reps),
        "codec": lambda: bench_codec(reps),
        "controller": lambda: bench_controller(reps),
        "plant": lambda: bench_plant(reps),
        "simulate": bench_simulate,
        "analyze": bench_analyze,
        "periodic": lambda: bench_periodic(2.0 if args.quick else 10.0),
        "loop_virtual_1khz": lambda: bench_loop_virtual(loop_s, None),
        "loop_virtual_2khz": lambda: bench_loop_virtual(
            loop_s, str(ROOT / "dbc" / "hydraulic_hil_2khz.dbc")),
        "loop_virtual_2khz_all_cpus": lambda: bench_loop_virtual(
            loop_s, str(ROOT / "dbc" / "hydraulic_hil_2khz.dbc"), "--all-cpus"),
        "loop_udp_1khz": lambda: bench_loop_udp(loop_s),
        "loop_udp_1khz_busy_poll": lambda: bench_loop_udp(loop_s, "--busy-poll"),
        "floor_1khz": lambda: bench_floor(loop_s),
        "floor_2khz": lambda: bench_floor(loop_s, 5e-4),
    }
    doc = {"machine": machine(), "when": time.strftime("%Y-%m-%d %H:%M:%S"), "results": {}}
    for name, fn in plan.items():
        if only is not None and name not in only:
            continue
        print(f"  {name} ...", file=sys.stderr, flush=True)
        doc["results"][name] = fn()
    doc["targets"] = verdicts(doc["results"])
    print(table(doc))
    for v in doc["targets"]:
        print(f"  {'met   ' if v['met'] else 'NOT met'}  {v['figure']}: {v['measured']:.3g} "
              f"(limit {v['limit']:g})")
    _write(doc, args.json)


def _write(doc: dict, path: str | None) -> None:
    """The JSON document to ``path``, or to stdout."""
    text = json.dumps(doc, indent=2)
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(text)
    else:
        print(text)


def bench_loop_udp(duration_s: float, *gateway_args: str, plant_args: str = "",
                   flood_hz: float = 0.0) -> dict:
    """Two processes over udp_multicast, realtime, in a network namespace of their own
    (``tests/netns/udp_loop.sh``); ``gateway_args`` go to ``gateway run``,
    ``plant_args`` to ``plant-emulator run``; ``flood_hz``: a third node sends frames of
    an unknown ID at that rate."""
    with tempfile.TemporaryDirectory() as d:
        env = {**os.environ, "HIL_LOGS": "0", "HIL_PLANT_ARGS": plant_args,
               "HIL_FLOOD_HZ": str(flood_hz)}
        run = subprocess.run(["bash", str(ROOT / "tests" / "netns" / "udp_loop.sh"), d,
                              str(duration_s), "realtime", *gateway_args],
                             capture_output=True, text=True,
                             timeout=duration_s * 5 + 180, env=env)
        report = Path(d) / "report.json"
        if not report.exists():
            out = (Path(d) / "gateway.log").read_text() if (Path(d) / "gateway.log").exists() \
                else run.stderr or run.stdout
            tail = [ln for ln in out.strip().splitlines() if ln.startswith("error")] or \
                out.strip().splitlines()
            return {"error": tail[-1] if tail else "failed"}
        plant = json.loads((Path(d) / "plant.json").read_text())
        return _loop_figures(json.loads(report.read_text()), plant["round_trip_us"], plant)


def _with_steal(fn, *args, **kwargs) -> dict:
    """``fn``'s result with the host's steal over it (``host_steal_percent``,
    :func:`hydraulic_hil_dbc.realtime.steal_percent`): a VM's vCPU taken away is no
    starvation a process in it can prevent, at any priority."""
    s0, t0 = realtime.steal_s(), time.monotonic()
    out = fn(*args, **kwargs)
    steal = realtime.steal_percent(s0, realtime.steal_s(), time.monotonic() - t0)
    if steal is not None:
        out["host_steal_percent"] = steal
    return out


def _hogs(n: int) -> list[subprocess.Popen]:
    """``n`` CPU-bound processes at normal priority: the controller PC's other work."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


#: The load plan's loops: (gateway run arguments, plant-emulator run arguments).
LOAD_CASES = {"default": ((), ""),
              "realtime": (("--realtime",), "--realtime"),
              # the same on the Python cycle: what the compiled kernel buys under load
              "realtime_python_cycle": (("--realtime", "--python-cycle"), "--realtime"),
              "realtime_busy_poll": (("--realtime", "--busy-poll"), "--realtime"),
              # both awake 300 us before their frames are due, polling from then
              "realtime_wake_early": (("--realtime", "--wake-early", "300"),
                                      "--realtime --wake-early 300"),
              "realtime_pinned": (("--realtime", "--cpu", "1"), "--realtime --cpu 0")}


def bench_load(duration_s: float, hogs: int, flood_hz: float = 0.0,
               cases: tuple[str, ...] = tuple(LOAD_CASES)) -> dict:
    """The two-process loop beside ``hogs`` CPU hogs (see the module docstring), in
    the setups ``cases`` (:data:`LOAD_CASES`' names)."""
    procs = _hogs(hogs)
    try:
        out: dict = {"hogs": hogs, "flood_hz": flood_hz,
                     "floor": _with_steal(bench_floor, min(duration_s, 30.0)),
                     "floor_realtime": _with_steal(bench_floor, min(duration_s, 30.0),
                                                   priority=50)}
        for name in cases:
            gw, plant = LOAD_CASES[name]
            print(f"  load {hogs} hogs: {name} ...", file=sys.stderr, flush=True)
            out[name] = _with_steal(bench_loop_udp, duration_s, *gw, "--preflight", "0",
                                    plant_args=plant, flood_hz=flood_hz)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    return out


def _cpu(percent: float | None) -> str:
    return "-" if percent is None else f"{percent:.0f} %"


def _steal(case: dict) -> str:
    return f"{case['host_steal_percent']:.2f} %" if "host_steal_percent" in case else "-"


def over_runs(runs: list[dict]) -> dict:
    """Each load case's median and worst over ``runs`` (the plans' results): misses,
    latency p99, the emulator's late periods (percent of its periods), the host's steal;
    the worst is the highest. A run whose case failed (no loop figures) is counted in
    ``failed``; a case no run had (``--cases``) is left out."""
    out = {}
    for name in ("floor", "floor_realtime", *LOAD_CASES):
        figures: dict[str, list[float]] = {"miss_percent": [], "latency_p99_us": [],
                                           "emulator_late_percent": [],
                                           "host_steal_percent": []}
        failed, ran = 0, 0
        for r in runs:
            case = r.get(name)
            if case is None:
                continue
            ran += 1
            if name.startswith("floor"):
                if "p50_us" in case:
                    figures["miss_percent"].append(case["over_0.8_period_percent"])
                    figures["latency_p99_us"].append(case["p99_us"])
            elif "latency_us" in case:
                own = ((case.get("plant") or {}).get("own_timing") or {})
                figures["miss_percent"].append(case["miss_percent"])
                figures["latency_p99_us"].append(case["latency_us"]["p99"])
                if own.get("late_periods") is not None and case["samples"]:
                    figures["emulator_late_percent"].append(
                        100.0 * own["late_periods"] / case["samples"])
            else:
                failed += 1
            if "host_steal_percent" in case:
                figures["host_steal_percent"].append(case["host_steal_percent"])
        if not ran:  # a setup outside the plan's --cases
            continue
        out[name] = {"runs": ran, "failed": failed, **{
            key: {"median": statistics.median(v), "worst": max(v)} if v else None
            for key, v in figures.items()}}
    return out


def over_runs_table(summary: dict) -> str:
    """:func:`over_runs` as a table: median / worst of each figure."""
    def mw(d: dict | None, fmt: str) -> str:
        return "-" if d is None else f"{d['median']:{fmt}} / {d['worst']:{fmt}}"

    rows = [("setup", "misses % (median / worst)", "latency p99 us", "emulator late %",
             "host steal %", "failed runs")]
    for name, s in summary.items():
        rows.append((name, mw(s["miss_percent"], ".3f"), mw(s["latency_p99_us"], ".0f"),
                     mw(s["emulator_late_percent"], ".3f"), mw(s["host_steal_percent"], ".2f"),
                     f"{s['failed']} of {s['runs']}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)


def load_table(doc: dict) -> str:
    """The load plan's table: one row per case."""
    r = doc["results"]
    rows = [("setup", "misses (valve's view)", "latency p50 / p99", "gateway reads late",
             "emulator late / overruns", "gateway CPU", "host steal", "outcome")]
    for key in ("floor", "floor_realtime"):
        f = r.get(key, {})
        if "p50_us" in f:
            rows.append((f"machine floor, {'SCHED_FIFO 50' if 'realtime' in key else 'normal'}",
                         f"{f['over_0.8_period_percent']:.3f} % woke > 0.8 T late",
                         f"{f['p50_us']:.0f} / {f['p99_us']:.0f} us", "", "", "", _steal(f),
                         f"max {f['max_us'] / 1e3:.1f} ms"))
    for name in LOAD_CASES:
        lp = r.get(name)
        if lp is None:
            continue
        if "latency_us" not in lp:
            rows.append((name, "-", "-", "-", "-", "-", _steal(lp), lp.get("error", "?")))
            continue
        own = ((lp.get("plant") or {}).get("own_timing") or {})
        warn = "; ".join((lp.get("realtime") or {}).get("warnings") or [])
        outcome = lp["error"] or f"max |e| {lp['max_abs_error_rad']:.2g} rad"
        if warn:
            outcome += f" (warning: {warn[:60]}...)"
        rows.append((name, f"{lp['miss_percent']:.3f} % of {lp['samples']}",
                     f"{lp['latency_us']['p50']:.0f} / {lp['latency_us']['p99']:.0f} us",
                     str(lp.get("samples_read_late")),
                     f"{own.get('late_periods')} / {own.get('overruns')}",
                     _cpu((lp.get("realtime") or {}).get("cpu_percent")), _steal(lp),
                     outcome))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in rows)


if __name__ == "__main__":
    main()
