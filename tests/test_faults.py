"""Fault injection (`hil.transport.faults`): each fault kind, seeding, events, the TOML plan format."""

from __future__ import annotations

import uuid
from collections import deque
from collections.abc import Sequence

import can
import pytest

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.transport.faults import FaultEvent, FaultPlan, FaultRule, FaultyBus


class ListBus(can.BusABC):
    """A bus that records what is sent and serves `feed`-ed frames to recv (no threads)."""

    def __init__(self) -> None:
        self.sent: list[can.Message] = []
        self.rx: deque[can.Message] = deque()
        super().__init__(channel="list")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.popleft() if self.rx else None), False


def rpdo(node: int, value: int = 0) -> can.Message:
    return pdo.encode_rpdo1(node, 0x0F, value)


def ids(frames: Sequence[can.Message | None]) -> list[int]:
    """Arbitration ids of received frames; a missing frame (recv timed out) fails the test."""
    out = []
    for m in frames:
        assert m is not None, f"expected a frame, got None in {frames!r}"
        out.append(m.arbitration_id)
    return out


def faulty(*rules: FaultRule, seed: int = 1) -> tuple[FaultyBus, ListBus, list[FaultEvent]]:
    inner = ListBus()
    events: list[FaultEvent] = []
    return FaultyBus(inner, FaultPlan(rules=rules), seed, on_event=events.append, name="t"), \
        inner, events


def test_drop_rate_and_seed_reproducible() -> None:
    def run(seed: int) -> list[int]:
        bus, inner, events = faulty(FaultRule("drop", ids=(0x201,), rate=0.1), seed=seed)
        for i in range(10_000):
            bus.send(rpdo(1, i % 1000))
        got = [pdo.decode_rpdo1(m)[2] for m in inner.sent]
        assert len(events) == 10_000 - len(got) == bus.stats()["drop"]
        return got

    a, b, c = run(7), run(7), run(8)
    assert a == b and a != c
    # Binomial(10000, 0.1): mean 1000, sd 30; 5 sd either side.
    assert 850 < 10_000 - len(a) < 1150


def test_drop_bursts_of_n_and_id_filter() -> None:
    bus, inner, events = faulty(FaultRule("drop", match=((0x200, 0x780),), rate=0.05, burst=4))
    sent = [rpdo(1, i) for i in range(2000)] + [pdo.encode_sync()]
    for m in sent[:-1]:
        bus.send(m)
    bus.send(pdo.encode_tpdo1(1, 0, 0, 0))  # 0x181: not matched, never dropped
    kept = {pdo.decode_rpdo1(m)[2] for m in inner.sent if m.arbitration_id == 0x201}
    lost = [i for i in range(2000) if i not in kept]
    runs, start = [], None
    for i in range(2001):
        if i in lost and start is None:
            start = i
        elif i not in lost and start is not None:
            runs.append(i - start)
            start = None
    triggers = [e for e in events if e.detail.startswith("dropped")]
    assert runs and all(r % 4 == 0 for r in runs)
    assert len(lost) == 4 * len(triggers) == len(events)
    assert inner.sent[-1].arbitration_id == 0x181


def test_delay_by_cycles_releases_after_the_sync() -> None:
    bus, inner, events = faulty(FaultRule("delay", ids=(0x201,), cycles=2, start_cycle=1,
                                          duration_cycles=1))
    bus.send(rpdo(1, 10))  # cycle 0: rule not active yet
    bus.send(pdo.encode_sync())  # cycle 1
    bus.send(rpdo(1, 11))  # delayed to cycle 3
    bus.send(rpdo(2, 0))
    bus.send(pdo.encode_sync())  # cycle 2
    bus.send(rpdo(1, 12))  # rule over (duration 1 cycle)
    bus.send(pdo.encode_sync())  # cycle 3: the delayed frame follows it
    assert ids(inner.sent) == [0x201, 0x080, 0x202, 0x080, 0x201, 0x080, 0x201]
    assert pdo.decode_rpdo1(inner.sent[-1])[2] == 11
    assert [(e.kind, e.cycle) for e in events] == [("delay", 1)]
    assert "cycle 3" in events[0].detail


def test_duplicate_and_reorder_exact_sequence() -> None:
    bus, inner, _ = faulty(FaultRule("duplicate", ids=(0x201,), copies=2))
    bus.send(rpdo(1, 5))
    bus.send(pdo.encode_sync())
    assert ids(inner.sent) == [0x201, 0x201, 0x201, 0x080]
    assert inner.sent[1] is not inner.sent[0] and inner.sent[1].data == inner.sent[0].data

    bus, inner, events = faulty(FaultRule("reorder", ids=(0x201,)))
    for m in (rpdo(1, 1), rpdo(2), pdo.encode_sync(), rpdo(1, 2), pdo.encode_sync()):
        bus.send(m)
    # Each 0x201 is held and goes out after the next frame: the second lands after its SYNC.
    assert ids(inner.sent) == [0x202, 0x201, 0x080, 0x080, 0x201]
    assert [e.kind for e in events] == ["reorder", "reorder"]
    bus.send(rpdo(3))
    assert ids(inner.sent)[-1] == 0x203


def test_corrupt_flips_exactly_n_bytes() -> None:
    bus, inner, events = faulty(FaultRule("corrupt", ids=(0x181,), n_bytes=3))
    orig = pdo.encode_tpdo1(1, 0x1237, 123456, -77)
    for _ in range(50):
        bus.send(orig)
    for m in inner.sent:
        diff = [i for i in range(8) if m.data[i] != orig.data[i]]
        assert len(diff) == 3 and m.dlc == 8
    assert bytes(orig.data) == pdo.encode_tpdo1(1, 0x1237, 123456, -77).data  # caller's frame untouched
    assert len(events) == 50 and events[0].detail.startswith("bytes ")


def test_wrong_dlc_random_and_fixed() -> None:
    bus, inner, _ = faulty(FaultRule("wrong_dlc", ids=(0x201,)))
    for _ in range(200):
        bus.send(rpdo(1, 3))
    lengths = {len(m.data) for m in inner.sent}
    assert 4 not in lengths and lengths <= set(range(9)) and len(lengths) >= 7
    assert all(m.dlc == len(m.data) for m in inner.sent)
    bus, inner, _ = faulty(FaultRule("wrong_dlc", ids=(0x201,), dlc=2))
    bus.send(rpdo(1, 3))
    assert bytes(inner.sent[0].data) == bytes(rpdo(1, 3).data[:2])
    with pytest.raises(Exception) as ei:
        pdo.decode_rpdo1(inner.sent[0])
    assert type(ei.value).__name__ == "FrameError"


def test_stray_and_error_frames_on_rx_per_cycle() -> None:
    bus, inner, events = faulty(
        FaultRule("stray", direction="rx", stray_ids=(0x201, 0x7E5), count=2, start_cycle=2),
        FaultRule("error_frame", direction="rx", error="bus_off", start_cycle=3,
                  duration_cycles=1))
    inner.rx.extend([pdo.encode_sync(), pdo.encode_tpdo1(1, 0, 0, 0), pdo.encode_sync(),
                     pdo.encode_sync()])
    got = []
    while (m := bus.recv(0)) is not None:
        got.append(m)
    # cycle 1: SYNC, TPDO; cycle 2: SYNC + 2 strays; cycle 3: SYNC + 2 strays + error frame.
    assert ids(got)[:3] == [0x080, 0x181, 0x080]
    assert set(ids(got[3:5])) <= {0x201, 0x7E5} and got[5].arbitration_id == 0x080
    assert got[-1].is_error_frame and got[-1].arbitration_id == 0x040
    assert [e.kind for e in events] == ["stray"] * 4 + ["error_frame"]
    assert [e.cycle for e in events] == [2, 2, 3, 3, 3]


def test_tx_sync_opens_cycles_for_rx_injection() -> None:
    """The controller sends the SYNC; its rx side still sees the cycle advance."""
    bus, _inner, events = faulty(FaultRule("stray", direction="rx", stray_ids=(0x123,)))
    bus.send(pdo.encode_sync())
    bus.send(pdo.encode_sync())
    got = [bus.recv(0), bus.recv(0), bus.recv(0)]
    assert ids(got[:2]) == [0x123, 0x123] and got[2] is None
    assert [e.cycle for e in events] == [1, 2]


def test_sync_loss_drops_only_syncs_and_cycles_still_count() -> None:
    bus, inner, events = faulty(FaultRule("sync_loss", start_cycle=3, duration_cycles=2))
    for _ in range(6):
        bus.send(rpdo(1))
        bus.send(pdo.encode_sync())
    assert ids(inner.sent).count(0x080) == 4 and ids(inner.sent).count(0x201) == 6
    assert [e.cycle for e in events] == [3, 4] and bus.cycle == 6


def test_silence_from_cycle_and_from_time() -> None:
    bus, inner, events = faulty(FaultRule("silence", direction="tx", start_cycle=2))
    for _ in range(4):
        bus.send(pdo.encode_sync())
        bus.send(rpdo(1))
    assert ids(inner.sent) == [0x080, 0x201]
    assert len(events) == 6 and all(e.kind == "silence" for e in events)

    now = [0]
    inner2 = ListBus()
    fb = FaultyBus(inner2, FaultPlan(rules=(FaultRule("silence", start_s=0.5),)),
                   clock_ns=lambda: now[0])
    fb.send(rpdo(1))
    now[0] = 499_999_999
    fb.send(rpdo(1))
    now[0] = 500_000_000
    fb.send(rpdo(1))
    inner2.rx.append(rpdo(2))
    assert len(inner2.sent) == 2 and fb.recv(0) is None


def test_virtual_bus_end_to_end() -> None:
    ch = f"faults-{uuid.uuid4().hex}"
    a = can.Bus(interface="virtual", channel=ch)
    b = can.Bus(interface="virtual", channel=ch)
    plan = FaultPlan(rules=(FaultRule("drop", direction="tx", ids=(0x202,)),), seed=3)
    fa = FaultyBus(a, plan)
    try:
        fa.send_batch([rpdo(1), rpdo(2), pdo.encode_sync()])
        got = [b.recv(1.0), b.recv(1.0), b.recv(0.05)]
        assert ids(got[:2]) == [0x201, 0x080] and got[2] is None
        b.send(rpdo(5))
        m = fa.recv(1.0)
        assert m is not None and m.arbitration_id == 0x205
        assert fa.stats()["drop"] == 1 and fa.stats()["cycle"] == 1
    finally:
        fa.shutdown()
        b.shutdown()


PLAN_TOML = """
[faults]
seed = 42
sync_ids = [0x080]

[[faults.rule]]
kind = "drop"
direction = "rx"
ids = [0x181, 0x182]
rate = 0.25
burst = 3
start_cycle = 100
duration_cycles = 50

[[faults.rule]]
kind = "stray"
stray_ids = [0x201]
match = [[0x200, 0x780]]
rate = 0.01

[[faults.rule]]
kind = "silence"
start_s = 2.5
"""


def test_plan_from_toml() -> None:
    plan = FaultPlan.from_toml(PLAN_TOML)
    assert plan.seed == 42 and plan.sync_ids == (0x080,)
    r0, r1, r2 = plan.rules
    assert r0 == FaultRule("drop", direction="rx", ids=(0x181, 0x182), rate=0.25, burst=3,
                           start_cycle=100, duration_cycles=50)
    assert r1.match == ((0x200, 0x780),) and r1.stray_ids == (0x201,)
    assert r2.kind == "silence" and r2.start_s == 2.5


@pytest.mark.parametrize(("toml", "field"), [
    ("[faults]\nsede = 1\n", "faults.sede"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nbrust = 3\n', "faults.rule[0].brust"),
    ('[faults]\n[[faults.rule]]\nkind = "corrupt"\nburst = 3\n', "faults.rule[0].burst"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nrate = "often"\n', "faults.rule[0].rate"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nrate = 1.5\n', "faults.rule[0].rate = 1.5: must be >= 0 and <= 1"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nrate = -0.1\n', "faults.rule[0].rate = -0.1"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nstart_s = inf\n', "faults.rule[0].start_s must be finite"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nduration_s = nan\n', "faults.rule[0].duration_s must be finite"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nstart_s = -1.0\n', "faults.rule[0].start_s = -1.0"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nstart_cycle = -3\n', "faults.rule[0].start_cycle = -3"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nprocess = "pump"\n', "faults.rule[0].process"),
    ('[faults\nseed = 1\n', "not valid TOML"),
    ('[faults]\n[[faults.rule]]\nkind = "explode"\n', "faults.rule[0].kind"),
    ('[faults]\n[[faults.rule]]\nkind = "stray"\n', "stray_ids"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\nids = [0x20000000]\n', "0x20000000"),
    ('[faults]\n[[faults.rule]]\nkind = "delay"\ncycles = 0\n', "cycles"),
    ('[faults]\n[[faults.rule]]\nkind = "drop"\ndirection = "up"\n', "direction"),
])
def test_plan_errors_name_the_field(toml: str, field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace("[", r"\[").replace("]", r"\]")):
        FaultPlan.from_toml(toml)


def test_event_message_is_readable() -> None:
    e = FaultEvent(3, 0, "can0", "tx", "drop", 0, 0x201, "dropped (burst of 1)")
    assert e.message() == "can0 tx cycle 3: drop 0x201 dropped (burst of 1)"


@pytest.mark.parametrize(("kw", "words"), [
    ({"kind": "nope"}, "kind 'nope'"),
    ({"kind": "drop", "direction": "up"}, "direction 'up'"),
    ({"kind": "drop", "rate": 1.5}, "rate 1.5"),
    ({"kind": "drop", "burst": 0}, "burst = 0"),
    ({"kind": "drop", "start_cycle": -1}, "start_cycle"),
    ({"kind": "drop", "duration_cycles": -1}, "duration_cycles"),
    ({"kind": "drop", "start_s": -1.0}, "start_s"),
    ({"kind": "drop", "duration_s": -0.5}, "duration_s"),
    ({"kind": "wrong_dlc", "dlc": 9}, "dlc 9"),
    ({"kind": "stray"}, "stray_ids is empty"),
    ({"kind": "error_frame", "error": "fire"}, "error 'fire'"),
    ({"kind": "drop", "ids": (0x2000_0000,)}, "0x20000000 outside"),
    ({"kind": "drop", "match": ((-1, 0x7FF),)}, "outside"),
])
def test_rule_refuses_bad_values_naming_them(kw: dict[str, object], words: str) -> None:
    with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
        FaultRule(**kw)  # type: ignore[arg-type]


@pytest.mark.parametrize(("toml", "words"), [
    ("[faults]\nspeed = 1\n", "faults.speed: unknown key"),
    ("[faults]\nrule = 3\n", "array of tables"),
    ("[faults]\nseed = 'x'\n", "seed must be an integer"),
    ("[faults]\nseed = true\n", "seed must be an integer"),
    ("[faults]\nsync_ids = ['a']\n", r"sync_ids\[0\] must be an integer"),
    ("[faults]\nrule = [1]\n", r"rule\[0\] must be a table"),
    ("[[faults.rule]]\nkind = 'zap'\n", r"rule\[0\].kind = 'zap'"),
    ("[[faults.rule]]\nkind = 'drop'\ncopies = 2\n", "copies: not a field of a 'drop' rule"),
    ("[[faults.rule]]\nkind = 'drop'\nids = 'x'\n", r"rule\[0\].ids must be a list of int"),
    ("[[faults.rule]]\nkind = 'drop'\nmatch = [[1]]\n", r"match\[0\] must be a list of 2 values"),
    ("[[faults.rule]]\nkind = 'drop'\nrate = 'often'\n", "rate must be a number"),
    ("[[faults.rule]]\nkind = 'drop'\nrate = true\n", "rate must be a number"),
    ("[[faults.rule]]\nkind = 'drop'\ndirection = 3\n", r"direction = 3: choose one of"),
    ("[[faults.rule]]\nkind = 'stray'\nstray_ids = [1]\nextended = 1\n", "extended must be true or false"),
    ("[[faults.rule]]\nkind = 'drop'\nburst = 1.5\n", "burst must be an integer"),
    ("[[faults.rule]]\nkind = 'drop'\nburst = 0\n", r"faults.rule\[0\].burst = 0: must be >= 1"),
    ("[faults\n", "not valid TOML"),
    ("[other]\nseed = 1\n", r"no \[faults\] table"),
])
def test_plan_refuses_bad_toml_naming_the_key(toml: str, words: str) -> None:
    with pytest.raises(ConfigError, match=words):
        FaultPlan.from_toml(toml)


def test_plan_from_a_file_and_a_dotted_table(tmp_path: object) -> None:
    from pathlib import Path

    p = Path(str(tmp_path)) / "plan.toml"
    p.write_text("[run.plant]\nseed = 5\nsync_ids = 128\n[[run.plant.rule]]\nkind = 'drop'\nids = 0x201\n")
    plan = FaultPlan.from_toml(p, table="run.plant")
    assert plan.seed == 5 and plan.sync_ids == (0x80,) and plan.rules[0].ids == (0x201,)


def test_time_windows_in_seconds() -> None:
    r = FaultRule("drop", start_s=1.0, duration_s=0.5)
    assert [r.active(0, t) for t in (0, 999_999_999, 1_000_000_000, 1_499_999_999, 1_500_000_000)] == \
        [False, False, True, True, False]
    only_for = FaultRule("drop", duration_s=0.25)  # from the start, for 0.25 s
    assert only_for.active(0, 249_999_999) and not only_for.active(0, 250_000_000)
    window = FaultRule("drop", start_cycle=2, duration_cycles=3)
    assert [window.active(c, 0) for c in range(6)] == [False, False, True, True, True, False]


def test_corrupt_of_an_empty_frame_and_wrong_dlc_of_classic_frames() -> None:
    bus, inner, events = faulty(FaultRule("corrupt", ids=(0x201,)))
    empty = can.Message(arbitration_id=0x201, is_extended_id=False, data=b"")
    bus.send(empty)
    assert inner.sent == [empty] and not events  # nothing to corrupt: passed unchanged
    # A length above 8 on a classical frame becomes 8 (or 0 if it already was 8).
    bus, inner, _ = faulty(FaultRule("wrong_dlc", ids=(0x201,), dlc=12))
    bus.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(4)))
    bus.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes(8)))
    assert [len(m.data) for m in inner.sent] == [8, 0]
