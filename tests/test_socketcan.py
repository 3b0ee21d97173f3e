"""The gateway's SocketCAN filters, byte for byte (the kernel side is tested on vcan0 in
tests/test_vcan.py: a full-rate flood kept off the loop and counted)."""

import struct

import pytest
from can.interfaces.socketcan.utils import pack_filters

from gateway.codec import GatewayCodec, load_dbc
from gateway.socketcan import (CAN_INV_FILTER, MAX_FILTERS, FilterError,
                               foreign_filter_bytes, kernel_drops, loop_filters)

CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_SFF_MASK = 0x80000000, 0x40000000, 0x7FF


def matches(frame_id, flags, can_id, can_mask):
    """The kernel's rule (net/can/af_can.c): a filter matches when the masked IDs agree;
    an inverted one when they do not."""
    inv = bool(can_id & CAN_INV_FILTER)
    can_id &= ~CAN_INV_FILTER
    hit = ((frame_id | flags) & can_mask) == (can_id & can_mask)
    return hit != inv


def unpack(raw):
    return [struct.unpack_from("=II", raw, 8 * i) for i in range(len(raw) // 8)]


def test_loop_filters_pass_the_standard_frames_of_the_ids_only():
    raw = pack_filters(loop_filters([0x102, 0x101, 0x101]))
    assert raw == struct.pack("=4I", 0x101, CAN_SFF_MASK | CAN_EFF_FLAG,
                              0x102, CAN_SFF_MASK | CAN_EFF_FLAG)
    filters = unpack(raw)
    passes = lambda fid, flags=0: any(matches(fid, flags, i, m) for i, m in filters)
    assert passes(0x101) and passes(0x102) and passes(0x101, CAN_RTR_FLAG)
    assert not passes(0x103) and not passes(0x101, CAN_EFF_FLAG)  # extended 0x101: no


def test_the_watch_gets_exactly_what_the_loop_does_not():
    ids = [0x010, 0x080, 0x101, 0x102, 0x201]
    raw = foreign_filter_bytes(ids)
    assert raw[:8] == struct.pack("=II", 0x010 | CAN_INV_FILTER, CAN_SFF_MASK | CAN_EFF_FLAG)
    watch = unpack(raw)
    loop = unpack(pack_filters(loop_filters(ids)))
    # Joined (CAN_RAW_JOIN_FILTERS): a frame reaches the watch when every filter passes it.
    for fid, flags in [(i, 0) for i in range(0x800)] + [
            (i, CAN_EFF_FLAG) for i in (0x101, 0x18FF0001, 0x1FFFFFFF)] + [
            (i, CAN_RTR_FLAG) for i in (0x101, 0x123)]:
        to_loop = any(matches(fid, flags, i, m) for i, m in loop)
        to_watch = all(matches(fid, flags, i, m) for i, m in watch)
        assert to_loop != to_watch, (hex(fid), flags)  # one of the two, never both
    # A remote frame of a loop ID goes to the loop (counted there as unknown), not twice.
    assert any(matches(0x101, CAN_RTR_FLAG, i, m) for i, m in loop)


def test_29_bit_ids_are_filtered_in_their_frame_format():
    """A profile on 29-bit IDs: the loop gets its extended frames and not an 11-bit
    frame of the same number; the watch gets every other frame, never one of those."""
    ids, extended = [0x101, 0x18FF0102, 0x0CFE3080, 0x123], {0x18FF0102, 0x0CFE3080, 0x123}
    loop = unpack(pack_filters(loop_filters(ids, extended)))
    watch = unpack(foreign_filter_bytes(ids, extended))
    frames = [(i, f) for i in (0x101, 0x123, 0x18FF0102, 0x0CFE3080, 0x18FF0103, 0x7FF)
              for f in (0, CAN_EFF_FLAG)] + [(0x18FF0102, CAN_EFF_FLAG | CAN_RTR_FLAG)]
    passed = set()
    for fid, flags in frames:
        to_loop = any(matches(fid, flags, i, m) for i, m in loop)
        to_watch = all(matches(fid, flags, i, m) for i, m in watch)
        assert to_loop != to_watch, (hex(fid), flags)
        if to_loop and not flags & CAN_RTR_FLAG:
            passed.add((fid, bool(flags & CAN_EFF_FLAG)))
    assert passed == {(0x101, False), (0x123, True), (0x18FF0102, True), (0x0CFE3080, True)}


def test_filters_refuse_what_the_kernel_would():
    with pytest.raises(FilterError, match="not a CAN ID of its frame format: 0x800"):
        loop_filters([0x800])
    with pytest.raises(FilterError, match="0x20000000"):
        loop_filters([0x20000000], extended={0x20000000})
    with pytest.raises(FilterError, match="at most 512"):
        foreign_filter_bytes(range(MAX_FILTERS + 1))
    assert foreign_filter_bytes([]) == b""


def test_the_gateway_filters_on_what_its_codec_reads():
    codec = GatewayCodec(load_dbc())
    assert codec.received_ids == {0x010, 0x101, 0x102, 0x180, 0x201, 0x302}
    assert not codec.received_ids & {0x080, 0x202, 0x301}  # its own frames


def test_kernel_drops_is_the_ninth_meminfo_counter():
    class Sock:
        def getsockopt(self, level, name, size):
            assert (level, name, size) == (1, 55, 36)
            return struct.pack("=9I", 0, 2304, 0, 0, 0, 0, 0, 0, 1234)

    assert kernel_drops(Sock()) == 1234
