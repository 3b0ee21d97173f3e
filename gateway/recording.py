"""From a CAN log file to the runs of the loop it recorded: frames -> decode -> samples.

A log is read with python-can's :class:`can.LogReader` (the format by suffix: .blf,
.asc, .log from ``candump -l``, .csv, .trc, .mf4, and .gz of the text ones) into
columns, one row per frame in file order. The frames are then decoded in file order by
the gateway's own codec (:class:`gateway.codec.GatewayCodec`) on the device profile the
run used (the project's by default; ``gateway analyze --profile``): the same length,
CRC and counter checks, the same SYNC numbering, the same SI units. Frames no message
of the profile's DBC decodes, remote and error frames are other traffic, counted and
left out.

The samples are rebuilt as the online gateway builds them, by the same rules: the same
:class:`~gateway.timing.FrameMonitor` judges each sensor frame's alive counter
(repeats and older frames are dropped, jumps are losses) and the same
:class:`~gateway.assembler.SampleAssembler` pairs an Encoder frame with the Pressures
frame of the same counter in either order, or with the last pressures at most
``pressure_hold_samples`` old, and numbers the samples by the counter (the clock only
after a gap long enough for it to have wrapped). Order in the file, not time stamps,
says what came before what: a log's time stamps may be another clock's than the
gateway's.

The gateway's own frames keep its send order in any log, but interleave with the
plant's differently: in the gateway's log a cycle's status and estimate frames follow
its command, on the bus the plant may already have answered that command with the next
sample. So commands are tied to samples by their ``SourceCounter`` (the sample they
answer, the last one of that counter before them; a profile without one: the last
sample before the command), and everything else follows from the commands: the first
command naming a sample is its answer (``CommandMode`` says whether the gateway was in
control; a profile without it: it was), the last one naming an earlier sample is the
command held over the period that ends at it, and each ParameterEstimate belongs to
the cycle of the command before it. Repeats of the gateway's counters (a bus that
echoes frames to their sender, two loggers merged) are dropped. A log holds several
runs where sensor frames pause for more than :data:`RUN_GAP_S` or time jumps back that
far (files joined together).
"""

from __future__ import annotations

import io
import math
import os
from array import array
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from hydraulic_hil_dbc.values import PARAMETER_NAMES, CommandMode

from .assembler import PAIR_WAIT_PERIODS, Sample, SampleAssembler
from .codec import (CommandFrame, EncoderFrame, EstimateFrame, FrameError, GatewayCodec,
                    PlantClockFrame, PressureFrame, TruthFrame, UnknownFrameError,
                    ValveStatusFrame)
from .config import GatewayConfig, GatewayError
from .timing import FRAME_OLD, FRAME_REPEAT, MAX_DELTA_COUNTER, TIMEOUT_CYCLES, FrameMonitor

#: Sensor frames pausing this long (s), or time stamps jumping back as far, start a new run.
RUN_GAP_S = 1.0
#: Sensor frames stamped this much (s) before the sensor frame before them (and less
#: than RUN_GAP_S): time running backwards, refused (a logger's own reordering of
#: frames from several sockets is tens of microseconds).
BACKWARD_TOLERANCE_S = 1e-3
#: How far (a factor either way) the period a log shows may be from the DBC's cycle
#: time before the DBC is taken for another run's, and the samples that show it.
PERIOD_RATIO, MIN_PERIOD_EVIDENCE = 3.0, 50
#: Key of frames that can match no DBC message (remote and error frames).
_OTHER = 0xFFFFFFFF
_EXTENDED = 0x80000000


class LogError(GatewayError):
    """A log that cannot be read, or that holds nothing to analyse."""


class NoCommandError(LogError):
    """A run of sensor frames without a single valve command: the plant alone on the bus
    (before the gateway started, after it stopped, or with nobody in control)."""


class _NoSampleError(LogError):
    """A run of frames with valve commands but not one complete sensor sample."""


@dataclass(frozen=True)
class Frames:
    """The frames of a log file as columns, in file order."""

    path: str
    timestamp_s: np.ndarray  # float64
    key: np.ndarray  # uint32: the CAN ID; bit 31 set for extended IDs; remote/error: _OTHER
    dlc: np.ndarray  # uint8: payload length
    data: np.ndarray  # (n, 8) uint8, zero-padded
    truncated: str | None = None  # how the file shows it was cut short (_truncation)

    def __len__(self) -> int:
        return len(self.key)

    def slice(self, lo: int, hi: int) -> "Frames":
        return Frames(self.path, self.timestamp_s[lo:hi], self.key[lo:hi], self.dlc[lo:hi],
                      self.data[lo:hi], self.truncated)


#: Text log formats python-can writes a line a frame (the last line ends in a newline).
_TEXT_SUFFIXES = (".asc", ".log", ".csv", ".trc", ".txt")
#: python-can's BLF header, before any object: a file of only this was never closed.
_BLF_HEADER_SIZE = 144


def _truncation(path: str, reader: Any, size: int, n: int) -> str | None:
    """How a log file shows that it was cut short (a logger killed, a copy broken off),
    or None: a BLF shorter than the size its header gives (written when it is closed),
    or with no size at all; a text log whose last line has no line end, an ASC log
    without its closing ``End TriggerBlock``. ``n``: the frames read from it."""
    where = f"it ends after frame {n}"
    suffix = Path(path).suffix.lower()
    if suffix == ".blf":
        if 0 < size < _BLF_HEADER_SIZE:
            return f"cut short: {size} bytes, less than a BLF header ({_BLF_HEADER_SIZE}); {where}"
        declared = getattr(reader, "file_size", None)
        if not isinstance(declared, int):
            return None
        if declared <= _BLF_HEADER_SIZE < size:
            return f"not closed by its writer (the BLF header gives no size); {where}"
        if size < declared:
            return f"cut short: {size} of the {declared} bytes its header gives; {where}"
        return None
    if suffix not in _TEXT_SUFFIXES or size == 0:
        return None
    with open(path, "rb") as f:
        f.seek(max(0, size - 256))
        tail = f.read()
    if not tail.endswith(b"\n"):
        return f"its last line is cut (no line end at byte {size}); {where}"
    if suffix == ".asc" and b"End TriggerBlock" not in tail:
        return f"no End TriggerBlock (its writer did not close it); {where}"
    return None


class _LineCounter:
    """A text log reader's file, counting the lines the reader takes: where a line it
    cannot parse is, for the error."""

    def __init__(self, file: Any) -> None:
        self._file, self.n, self.last = file, 0, ""

    @classmethod
    def wrap(cls, reader: Any) -> "_LineCounter | None":
        f = getattr(reader, "file", None)
        if not isinstance(f, io.TextIOBase):
            return None
        reader.file = counter = cls(f)
        return counter

    def __iter__(self) -> "_LineCounter":
        return self

    def __next__(self) -> str:
        line = next(self._file)
        self.n += 1
        self.last = line
        return line

    def readline(self, *args: Any) -> str:
        line = self._file.readline(*args)
        if line:
            self.n += 1
            self.last = line
        return line

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def _position(reader) -> int | None:
    """Bytes of the file read so far, where the reader's file tells (for progress)."""
    f = getattr(reader, "file", None)
    buffer = getattr(f, "buffer", None)
    # The compressed file under a .gz first; a text file's binary buffer (a text file
    # being iterated cannot tell); the file itself.
    for obj in (getattr(buffer, "fileobj", None), getattr(f, "fileobj", None), buffer, f):
        if obj is None or not hasattr(obj, "tell"):
            continue
        try:
            return obj.tell()
        except (OSError, ValueError):
            continue
    return None


def read_frames(path: str | Path, progress: Callable[[float], None] | None = None) -> Frames:
    """Read every frame of a log file.

    Raises
    ------
    LogError
        Naming the file, and the frame where reading failed.
    """
    path = str(path)
    try:
        size = os.path.getsize(path)
        reader = can.LogReader(path)
    except OSError as exc:
        raise LogError(f"cannot read {path}: {exc.strerror or exc}") from exc
    except (ValueError, ImportError, NotImplementedError) as exc:
        raise LogError(f"{path}: {exc}") from exc
    except Exception as exc:  # a reader that fails on the file's header
        raise LogError(f"{path}: not a readable log: {exc}") from exc
    ts, keys, dlcs, data = array("d"), array("I"), array("B"), bytearray()
    pad = bytes(8)
    n = 0
    lines = _LineCounter.wrap(reader)
    try:
        with reader:
            for msg in reader:
                d = msg.data
                if msg.is_error_frame or msg.is_remote_frame:
                    key = _OTHER
                else:
                    key = msg.arbitration_id | (_EXTENDED if msg.is_extended_id else 0)
                ts.append(msg.timestamp)
                keys.append(key)
                m = len(d)
                dlcs.append(min(m, 255))
                data += d[:8] if m >= 8 else bytes(d) + pad[m:]
                n += 1
                if progress is not None and n % 50000 == 0:
                    pos = _position(reader)
                    if pos is not None and size:
                        progress(min(pos / size, 1.0))
    except Exception as exc:  # each reader raises its own kinds on a bad record
        cut = _truncation(path, reader, size, n)
        if cut is None:
            where = "" if lines is None or not lines.n else \
                f" at line {lines.n} ({lines.last.strip()[:60]!r})"
            raise LogError(f"{path}: cannot read frame {n + 1}{where} "
                           f"(after {n} good frames): {type(exc).__name__}: {exc}"
                           + ("; a text log's lines must be frames, comments or events: "
                              "mend or remove that line" if where else "")) from exc
        # A file cut short ends in half a record: what came before it is kept.
    else:
        cut = _truncation(path, reader, size, n)
    return Frames(path, np.frombuffer(ts, dtype=np.float64), np.frombuffer(keys, np.uint32),
                  np.frombuffer(dlcs, np.uint8),
                  np.frombuffer(bytes(data), np.uint8).reshape(-1, 8), cut)


@dataclass(frozen=True)
class Run:
    """One run of the loop in a log: one row per sensor sample, in sample order.

    Attributes
    ----------
    k : ndarray of int
        Sample index from the run's first sample; holes are samples lost on the bus.
    steps : ndarray of int
        Periods since the previous sample (1 normally, more after losses; 1 at the first).
    timestamp_s : ndarray
        Log time (s) of each sample's first frame (the gateway's receive time).
    angle_rad, velocity_rad_s : ndarray
        Encoder angle (rad) and velocity (rad/s; NaN where the encoder sends none).
    pressure_a_pa, pressure_b_pa, pressure_supply_pa : ndarray
        Chamber and supply pressures (Pa; the supply NaN where the profile maps no
        transmitter).
    held_command_v : ndarray
        The valve command (V) held over the period that ends at the sample.
    command_v : ndarray
        The command that answered the sample (NaN where none did).
    in_control : ndarray of bool
        Whether that answer was a control command (the gateway in run mode).
    estimate_row, estimate_index, estimate_value : ndarray
        The gateway's online estimates: sample row each was sent after, index into
        ``PARAMETER_NAMES``, value (float32 on the bus).
    truth : tuple
        The plant's true parameters where the emulator sent them (PlantTruth), else None.
    sample_t_s, command_t_s : ndarray
        Log time (s) of the frame that completed each sample, and of the command that
        answered it (NaN where none did): the command's latency, for deadline misses.
    status_row, status_mode, status_flags : ndarray
        The gateway's GatewayStatus frames (where the DBC has them): the sample row each
        was sent after, its ``GatewayMode`` and ``FaultFlags``.
    pressures_held : ndarray of bool
        Whether the sample's pressures are older ones held in for a lost Pressures frame.
    resolution : dict
        The DBC's resolution (signal scale) of ``angle_rad``, ``velocity_rad_s``,
        ``pressure_a_pa``, ``pressure_b_pa``, ``pressure_supply_pa`` and ``command_v``.
    """

    source: str
    period_s: float
    lockstep: bool
    k: np.ndarray
    steps: np.ndarray
    timestamp_s: np.ndarray
    angle_rad: np.ndarray
    velocity_rad_s: np.ndarray
    pressure_a_pa: np.ndarray
    pressure_b_pa: np.ndarray
    pressure_supply_pa: np.ndarray
    held_command_v: np.ndarray
    command_v: np.ndarray
    in_control: np.ndarray
    estimate_row: np.ndarray
    estimate_index: np.ndarray
    estimate_value: np.ndarray
    truth: tuple[float | None, ...]
    counts: dict[str, int] = field(default_factory=dict)
    sample_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    command_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    status_row: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    status_mode: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    status_flags: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    pressures_held: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    resolution: dict[str, float] = field(default_factory=dict)

    @property
    def t_s(self) -> np.ndarray:
        """Sample time (s) from the run's first sample."""
        return self.k * self.period_s

    def __len__(self) -> int:
        return len(self.k)


def canonical_ids(frames: Frames, codec: GatewayCodec) -> np.ndarray:
    """Each frame's ID as the codec's DBC names it (int64; -1 for a frame no message of
    it can be): on an 11-bit bus the ID itself, on a J1939 one the DBC message of the
    same PGN and source address, whatever the priority."""
    keys, inverse = np.unique(frames.key, return_inverse=True)
    out = np.empty(len(keys), dtype=np.int64)
    translate = codec.j1939 is not None
    for i, key in enumerate(keys.tolist()):
        extended = bool(key & _EXTENDED)
        fid = key & ~_EXTENDED
        if key == _OTHER:
            fid = None
        elif extended or translate or fid in codec.extended_ids:
            fid = codec.canonical_id(fid, extended)
        out[i] = -1 if fid is None else fid
    return out[inverse.reshape(-1)]


def _format_hint(frames: Frames, codec: GatewayCodec) -> str:
    """Where a log's frames carry a DBC message's ID in the other frame format (11-bit
    frames under a message the DBC declares with a 29-bit ID, or the other way round):
    a clause for an error, else ''."""
    if codec.j1939 is not None or not len(frames):
        return ""
    by_id = {m.frame_id: m for m in codec.db.messages}
    keys, n = np.unique(frames.key[frames.key != _OTHER], return_counts=True)
    said = []
    for key, count in zip(keys.tolist(), n.tolist()):
        extended, fid = bool(key & _EXTENDED), key & ~_EXTENDED
        m = by_id.get(fid)
        if m is not None and bool(m.is_extended_frame) != extended:
            said.append(f"{count} {'29' if extended else '11'}-bit frames at 0x{fid:03X}, "
                        f"where the DBC declares {m.name} with a "
                        f"{'29' if m.is_extended_frame else '11'}-bit ID")
    if not said:
        return ""
    return (f"; the log holds {'; '.join(said[:3])} (counted as unknown frames: is it the "
            f"DBC the run used?)")


def check_time_order(frames: Frames, ids: np.ndarray, sensor_ids: tuple[int, ...],
                     spans: list[tuple[int, int]]) -> None:
    """Refuse a log whose sensor frames' time runs backwards within a run (``spans``,
    :func:`_split_runs`: a jump back of :data:`RUN_GAP_S` or more starts a new one): a
    frame stamped more than :data:`BACKWARD_TOLERANCE_S` (a logger's own reordering)
    before a sensor frame that came before it. Its frames are out of time order or its
    clock was set back: nothing timed in it means anything.

    Raises
    ------
    LogError
        Naming the first such frame, and how many there are.
    """
    first, n_back = None, 0
    for lo, hi in spans:
        pos = lo + np.flatnonzero(np.isin(ids[lo:hi], sensor_ids))
        if len(pos) < 2:
            continue
        t = frames.timestamp_s[pos]
        lag = np.maximum.accumulate(t) - t
        back = np.flatnonzero(lag > BACKWARD_TOLERANCE_S)
        if len(back) and first is None:
            i = int(back[0])
            first = (int(pos[i]) + 1, float(lag[i]))
        n_back += len(back)
    if first is not None:
        raise LogError(f"{frames.path}: time runs backwards: frame {first[0]} is stamped "
                       f"{first[1] * 1e3:.3g} ms before a sensor frame that came before it "
                       f"({n_back} sensor frames so): the log's frames are not in time order "
                       f"(merge logs by time stamp) or its clock was set back")


def _period_problem(run: "Run", codec: GatewayCodec) -> str | None:
    """Why the DBC's cycle time cannot be the period the log was recorded at, or None:
    a real-time run whose sensor samples are stamped far from one period apart, or an
    angle that moves as far as its velocity says in far more or less than a period
    (lockstep runs too: their time stamps are the machine's pace, not the plant's)."""
    period = run.period_s
    name = codec.encoder.name
    one = run.steps[1:] == 1
    evidence = []
    if not run.lockstep and one.sum() >= MIN_PERIOD_EVIDENCE:
        gap = float(np.median(np.diff(run.sample_t_s)[one]))
        if not (1 / PERIOD_RATIO <= gap / period <= PERIOD_RATIO):
            evidence.append(f"its {name} samples are stamped {gap * 1e3:.3g} ms apart")
    w = run.velocity_rad_s
    dq = np.diff(run.angle_rad)
    wbar = 0.5 * (w[1:] + w[:-1])
    ok = one & np.isfinite(wbar) & np.isfinite(dq)
    quantum = run.resolution.get("angle_rad", 0.0)
    if ok.sum() >= MIN_PERIOD_EVIDENCE and np.abs(dq[ok]).sum() > 100 * quantum:
        den = float(np.sum(wbar[ok] ** 2))
        dot = float(np.sum(dq[ok] * wbar[ok]))
        # Only where the angle's steps follow the velocity (the boom moves; at rest they
        # are noise, uncorrelated with it, and say nothing of the period).
        if den > 0 and dot / math.sqrt(den * float(np.sum(dq[ok] ** 2))) >= 0.8:
            seen = dot / den
            if not (1 / PERIOD_RATIO <= seen / period <= PERIOD_RATIO):
                evidence.append(f"its angle moves as far as its velocity says in "
                                f"{seen * 1e3:.3g} ms a sample")
    if not evidence:
        return None
    return (f"the DBC's cycle time of {name} ({period * 1e3:g} ms) "
            f"contradicts the log: {' and '.join(evidence)}; analyse it with the DBC the "
            f"run used (--dbc), or set the message's cycle_ms in a profile (--profile)")


def _split_runs(frames: Frames, ids: np.ndarray,
                sensor_ids: tuple[int, ...]) -> list[tuple[int, int]]:
    """``(lo, hi)`` frame ranges of the runs: cut where sensor frames pause or jump back
    by more than RUN_GAP_S."""
    pos = np.flatnonzero(np.isin(ids, sensor_ids))
    if len(pos) == 0:
        return []
    t = frames.timestamp_s[pos]
    breaks = np.flatnonzero(np.abs(np.diff(t)) > RUN_GAP_S)
    cuts = [0]
    for b in breaks:  # the old run keeps what came within RUN_GAP_S/2 of its last frame
        last, nxt = pos[b], pos[b + 1]
        ts = frames.timestamp_s[last + 1:nxt]
        far = np.flatnonzero(np.abs(ts - frames.timestamp_s[last]) > RUN_GAP_S / 2)
        cuts.append(last + 1 + (int(far[0]) if len(far) else nxt - last - 1))
    cuts.append(len(frames))
    return list(zip(cuts[:-1], cuts[1:]))


def build_runs(frames: Frames, codec: GatewayCodec, cfg: GatewayConfig,
               timeout_cycles: float = TIMEOUT_CYCLES) -> list[Run]:
    """The runs in a log's frames.

    Raises
    ------
    LogError
        When the log holds none of the DBC's sensor frames, or no valve command. A run
        of sensor frames without commands beside runs with them is left out (the count
        ``runs_without_command`` of each run says how many).
    """
    enc_id, prs_id = codec.encoder.frame_id, codec.pressures.frame_id
    ids = canonical_ids(frames, codec)
    if not len(frames):
        raise LogError(f"{frames.path}: no frames in the log")
    spans = _split_runs(frames, ids, (enc_id, prs_id))
    if not spans:
        known = ", ".join(f"{m.name} 0x{m.frame_id:03X}" for m in codec.db.messages)
        raise LogError(f"{frames.path}: none of the DBC's sensor frames in {len(frames)} "
                       f"frames (the DBC has {known}){_format_hint(frames, codec)}")
    check_time_order(frames, ids, (enc_id, prs_id), spans)
    multi = len(spans) > 1
    runs: list[Run] = []
    plant_alone: list[NoCommandError] = []
    for i, (lo, hi) in enumerate(spans):
        try:
            runs.append(_build_run(frames.slice(lo, hi), ids[lo:hi], codec, cfg, timeout_cycles,
                                   f"{Path(frames.path).name}" + (f"#{i + 1}" if multi else "")))
        except NoCommandError as exc:  # the plant alone: nothing to estimate from
            plant_alone.append(exc)
        except _NoSampleError:  # commands, but not one complete sample
            continue
    if not runs and plant_alone:
        raise plant_alone[0]
    for run in runs:  # what was left out is said in every run's counts
        run.counts["runs_without_command"] = len(plant_alone)
    runs = [r for r in runs if len(r) > 0]
    if not runs:
        raise LogError(f"{frames.path}: no complete sensor sample (Encoder with Pressures "
                       f"of the same counter and a good CRC){_format_hint(frames, codec)}")
    for run in runs:
        why = _period_problem(run, codec)
        if why is not None:
            where = f" (run {run.source})" if len(runs) > 1 else ""
            raise LogError(f"{frames.path}{where}: {why}")
    return runs


def _build_run(frames: Frames, ids: np.ndarray, codec: GatewayCodec, cfg: GatewayConfig,
               timeout_cycles: float, source: str) -> Run:
    codec = GatewayCodec(codec.db, codec.profile)  # a fresh one: SYNC and alive counters
    counts: Counter = Counter(dict.fromkeys((
        "frames", "wrong_dlc", "crc_errors", "other_frames", "repeated_gateway_frames",
        "samples_lost", "duplicate_samples", "incomplete_samples", "held_pressures",
        "late_samples"), 0))
    counts["frames"] = len(frames)
    enc_id, prs_id = codec.encoder.frame_id, codec.pressures.frame_id
    period = codec.cycle_s(enc_id)
    # Sensor frames judged and assembled as the gateway does (gateway.assembler); the
    # gateway's own frames twice (its log holds what it sent and, on a bus that echoes,
    # what it received back; or two loggers merged): repeats of their counter go.
    sensors = FrameMonitor({enc_id: (codec.encoder.name, period),
                            prs_id: (codec.pressures.name, period)}, timeout_cycles)
    own = FrameMonitor({m.frame_id: (m.name, codec.cycle_s(m.frame_id)
                                     if codec.has_cycle(m.frame_id) else period)
                        for m in (codec.command, codec.estimate, codec.status)
                        if m is not None}, timeout_cycles)
    asm: SampleAssembler[EncoderFrame, PressureFrame] = SampleAssembler(
        period, cfg.supervision.pressure_hold_samples, counts)
    pair_wait = PAIR_WAIT_PERIODS * period
    samples: list[Sample[EncoderFrame, PressureFrame]] = []
    cmd_pos, cmd_t, cmd_mode, cmd_value, cmd_source = [], [], [], [], []
    est_pos, est_idx, est_val, sts_pos, sts_mode, sts_flags = [], [], [], [], [], []
    truth: list[float | None] = [None] * len(PARAMETER_NAMES)
    lockstep_from = len(frames) + 1
    stamps, dlcs = frames.timestamp_s.tolist(), frames.dlc.tolist()
    blob = frames.data.tobytes()  # 8 bytes a frame, zero-padded
    for p, fid in enumerate(ids.tolist()):
        if fid < 0:
            counts["other_frames"] += 1
            continue
        t = stamps[p]
        waited = asm.pending_since
        if waited is not None and not asm.lockstep and t - waited >= pair_wait:
            samples += asm.resolve()  # the node settles it when its pressures are due
        data = blob[8 * p:8 * p + dlcs[p]]
        try:
            if fid in own.tracks:  # the gateway's own frames
                f = codec.decode_own(fid, data)
                if f.counter is not None and own.on_frame(fid, t, f.counter) in (
                        FRAME_REPEAT, FRAME_OLD):
                    counts["repeated_gateway_frames"] += 1
                elif isinstance(f, CommandFrame):
                    cmd_pos.append(p)
                    cmd_t.append(t)
                    cmd_mode.append(-1 if f.mode is None else f.mode)
                    cmd_value.append(f.command_v)
                    cmd_source.append(-1 if f.source_counter is None else f.source_counter)
                elif isinstance(f, EstimateFrame):
                    est_pos.append(p)
                    est_idx.append(f.index)
                    est_val.append(f.value)
                else:
                    sts_pos.append(p)
                    sts_mode.append(f.mode)
                    sts_flags.append(f.fault_flags)
                continue
            f = codec.decode(fid, data)
        except UnknownFrameError:
            counts["other_frames"] += 1
            continue
        except FrameError as exc:
            counts[exc.counted_as] += 1
            if fid in sensors.tracks:
                sensors.on_discard(fid)
            continue
        if isinstance(f, (EncoderFrame, PressureFrame)):
            if sensors.on_frame(fid, t, f.counter) in (FRAME_REPEAT, FRAME_OLD):
                continue
            samples += asm.encoder(f, t, p) if fid == enc_id else asm.pressures(f, t, p)
        elif isinstance(f, (ValveStatusFrame, PlantClockFrame)):
            if f.lockstep and not asm.lockstep:
                asm.lockstep, lockstep_from = True, p
        elif isinstance(f, TruthFrame):
            truth[f.index] = f.value
    samples += asm.resolve()
    if not samples and cmd_pos:
        raise _NoSampleError(source)
    if not cmd_pos:
        raise NoCommandError(f"{frames.path}: no {codec.command.name} frame (0x"
                             f"{codec.command.frame_id:03X}) in {source}: the estimator "
                             f"needs the valve command")
    ks = [s.k for s in samples]
    steps = [s.steps for s in samples]
    rp = np.array([s.ref for s in samples], dtype=np.int64)  # the completing frames
    cmd_pos_a, cmd_t_a = np.array(cmd_pos, dtype=np.int64), np.array(cmd_t)

    # Commands, in the gateway's own send order (which every log keeps, however its
    # frames interleave with the plant's): each answers the sample its SourceCounter
    # names, the last one completed before it (or a few before, for a late command).
    # A command that names no sample (a profile without a SourceCounter) answers the
    # last sample completed before it, and one without a mode is a control command.
    mode = np.array(cmd_mode, dtype=np.int64)
    mode[mode < 0] = CommandMode.CONTROL
    value = np.array(cmd_value)
    names_sample = np.array(cmd_source, dtype=np.int64)
    counter = np.array([s.encoder.counter for s in samples], dtype=np.int64)
    last = np.searchsorted(rp, cmd_pos_a) - 1
    cmd_row = np.where(names_sample < 0, last, -1)
    for back in range(MAX_DELTA_COUNTER + 1):
        r = last - back
        hit = (cmd_row < 0) & (r >= 0) & (counter[np.maximum(r, 0)] == names_sample)
        cmd_row[hit] = r[hit]
    # A logger's file order is the order its socket got the frames, which can depart
    # from their (kernel) timestamps by tens of microseconds (python-can's udp_multicast
    # on a machine with several CPUs): the frame completing sample k written after the
    # command that answers it, though stamped before it. The timestamps keep cause
    # before effect: such a command answers the next sample.
    n_rows = len(rp)
    nxt = np.minimum(last + 1, max(n_rows - 1, 0))
    hit = (cmd_row < 0) & (last + 1 < n_rows) & (counter[nxt] == names_sample) & \
        (frames.timestamp_s[rp[nxt]] <= cmd_t_a) if n_rows else np.zeros(0, dtype=bool)
    cmd_row[hit] = nxt[hit]
    counts["reordered_samples"] = int(hit.sum())
    cmd_row = np.maximum.accumulate(cmd_row)  # one that names no sample: the one before
    # The first command naming a sample is its answer; the last one naming an earlier
    # sample is the command the valve held over the period that ends at it.
    first = np.flatnonzero(np.diff(np.append(-1, cmd_row)) > 0)
    answered = np.zeros(n_rows, dtype=bool)
    answered[cmd_row[first]] = True
    command = np.full(n_rows, np.nan)
    command[cmd_row[first]] = value[first]
    in_control = np.zeros(n_rows, dtype=bool)
    in_control[cmd_row[first]] = mode[first] == CommandMode.CONTROL
    before = np.searchsorted(cmd_row, np.arange(n_rows), side="left") - 1
    held_u = np.where(before >= 0, value[np.maximum(before, 0)], 0.0)

    # When each sample completed, and when its answer went out (deadline misses).
    sample_t = frames.timestamp_s[rp]
    command_t = np.full(n_rows, np.nan)
    command_t[cmd_row[first]] = cmd_t_a[first]

    def cycle_rows(pos: list[int]) -> np.ndarray:
        """The sample row of the cycle each frame was sent in: that of the command
        before it (status and estimate frames follow their cycle's command)."""
        prev_cmd = np.searchsorted(cmd_pos_a, np.array(pos, dtype=np.int64)) - 1
        return np.where(prev_cmd >= 0, cmd_row[np.maximum(prev_cmd, 0)], -1)

    s_row = cycle_rows(sts_pos)
    keep = s_row >= 0
    s_mode = np.array(sts_mode, dtype=np.int64)[keep]
    s_flags = np.array(sts_flags, dtype=np.int64)[keep]
    e_row = cycle_rows(est_pos)
    keep = e_row >= 0
    e_idx, e_val = np.array(est_idx, dtype=np.int64)[keep], np.array(est_val)[keep]
    e_row, s_row = e_row[keep], s_row[s_row >= 0]

    def column(values: list[float | None]) -> np.ndarray:
        return np.array([np.nan if v is None else v for v in values])

    enc = [s.encoder for s in samples]
    prs = [s.pressures for s in samples]
    monitor_counts = [sensors.summary()[n] for n in (codec.encoder.name, codec.pressures.name)]
    counts.update({
        "samples": n_rows,
        "counter_jumps": sum(m["counter_jumps"] for m in monitor_counts),
        "counter_repeats": sum(m["counter_repeats"] for m in monitor_counts),
        "out_of_order": sum(m["out_of_order"] for m in monitor_counts),
        "commands": len(cmd_pos), "unanswered_samples": int((~answered).sum()),
        "online_estimates": len(e_row),
    })
    return Run(source, period, lockstep_from <= len(frames), np.array(ks, dtype=np.int64),
               np.array(steps, dtype=np.int64), np.array([s.t_s for s in samples]),
               column([f.angle_rad for f in enc]), column([f.velocity_rad_s for f in enc]),
               column([f.pressure_a_pa for f in prs]), column([f.pressure_b_pa for f in prs]),
               column([f.pressure_supply_pa for f in prs]),
               held_u, command, in_control, e_row, e_idx, e_val, tuple(truth), dict(counts),
               sample_t, command_t, s_row, s_mode, s_flags,
               np.array([s.held for s in samples], dtype=bool), resolution(codec))


def resolution(codec: GatewayCodec) -> dict[str, float]:
    """The DBC's resolution of each recorded quantity, in SI units: the signal's scale
    (times the profile's unit factor and scale), keyed by :class:`Run`'s attribute."""
    out: dict[str, float] = {}
    p = codec.profile
    for key, quantity in (("angle_rad", "angle"), ("velocity_rad_s", "velocity"),
                          ("pressure_a_pa", "pressure_a"), ("pressure_b_pa", "pressure_b"),
                          ("pressure_supply_pa", "pressure_supply"),
                          ("command_v", "valve_command")):
        spec = p.inputs.get(quantity) or p.outputs.get(quantity)
        if spec is None:
            continue
        try:
            sig = codec.db.get_message_by_name(spec.message).get_signal_by_name(spec.signal)
        except KeyError:
            continue
        if not sig.is_float:
            out[key] = abs(spec.gain * sig.scale)
    return out


def read_runs(path: str | Path, codec: GatewayCodec, cfg: GatewayConfig,
              progress: Callable[[float], None] | None = None) -> list[Run]:
    """:func:`read_frames` then :func:`build_runs`."""
    return build_runs(read_frames(path, progress), codec, cfg)
