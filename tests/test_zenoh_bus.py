"""ZenohBus specifics: wire encoding, malformed payloads, sender ids, timestamps, FD policy,
the python-can entry point."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Iterator

import can
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import ConfigError, FrameError
from hil.transport import zenoh_bus as zb
from hil.transport import zenoh_codec as zc
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint, zenoh_config

FD_LEN = sorted(zb.FD_LENGTHS)


@st.composite
def messages(draw: st.DrawFn) -> can.Message:
    ext = draw(st.booleans())
    can_id = draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    kind = draw(st.sampled_from(["classical", "rtr", "fd", "error"]))
    if kind == "rtr":
        return can.Message(arbitration_id=can_id, is_extended_id=ext, is_remote_frame=True,
                           dlc=draw(st.integers(0, 8)))
    if kind == "fd":
        n = draw(st.sampled_from(FD_LEN))
        return can.Message(arbitration_id=can_id, is_extended_id=ext, is_fd=True,
                           bitrate_switch=draw(st.booleans()),
                           error_state_indicator=draw(st.booleans()),
                           data=draw(st.binary(min_size=n, max_size=n)))
    data = draw(st.binary(min_size=0, max_size=8))
    return can.Message(arbitration_id=can_id, is_extended_id=ext, is_error_frame=kind == "error",
                       data=data)


@settings(max_examples=300, deadline=None)
@given(messages(), st.integers(1, 2**64 - 1), st.integers(0, 2**32 - 1), st.integers(0, 2**62))
def test_encode_decode_round_trip(msg: can.Message, sender: int, seq: int, ts_ns: int) -> None:
    payload = zb.encode_frame(msg, sender, seq, ts_ns)
    assert payload[0] == zb.WIRE_VERSION
    assert len(payload) == zb.HEADER_SIZE + (0 if msg.is_remote_frame else len(msg.data))
    got = zb.decode_frame(payload)
    assert got.equals(msg, timestamp_delta=None, check_channel=False, check_direction=False)
    assert (got.sender_id, got.seq, got.sender_timestamp_ns) == (sender, seq, ts_ns)


def test_header_layout_is_28_bytes_little_endian() -> None:
    msg = can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, is_fd=True,
                      bitrate_switch=True, data=bytes(12))
    p = zb.encode_frame(msg, sender_id=0x0102030405060708, seq=7, timestamp_ns=123_456_789)
    assert zb.HEADER_SIZE == 28
    assert p[:4] == bytes([1, zb.FLAG_EXTENDED | zb.FLAG_FD | zb.FLAG_BRS, 12, 12])
    assert struct.unpack_from("<IQIq", p, 4) == (0x1ABCDEF, 0x0102030405060708, 7, 123_456_789)


@pytest.mark.parametrize("payload, why", [
    (b"", "shorter"),
    (bytes(27), "shorter"),
    (bytes([2]) + bytes(27), "version"),
    (bytes([1, 0x80]) + bytes(26), "flag"),
    (bytes([1, 0, 2, 2]) + bytes(24) + b"\x01", "carries"),  # says 2 bytes, carries 1
    (bytes([1, zb.FLAG_FD, 13, 13]) + bytes(24) + bytes(13), "FD length"),
    (bytes([1, 0, 9, 9]) + bytes(24) + bytes(9), "not a valid CAN frame"),  # 9 bytes classical
    (bytes([1, 0, 0, 0]) + struct.pack("<I", 0x800) + bytes(20), "not a valid CAN frame"),
    (bytes([1, zb.FLAG_RTR | zb.FLAG_FD, 0, 0]) + bytes(24), "not a valid CAN frame"),
])
def test_decode_rejects_malformed(payload: bytes, why: str) -> None:
    with pytest.raises(FrameError, match=why):
        zb.decode_frame(payload)


def test_send_validates() -> None:
    with pytest.raises(FrameError, match="FD"):
        zb.encode_frame(can.Message(arbitration_id=1, is_fd=True, data=bytes(13),
                                    is_extended_id=False), 1, 0, 0)
    with pytest.raises(FrameError, match="2\\^11"):
        zb.encode_frame(can.Message(arbitration_id=0x800, is_extended_id=False), 1, 0, 0)


@pytest.fixture
def pair() -> Iterator[tuple[zb.ZenohBus, zb.ZenohBus, int]]:
    port = free_tcp_port()
    a = zb.ZenohBus("zt", listen=[tcp_endpoint(port)], fd=True)
    b = zb.ZenohBus("zt", connect=[tcp_endpoint(port)], fd=False)
    assert a.wait_for_peer(5) and b.wait_for_peer(5)
    yield a, b, port
    a.shutdown()
    b.shutdown()


@pytest.mark.zenoh
def test_malformed_payload_counted_not_raised(pair: tuple[zb.ZenohBus, zb.ZenohBus, int]) -> None:
    a, _b, port = pair
    raw = zenoh.open(zenoh_config(connect=[tcp_endpoint(port)]))
    try:
        pub = raw.declare_publisher("hil/can/zt")
        deadline = time.monotonic() + 5
        # the .pyi says bool, zenoh 1.10 returns a MatchingStatus: accept both
        while not getattr(pub.matching_status, "matching", pub.matching_status) \
                and time.monotonic() < deadline:
            time.sleep(0.01)
        for junk in (b"", b"\x01garbage", bytes([9]) + bytes(40)):
            pub.put(junk)
        pub.put(zb.encode_frame(can.Message(arbitration_id=5, is_extended_id=False, data=b"ok"),
                                sender_id=42, seq=0, timestamp_ns=1))
        got = a.recv(2.0)
        assert got is not None and bytes(got.data) == b"ok"  # the bus survives and goes on
        assert a.malformed_count == 3 and a.stats().rx_malformed == 3
    finally:
        raw.close()


@pytest.mark.zenoh
def test_sender_timestamp_travels_and_receiver_stamps(pair: tuple[zb.ZenohBus, zb.ZenohBus, int]) -> None:
    a, b, _ = pair
    app_ts = 1_700_000_000.25  # an application timestamp in the past
    t0 = time.time()
    b.send(can.Message(timestamp=app_ts, arbitration_id=7, is_extended_id=False, data=b"t"))
    got = a.recv(2.0)
    assert isinstance(got, zb.ZenohMessage)
    assert got.sender_timestamp_ns == int(app_ts * 1e9)
    assert t0 <= got.timestamp <= time.time()  # receive time, time.time() clock
    assert got.sender_id == b.sender_id != a.sender_id
    # no application timestamp: the send time travels
    t1 = time.time_ns()
    b.send(can.Message(arbitration_id=8, is_extended_id=False, data=b"u"))
    got = a.recv(2.0)
    assert isinstance(got, zb.ZenohMessage) and t1 <= got.sender_timestamp_ns <= time.time_ns()


@pytest.mark.zenoh
def test_preserve_timestamps() -> None:
    port = free_tcp_port()
    with zb.ZenohBus("pt", listen=[tcp_endpoint(port)], preserve_timestamps=True) as a, \
            zb.ZenohBus("pt", connect=[tcp_endpoint(port)]) as b:
        assert a.wait_for_peer(5) and b.wait_for_peer(5)
        b.send(can.Message(timestamp=12.5, arbitration_id=1, is_extended_id=False))
        got = a.recv(2.0)
        assert got is not None and got.timestamp == 12.5


@pytest.mark.zenoh
def test_fd_policy_and_sequence_counters(pair: tuple[zb.ZenohBus, zb.ZenohBus, int]) -> None:
    a, b, _ = pair  # a fd=True, b fd=False
    with pytest.raises(can.CanOperationError, match="fd=False"):
        b.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(12), is_extended_id=False))
    a.send(can.Message(arbitration_id=2, is_fd=True, data=bytes(12), is_extended_id=False))
    a.send(can.Message(arbitration_id=3, data=b"c", is_extended_id=False))
    got = b.recv(2.0)
    assert got is not None and got.arbitration_id == 3  # the FD frame was dropped, counted
    s = b.stats()
    assert (s.rx_fd_dropped, s.rx_frames, s.rx_lost) == (1, 1, 0)
    assert a.stats().tx_frames == 2 and b.stats().tx_frames == 0


@pytest.mark.zenoh
@pytest.mark.parametrize("ll_a, ll_b", [(True, True), (True, False), (False, False)])
def test_large_batches_arrive_whole_on_either_transport(ll_a: bool, ll_b: bool) -> None:
    """Bursts of big batches, on the lowlatency transport, on Zenoh's default one, and with
    one peer of each (the link negotiates down). Zenoh 1.10's lowlatency link lost every
    sample of such a burst from the first of ~56 kB on: send_batch must split them."""
    port = free_tcp_port()
    with zb.ZenohBus("big", listen=[tcp_endpoint(port)], fd=True, lowlatency=ll_a) as a, \
            zb.ZenohBus("big", connect=[tcp_endpoint(port)], fd=True, lowlatency=ll_b) as b:
        assert a.wait_for_peer(5) and b.wait_for_peer(5)
        n_batches, per_batch = 5, 2000  # 2000 FD frames of 64 B: ~184 kB per batch
        for i in range(n_batches):
            b.send_batch([can.Message(arbitration_id=0x100 + (j % 0x600), is_extended_id=False,
                                      is_fd=True, data=(i * per_batch + j).to_bytes(4, "little") * 16)
                          for j in range(per_batch)])
        got: list[int] = []
        deadline = time.monotonic() + 30
        while len(got) < n_batches * per_batch and time.monotonic() < deadline:
            got += [int.from_bytes(bytes(m.data[:4]), "little") for m in a.recv_batch(1.0)]
        assert got == list(range(n_batches * per_batch))  # complete, in order
        assert a.stats().rx_lost == 0 and b.stats().tx_frames == n_batches * per_batch


def test_batches_are_split_below_the_sample_limit() -> None:
    frame = zb.encode_frame(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True,
                                        data=bytes(64)), 7, 0, 0)
    parts = [frame] * 1000
    chunks = zb._chunks(parts)
    assert len(chunks) > 1 and [p for c in chunks for p in c] == parts
    assert all(len(zb.encode_batch(c)) <= zb.MAX_SAMPLE_BYTES for c in chunks)
    assert zb._chunks(parts[:10]) == [parts[:10]]  # a cycle's frames stay one sample


@pytest.mark.zenoh
def test_shared_session_buses_see_each_other_not_themselves() -> None:
    session = zenoh.open(zenoh_config())
    try:
        a = zb.ZenohBus("shared", session=session)
        b = zb.ZenohBus("shared", session=session)
        a.send(can.Message(arbitration_id=0x11, is_extended_id=False, data=b"s"))
        got = b.recv(2.0)
        assert got is not None and got.arbitration_id == 0x11
        assert a.recv(0.2) is None
        assert a.stats().rx_own_dropped == 1
        a.shutdown()
        b.shutdown()
        assert not session.is_closed()  # a shared session belongs to its caller
    finally:
        session.close()


@pytest.mark.zenoh
def test_entry_point_and_python_can_config(monkeypatch: pytest.MonkeyPatch) -> None:
    port = free_tcp_port()
    # python-can's CAN_CONFIG env var carries interface options (here Zenoh endpoints)
    monkeypatch.setenv("CAN_CONFIG", f'{{"listen": "{tcp_endpoint(port)}"}}')
    monkeypatch.setenv("CAN_INTERFACE", "zenoh")
    with can.Bus(channel="ep") as bus:
        assert isinstance(bus, zb.ZenohBus)
        assert bus.key_expr == "hil/can/ep"
        assert f"127.0.0.1:{port}" in bus.channel_info


def test_lowlatency_option_from_python_can_config_strings() -> None:
    # CAN_CONFIG / can.conf hand options over as strings.
    assert [zb._as_bool_option(v) for v in (None, True, "false", "On", "0")] == \
        [None, True, False, True, False]
    with pytest.raises(ConfigError, match="lowlatency"):
        zb._as_bool_option("fast")


def test_bad_channel_and_endpoint() -> None:
    with pytest.raises(ConfigError, match="wildcards"):
        zb.ZenohBus("a/*", listen=[])
    with pytest.raises(ConfigError, match="not on loopback"):
        zb.ZenohBus("ok", connect=["tcp/10.0.0.1:7447"])


@pytest.mark.zenoh
def test_port_in_use_is_a_clear_init_error() -> None:
    port = free_tcp_port()
    with zb.ZenohBus("p", listen=[tcp_endpoint(port)]), \
            pytest.raises(can.CanInitializationError, match="could not open"):
        zb.ZenohBus("p", listen=[tcp_endpoint(port)])


# One case per rule of python-can's Message check (frame_problem mirrors it): the message
# is python-can's own, taken from can.Message(check=True) on the same fields.
_BAD_FIELDS = [
    dict(arbitration_id=1, is_remote_frame=True, is_error_frame=True),
    dict(arbitration_id=1, is_remote_frame=True, is_fd=True),
    dict(arbitration_id=-1),
    dict(arbitration_id=0x2000_0000, is_extended_id=True),
    dict(arbitration_id=0x800, is_extended_id=False),
    dict(arbitration_id=1, is_extended_id=False, data=bytes(2), dlc=-1),
    dict(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(64), dlc=65),
    dict(arbitration_id=1, is_extended_id=False, data=bytes(8), dlc=9),
    dict(arbitration_id=1, is_extended_id=False, data=bytes(3), dlc=2),
    dict(arbitration_id=1, is_extended_id=False, bitrate_switch=True),
    dict(arbitration_id=1, is_extended_id=False, error_state_indicator=True),
]


@pytest.mark.parametrize("fields", _BAD_FIELDS)
def test_frame_problem_says_what_python_can_says(fields: dict[str, object]) -> None:
    with pytest.raises(ValueError) as exc:
        can.Message(check=True, **fields)  # type: ignore[arg-type]
    msg = can.Message(**fields)  # type: ignore[arg-type]
    data_len = 0 if msg.is_remote_frame and "data" not in fields else len(msg.data)
    if "dlc" in fields:
        msg.dlc = int(fields["dlc"])  # type: ignore[call-overload]
    problem = zc.frame_problem(msg.arbitration_id, zc.message_flags(msg), msg.dlc, data_len)
    assert problem is not None and problem in str(exc.value), (problem, str(exc.value))
    with pytest.raises(FrameError):
        zc.encode_frame(msg, 1, 0, 0)


def test_a_valid_frame_has_no_problem_and_fd_lengths_are_checked() -> None:
    ok = can.Message(arbitration_id=0x1FFF_FFFF, is_extended_id=True, is_fd=True, bitrate_switch=True,
                     data=bytes(12))
    assert zc.frame_problem(ok.arbitration_id, zc.message_flags(ok), ok.dlc, 12) is None
    zc.encode_frame(ok, 1, 0, 0)
    # (python-can drops a remote frame's data; a wire frame can still carry some.)
    assert zc.frame_problem(1, zc.FLAG_RTR, 2, 2) == "remote frames may not carry any data"
    odd = can.Message(arbitration_id=1, is_extended_id=False, is_fd=True, data=bytes(12))
    odd.dlc = 11
    odd.data = bytearray(11)
    with pytest.raises(FrameError, match="length 11 is not one of"):
        zc.encode_frame(odd, 1, 0, 0)


def test_malformed_batches_and_frames_are_refused_naming_the_fault() -> None:
    good = zc.encode_frame(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x01\x02"), 7, 1, 5)
    batch = zc.encode_batch([good, good])
    assert zc.split_batch(batch) == [good, good]
    with pytest.raises(FrameError, match="shorter than its header"):
        zc.split_batch(b"\x02")
    with pytest.raises(FrameError, match="frame 1 of 2 cut at byte"):
        zc.split_batch(batch[: zc.BATCH_HEADER.size + len(good) + 3])
    with pytest.raises(FrameError, match="frame 1 of 2 runs past the end"):
        zc.split_batch(batch[:-1])
    with pytest.raises(FrameError, match="1 bytes after the last frame"):
        zc.split_batch(batch + b"\x00")
    with pytest.raises(FrameError, match=r"1\.\.65535 frames"):
        zc.encode_batch([])
    with pytest.raises(FrameError, match="shorter than the"):
        zc.decode_frame(good[:5])
    with pytest.raises(FrameError, match="version 9"):
        zc.decode_frame(bytes([9]) + good[1:])
    with pytest.raises(FrameError, match="unknown flag bits 0x80"):
        zc.decode_frame(good[:1] + bytes([0x80]) + good[2:])
    with pytest.raises(FrameError, match="says 2 data bytes but carries 1"):
        zc.decode_frame(good[:-1])
    fd = bytearray(zc.encode_frame(can.Message(arbitration_id=1, is_extended_id=False, is_fd=True,
                                               data=bytes(12)), 1, 0, 0))
    fd[2] = 11  # dlc 11: not an FD length
    with pytest.raises(FrameError, match="FD frame length 11"):
        zc.decode_frame(bytes(fd))
    big_id = bytearray(good)
    struct.pack_into("<I", big_id, 4, 0x900)  # an 11-bit frame with a 12-bit ID
    with pytest.raises(FrameError, match="not a valid CAN frame: Normal arbitration IDs"):
        zc.decode_frame(bytes(big_id))
    back = zc.decode_frame(good)
    assert (back.arbitration_id, bytes(back.data), back.sender_id, back.seq) == (0x181, b"\x01\x02", 7, 1)


def test_large_batches_are_split_into_samples_below_the_limit() -> None:
    part = bytes(zc.HEADER_SIZE + 64)
    n = zc.MAX_SAMPLE_BYTES // len(part) * 3
    chunks = zc._chunks([part] * n)
    assert len(chunks) >= 3 and sum(map(len, chunks)) == n
    assert all(zc.BATCH_HEADER.size + sum(map(len, c)) <= zc.MAX_SAMPLE_BYTES for c in chunks)


# --------------------------------------------------------------------------- edge paths
# Two buses of one key on one shared session deliver to each other (Locality.ANY, see
# ZenohBus._declare_publisher): no network, no discovery wait. Delivery can still run on a
# Zenoh thread after put() returned, so counters are awaited (`_until`), never assumed.


@pytest.fixture
def session() -> Iterator[zenoh.Session]:
    s = zenoh.open(zenoh_config())  # no listener, no connection: this process only
    yield s
    s.close()


def _until(pred: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _m(can_id: int, timestamp: float = 0.0) -> can.Message:
    return can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=False,
                       data=bytes([can_id & 0xFF]))


def test_bad_options_are_refused_naming_the_option(session: zenoh.Session,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    with pytest.raises(ConfigError, match="needs a channel name"):
        zb.ZenohBus("", session=session)
    with pytest.raises(ConfigError, match=r"channel 'a//b': 'hil/can/a//b' is not a valid Zenoh key"):
        zb.ZenohBus("a//b", session=session)
    with pytest.raises(ConfigError, match="rx_queue_size must be > 0, got 0"):
        zb.ZenohBus("q", session=session, rx_queue_size=0)
    # Physical options pass silently (python-can's config hands them to every interface);
    # anything else is named in a warning, not silently dropped.
    with caplog.at_level("WARNING", logger="hil.transport.zenoh_bus"), \
            zb.ZenohBus("opt", session=session, bitrate=500_000, sample_point=0.8, colour="red") as b:
        assert b.bitrate == 500_000
    warned = [r.getMessage() for r in caplog.records if "ignores options" in r.getMessage()]
    assert warned == ["ZenohBus opt ignores options it does not know: ['colour']"]


@pytest.mark.zenoh
def test_a_closed_session_gives_clear_errors_not_hangs(session: zenoh.Session) -> None:
    bus = zb.ZenohBus("gone", session=session)
    session.close()
    with pytest.raises(can.CanOperationError, match="hil/can/gone: put failed"):
        bus.send(_m(1))
    with pytest.raises(can.CanOperationError, match="hil/can/gone: put failed"):
        bus.send_batch([_m(1), _m(2)])
    assert bus.stats().tx_frames == 0  # nothing counted as sent that was not
    bus.shutdown()  # undeclaring on a closed session is logged, not raised
    with pytest.raises(can.CanInitializationError, match="could not declare hil/can/late"):
        zb.ZenohBus("late", session=session)


@pytest.mark.zenoh
def test_send_after_shutdown_is_refused(session: zenoh.Session) -> None:
    bus = zb.ZenohBus("shut", session=session)
    bus.shutdown()
    for call in (lambda: bus.send(_m(1)), lambda: bus.send_batch([_m(1), _m(2)]),
                 lambda: bus.recv(0)):
        with pytest.raises(can.CanOperationError, match="hil/can/shut is shut down"):
            call()
    bus.shutdown()  # a second shutdown is harmless


@pytest.mark.zenoh
def test_shutdown_wakes_a_reader_blocked_without_timeout(session: zenoh.Session) -> None:
    bus = zb.ZenohBus("block", session=session)
    result: list[BaseException | can.Message | None] = []
    started = threading.Event()

    def reader() -> None:
        started.set()
        try:
            result.append(bus.recv(None))
        except can.CanOperationError as exc:
            result.append(exc)

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    assert started.wait(5)
    bus.shutdown()
    t.join(10)
    assert not t.is_alive(), "a reader blocked in recv(None) was not woken by shutdown()"
    assert len(result) == 1 and isinstance(result[0], can.CanOperationError)
    assert "shut down" in str(result[0])


@pytest.mark.zenoh
def test_send_batch_edge_sizes_and_fd_policy(session: zenoh.Session) -> None:
    with zb.ZenohBus("edge", session=session) as a, zb.ZenohBus("edge", session=session, fd=True) as b:
        a.send_batch([])
        assert a.stats().tx_frames == 0 and b.recv(0) is None
        a.send_batch([_m(0x10)])  # one frame goes as a plain version-1 sample
        got = b.recv(1.0)
        assert got is not None and got.arbitration_id == 0x10
        fd = can.Message(arbitration_id=0x2A, is_extended_id=False, is_fd=True, data=bytes(12))
        with pytest.raises(can.CanOperationError, match="fd=False; cannot send CAN FD frame 0x2a"):
            a.send_batch([_m(0x11), fd])
        assert a.stats().tx_frames == 1 and b.recv(0) is None  # the refused batch sent nothing


@pytest.mark.zenoh
def test_own_batches_on_a_shared_session_are_dropped_and_counted(session: zenoh.Session) -> None:
    with zb.ZenohBus("own", session=session) as a, zb.ZenohBus("own", session=session) as b:
        a.send_batch([_m(1), _m(2), _m(3)])
        assert [m.arbitration_id for m in b.recv_batch(1.0)] == [1, 2, 3]
        # a's own copy of the sample reaches a's callback on Zenoh's thread, independently
        # of b's: wait for it (CI saw b's before a's), then nothing is left for a to read.
        deadline = time.monotonic() + 5.0
        while a.stats().rx_own_dropped < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert a.stats().rx_own_dropped == 3 and a.recv(0) is None


@pytest.mark.zenoh
def test_receive_own_messages_covers_batches(session: zenoh.Session) -> None:
    with zb.ZenohBus("self", session=session, receive_own_messages=True) as a, \
            zb.ZenohBus("self", session=session) as b:
        t0 = time.time()
        a.send_batch([_m(1), _m(2), _m(3)])
        own = [a.recv(1.0) for _ in range(3)]
        assert [m.arbitration_id if m else None for m in own] == [1, 2, 3]
        assert all(m is not None and not m.is_rx and m.channel == "self" and t0 <= m.timestamp <= time.time()
                   for m in own)
        assert [m.arbitration_id for m in b.recv_batch(1.0)] == [1, 2, 3]  # and the peer got them


@pytest.mark.zenoh
def test_own_batch_frames_keep_the_application_timestamp_with_preserve(session: zenoh.Session) -> None:
    # preserve_timestamps: an own frame carries the timestamp that travelled, whether it was
    # sent alone or in a batch (send() always did so).
    with zb.ZenohBus("pts", session=session, receive_own_messages=True, preserve_timestamps=True) as a:
        a.send(_m(1, timestamp=12.5))
        a.send_batch([_m(2, timestamp=13.5), _m(3, timestamp=14.5)])
        got = [a.recv(1.0) for _ in range(3)]
        assert [(m.arbitration_id, m.timestamp) if m else None for m in got] == [(1, 12.5), (2, 13.5), (3, 14.5)]


@pytest.mark.zenoh
def test_a_full_receive_queue_drops_and_counts_frames_keeping_the_first(session: zenoh.Session) -> None:
    with zb.ZenohBus("full", session=session, rx_queue_size=2) as a, zb.ZenohBus("full", session=session) as b:
        for i in range(5):
            b.send(_m(0x100 + i))
        assert _until(lambda: a.stats().rx_queue_full == 3)  # two samples fit, three frames dropped
        b.send_batch([_m(0x200 + i) for i in range(4)])
        assert _until(lambda: a.stats().rx_queue_full == 3 + 4)  # a dropped batch counts its frames
        time.sleep(0.05)  # nothing more arrives (no frame counted twice)
        assert a.stats().rx_queue_full == 7
        assert [a.recv(0).arbitration_id for _ in range(2)] == [0x100, 0x101]  # type: ignore[union-attr]
        assert a.recv(0) is None


@pytest.mark.zenoh
def test_own_frames_beyond_the_queue_bound_are_counted(session: zenoh.Session) -> None:
    with zb.ZenohBus("ownfull", session=session, rx_queue_size=1, receive_own_messages=True) as a:
        for i in range(3):
            a.send(_m(i))
        assert a.stats().rx_queue_full == 2 and a.stats().tx_frames == 3
        got = a.recv(0)
        assert got is not None and got.arbitration_id == 0 and a.recv(0) is None


@pytest.mark.zenoh
def test_recv_batch_applies_the_filters(session: zenoh.Session) -> None:
    flt: list[can.typechecking.CanFilter] = [{"can_id": 0x100, "can_mask": 0x7FE}]  # 0x100, 0x101
    with zb.ZenohBus("flt", session=session, can_filters=flt) as a, zb.ZenohBus("flt", session=session) as b:
        b.send_batch([_m(0x100), _m(0x200), _m(0x101), _m(0x102)])
        assert [m.arbitration_id for m in a.recv_batch(1.0)] == [0x100, 0x101]
        assert a.stats().rx_frames == 2


@pytest.mark.zenoh
def test_a_lost_peer_clears_the_matching_status() -> None:
    port = free_tcp_port()
    with zb.ZenohBus("match", listen=[tcp_endpoint(port)]) as a:
        b = zb.ZenohBus("match", connect=[tcp_endpoint(port)])
        assert a.wait_for_peer(5)
        b.shutdown()
        # No subscriber left: wait_for_peer must say so (frames sent now would be lost).
        assert _until(lambda: not a.wait_for_peer(0))
