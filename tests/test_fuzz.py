"""Property-based fuzzing: decoders and protocol state machines on arbitrary input.

Every frame decoder (pdo, ftsensor, master feedback, the Zenoh wire format) raises nothing
but the project's own `HilError` subclasses on any frame or byte string; the emulated
drive and the CiA 402 state machine never raise on bus input and keep their invariants
(torque only in OPERATION ENABLED + CST + NMT operational, never beyond 0x6072; FAULT left
only by a fault-reset edge). Derandomized, so CI sees the same cases every run; the case
counts are set so the whole module stays well under a minute on the 2-vCPU runner.
"""

from __future__ import annotations

import contextlib
import functools
import struct
from collections.abc import Callable
from typing import Any

import can
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from hil.errors import HilError
from hil.fieldbus import ftsensor, pdo
from hil.fieldbus.cia402 import Cia402StateMachine, State, state_from_statusword
from hil.fieldbus.drive import DriveConfig, DriveHost, EmulatedDrive, JointSample
from hil.fieldbus.master import Feedback
from hil.transport import zenoh_bus as zb

FAST = settings(max_examples=3000, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=1000, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

_BASES = (0x000, 0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)
_NODE_IDS = st.sampled_from([0, 1, 2, 3, 5, 6, 0x7F])
can_ids = st.one_of(
    st.builds(lambda b, n: b + n, st.sampled_from(_BASES), _NODE_IDS),
    st.sampled_from([0x000, 0x080, 0x110, 0x020, 0x025, 0x026, 0x77F]),
    st.integers(0, 0x7FF),
    st.integers(0, 0x1FFFFFFF),
)


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    is_fd = draw(st.booleans()) if draw(st.integers(0, 9)) == 0 else False
    data = draw(st.binary(max_size=64 if is_fd else 8))
    can_id = draw(can_ids)
    return can.Message(arbitration_id=can_id, data=data, is_fd=is_fd,
                       is_extended_id=can_id > 0x7FF or draw(st.integers(0, 19)) == 0,
                       is_remote_frame=draw(st.integers(0, 19)) == 0,
                       is_error_frame=draw(st.integers(0, 29)) == 0)


def _only_hil_errors(fn: Callable[[], Any]) -> None:
    with contextlib.suppress(HilError):
        fn()


_DECODERS: list[Callable[[can.Message], Any]] = [
    pdo.decode_sync, pdo.decode_rpdo1, pdo.decode_tpdo1, pdo.decode_tpdo2,
    pdo.decode_heartbeat, pdo.decode_emcy, pdo.decode_nmt, pdo.decode_fd_tpdo,
    lambda m: pdo.decode_fd_command(m, 6), lambda m: pdo.decode_fd_command_slot(m, 2, 6),
    ftsensor.decode_ft_a, ftsensor.decode_ft_b,
]


@FAST
@given(frames())
def test_pdo_and_ft_decoders_raise_only_frame_errors(msg: can.Message) -> None:
    for dec in _DECODERS:
        _only_hil_errors(functools.partial(dec, msg))


@FAST
@given(st.lists(frames(), max_size=12))
def test_controller_side_collectors(msgs: list[can.Message]) -> None:
    ft = ftsensor.FtDecoder(ftsensor.FtSensorConfig())
    fbs = [Feedback([1, 2], fd_packed=False, velocity_tpdo=True),
           Feedback([1, 2, 3, 4, 5, 6], fd_packed=True, velocity_tpdo=False)]
    for m in msgs:
        _only_hil_errors(functools.partial(ft.on_frame, m))
        for fb in fbs:
            _only_hil_errors(functools.partial(fb.on_frame, m))
    for fb in fbs:
        assert all(isinstance(s, State) for s in fb.states())


def _valid_wire(msg: can.Message) -> bytes:
    return zb.encode_frame(msg, 0x1122334455667788, 7, 123)


@st.composite
def wire_payloads(draw: st.DrawFn) -> bytes:
    choice = draw(st.integers(0, 2))
    if choice == 0:
        return draw(st.binary(max_size=120))
    good = pdo.encode_tpdo1(1, 0x27, draw(st.integers(-2**31, 2**31 - 1)), 5)
    raw = bytearray(_valid_wire(good))
    if choice == 2:
        raw = bytearray(zb.encode_batch([bytes(raw), _valid_wire(pdo.encode_sync())]))
    for _ in range(draw(st.integers(1, 4))):  # corrupt a few bytes, or cut / extend it
        op = draw(st.integers(0, 2))
        if op == 0 and raw:
            i = draw(st.integers(0, len(raw) - 1))
            raw[i] = draw(st.integers(0, 255))
        elif op == 1:
            raw = raw[:draw(st.integers(0, len(raw)))]
        else:
            raw += draw(st.binary(max_size=8))
    return bytes(raw)


@FAST
@given(wire_payloads())
def test_zenoh_wire_decoders_raise_only_frame_errors(payload: bytes) -> None:
    _only_hil_errors(lambda: zb.decode_frame(payload))

    def batch() -> None:
        for part in zb.split_batch(payload):
            _only_hil_errors(functools.partial(zb.decode_frame, part))

    _only_hil_errors(batch)


@FAST
@given(st.lists(st.one_of(st.integers(0, 0xFFFF), st.sampled_from(
    [0x06, 0x07, 0x0F, 0x02, 0x00, 0x80, 0x8F, "fault", "cycle"])), max_size=40),
    st.integers(0, 8))
def test_cia402_state_machine_invariants(ops: list[int | str], qs_option: int) -> None:
    sm = Cia402StateMachine(quick_stop_option=qs_option)
    sm.boot()
    for op in ops:
        before, prev_cw = sm.state, sm.last_cw
        if op == "fault":
            assert sm.fault() == 13 and sm.state == State.FAULT_REACTION_ACTIVE
        elif op == "cycle":
            sm.cycle()
        else:
            assert isinstance(op, int)
            t = sm.apply_controlword(op)
            assert t is None or 2 <= t <= 16
            if before == State.FAULT and sm.state != State.FAULT:
                assert t == 15 and op & 0x80 and not prev_cw & 0x80  # only a rising edge
            if before in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
                assert sm.state == before
        assert sm.torque_enabled == (sm.state == State.OPERATION_ENABLED)
        assert state_from_statusword(sm.statusword()) == sm.state


def _sdo_frames(node: int) -> st.SearchStrategy[can.Message]:
    """SDO requests to the drive: arbitrary commands on the objects it serves."""
    idx = st.sampled_from([0x1000, 0x1016, 0x1017, 0x1018, 0x6040, 0x6060, 0x6071, 0x6072,
                           0x6076, 0x605A, 0x608F, 0x1600, 0x2000])
    return st.builds(
        lambda cmd, i, sub, val: can.Message(
            arbitration_id=0x600 + node, is_extended_id=False,
            data=struct.pack("<BHB", cmd, i, sub) + val),
        st.sampled_from([0x23, 0x27, 0x2B, 0x2F, 0x40, 0x21, 0x60, 0x80, 0xA0, 0x00]),
        idx, st.integers(0, 4), st.binary(min_size=4, max_size=4))


@st.composite
def drive_inputs(draw: st.DrawFn) -> list[Any]:
    node = 3
    item = st.one_of(
        frames(),
        _sdo_frames(node),
        st.builds(lambda cw, tq: pdo.encode_rpdo1(node, cw, tq),
                  st.sampled_from([0x06, 0x07, 0x0F, 0x02, 0x00, 0x80, 0x8F]) | st.integers(0, 0xFFFF),
                  st.integers(-32768, 32767)),
        st.just(pdo.encode_nmt(pdo.NMT_START, 0)),
        st.sampled_from(["sync", "tick", "enable", "heartbeat"]),
    )
    return draw(st.lists(item, max_size=60))


_DRIVE = EmulatedDrive(DriveConfig(node_id=3, max_torque_permille=800, rpdo_timeout_syncs=2,
                                   sync_timeout_ms=8, master_node_id=0x7F,
                                   master_heartbeat_ms=5))


@SLOW
@given(drive_inputs(), st.integers(0, 0xFFFF))
def test_drive_never_raises_and_torque_invariants(items: list[Any], sample_pos: int) -> None:
    d = _DRIVE
    d.start()  # power-on values: one LocalNode reused, each example starts from boot
    d.mode = 10
    host = DriveHost([d])
    now = 0
    for it in items:
        now += 1_000_000
        if it == "enable":  # a master's set-up + enable sequence, so fuzzing reaches torque
            d.mode = 10  # what the master's SDO write of 0x6060 does
            for m in (pdo.encode_nmt(pdo.NMT_START, 0), pdo.encode_rpdo1(3, 0x06, 0)):
                host.on_frame(m, now)
            d.latch(now)
            host.on_frame(pdo.encode_rpdo1(3, 0x0F, 900), now)
            d.latch(now)
        elif it == "heartbeat":
            host.on_frame(pdo.encode_heartbeat(0x7F, pdo.HB_OPERATIONAL), now)
        elif it == "tick":
            host.tick(now)
        elif it == "sync":
            host.tick(now)
            torque = d.latch()
            if torque:
                event("torque applied")
                assert d.state == State.OPERATION_ENABLED and d.mode == 10
                assert d.nmt_state == pdo.HB_OPERATIONAL
            assert abs(torque) <= d.max_torque_permille
            for m in d.sample(JointSample(sample_pos, -sample_pos)):
                assert not m.is_error_frame
        else:
            assert isinstance(it, can.Message)
            out = host.on_frame(it, now)
            assert all(isinstance(m, can.Message) for m in out)
            ok, _ = host.check_sync(it) if it.arbitration_id == pdo.SYNC_ID else (True, [])
            assert isinstance(ok, bool)
        assert state_from_statusword(d.statusword) == d.state
    if d.fault_log:
        event(f"fault 0x{d.fault_log[0][1]:04X}")


def _enable_like_a_master(d: EmulatedDrive, host: DriveHost) -> int:
    """Boot -> OPERATION ENABLED over the wire (SDO 0x6060 = 10, NMT start, controlwords 6,
    7, 15 at successive SYNCs, the master's heartbeat each cycle); returns the time, ns."""
    now = 0
    sdo_mode = can.Message(arbitration_id=0x603, is_extended_id=False,
                           data=struct.pack("<BHBb3x", 0x2F, 0x6060, 0, 10))
    host.on_frame(sdo_mode, now)
    host.on_frame(pdo.encode_nmt(pdo.NMT_START, 0), now)
    for cw in (0x06, 0x07, 0x0F):
        now += 1_000_000
        host.on_frame(pdo.encode_heartbeat(0x7F, pdo.HB_OPERATIONAL), now)
        host.on_frame(pdo.encode_rpdo1(3, cw, 0), now)
        host.tick(now)
        d.latch(now)
    return now


@st.composite
def enabled_drive_inputs(draw: st.DrawFn) -> list[Any]:
    """Fuzz that starts from OPERATION ENABLED: well-formed master cycles with any torque
    (drawn 5 times as often) mixed with arbitrary frames, SDO requests, RPDOs, ticks."""
    node = 3
    cycle = st.tuples(st.just("cycle"), st.integers(-32768, 32767))
    item = st.one_of(
        cycle, cycle, cycle, cycle, cycle,
        frames(),
        _sdo_frames(node),
        st.builds(lambda cw, tq: pdo.encode_rpdo1(node, cw, tq),
                  st.sampled_from([0x06, 0x07, 0x0F, 0x02, 0x00, 0x80, 0x8F]) | st.integers(0, 0xFFFF),
                  st.integers(-32768, 32767)),
        st.sampled_from(["sync", "tick", "heartbeat"]),
    )
    return draw(st.lists(item, min_size=5, max_size=60))


def test_drive_torque_invariants_from_operation_enabled() -> None:
    """Every example first reaches OPERATION ENABLED (asserted), so the torque invariants
    are checked under torque: applied torque only when enabled in CST and NMT operational,
    never above 0x6072, and exactly the commanded (clamped) value in a healthy cycle. The
    counts of examples and SYNCs with torque are asserted, not just reported."""
    counts = {"examples": 0, "with_torque": 0, "torque_syncs": 0, "exact": 0}

    @settings(max_examples=300, deadline=None, derandomize=True, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
    @given(enabled_drive_inputs(), st.integers(0, 0xFFFF))
    def run(items: list[Any], sample_pos: int) -> None:
        d = _DRIVE
        d.start()
        host = DriveHost([d])
        now = _enable_like_a_master(d, host)
        assert d.state == State.OPERATION_ENABLED and d.mode == 10
        assert d.nmt_state == pdo.HB_OPERATIONAL
        counts["examples"] += 1
        torque_seen = False
        lim = d.max_torque_permille
        for it in items:
            now += 1_000_000
            torque: int | None = None
            if isinstance(it, tuple):  # one well-formed master cycle commanding it[1]
                host.on_frame(pdo.encode_heartbeat(0x7F, pdo.HB_OPERATIONAL), now)
                host.on_frame(pdo.encode_rpdo1(3, 0x0F, it[1]), now)
                host.tick(now)
                torque = d.latch(now)
                if d.sm.torque_enabled and d.mode == 10 and d.nmt_state == pdo.HB_OPERATIONAL:
                    assert torque == max(-lim, min(lim, it[1]))
                    counts["exact"] += 1
            elif it == "heartbeat":
                host.on_frame(pdo.encode_heartbeat(0x7F, pdo.HB_OPERATIONAL), now)
            elif it == "tick":
                host.tick(now)
            elif it == "sync":
                host.tick(now)
                torque = d.latch()
            else:
                out = host.on_frame(it, now)
                assert all(isinstance(m, can.Message) for m in out)
            if torque is not None:
                assert abs(torque) <= lim
                if torque:
                    torque_seen = True
                    counts["torque_syncs"] += 1
                    assert d.state == State.OPERATION_ENABLED and d.mode == 10
                    assert d.nmt_state == pdo.HB_OPERATIONAL
                for m in d.sample(JointSample(sample_pos, -sample_pos)):
                    assert not m.is_error_frame
            assert state_from_statusword(d.statusword) == d.state
        counts["with_torque"] += torque_seen

    run()
    # Most examples put torque on (the old strategy: 1.6 % of 1000, ~16 checks); measured
    # (derandomized): 199 of 300 examples, 531 SYNCs with torque, 537 exact-value checks.
    assert counts["examples"] >= 300
    assert counts["with_torque"] >= 0.6 * counts["examples"], counts
    assert counts["torque_syncs"] >= 400 and counts["exact"] >= 400, counts
