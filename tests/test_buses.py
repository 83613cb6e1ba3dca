"""Opening a layout's buses (hil/transport/buses.py) for each transport, and the bus set
that reads them as one stream (hil/transport/busset.py): frames cross between the plant's
and the controller's buses, and every configuration or transport failure is an error that
names the option, file, table or bus at fault."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import can
import pytest

from hil.errors import ConfigError, TransportError
from hil.fieldbus.layout import load_layout
from hil.transport.buses import TransportConfig, open_layout_buses, parse_channel_map
from hil.transport.busset import BusSet
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint

LAYOUT = load_layout("classical_3bus")  # three buses: can0, can1, can2
NAMES = ["can0", "can1", "can2"]


def _m(can_id: int) -> can.Message:
    return can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes([can_id & 0xFF]))


def test_transport_config_refuses_unknown_kinds_and_a_config_without_file() -> None:
    with pytest.raises(ConfigError, match=r"transport 'can': choose from \['zenoh', 'socketcan'"):
        TransportConfig(kind="can")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"transport 'config' needs --bus-config FILE\.toml"):
        TransportConfig(kind="config")


def test_parse_channel_map() -> None:
    assert parse_channel_map(None) == () and parse_channel_map("") == ()
    assert parse_channel_map("can0=vcan0, can1 = vcan7") == (("can0", "vcan0"), ("can1", "vcan7"))
    with pytest.raises(ConfigError, match=r"--channels 'can0=vcan0,can1': expected bus=interface pairs"):
        parse_channel_map("can0=vcan0,can1")


def _exchange(plant: dict[str, can.BusABC], ctrl: dict[str, can.BusABC]) -> None:
    """Each controller bus reaches the plant's bus of the same name, and no other."""
    for i, name in enumerate(NAMES):
        ctrl[name].send(_m(0x100 + i))
    for i, name in enumerate(NAMES):
        got = plant[name].recv(5.0)
        assert got is not None and got.arbitration_id == 0x100 + i, name
        assert plant[name].recv(0.05) is None  # nothing from the other buses, not its own


def test_virtual_buses_of_two_nodes_talk_per_layout_bus() -> None:
    tc = TransportConfig(kind="virtual", virtual_prefix=f"tb{time.monotonic_ns()}")
    plant, prel = open_layout_buses(LAYOUT, tc, "plant")
    ctrl, crel = open_layout_buses(LAYOUT, tc, "controller")
    try:
        assert list(plant) == NAMES == list(ctrl)
        _exchange(plant, ctrl)
        plant["can1"].send(_m(0x7F))
        assert ctrl["can1"].recv(0.05) is not None and plant["can1"].recv(0.05) is None  # no echo
    finally:
        for b in (*plant.values(), *ctrl.values()):
            b.shutdown()
        prel()
        crel()


@pytest.mark.zenoh
def test_zenoh_plant_listens_controller_connects_one_key_per_bus() -> None:
    ep = tcp_endpoint(free_tcp_port())
    tc = TransportConfig(kind="zenoh", zenoh_endpoint=ep, key_prefix=f"hil/can/tb{time.monotonic_ns()}")
    plant, prel = open_layout_buses(LAYOUT, tc, "plant")
    try:
        ctrl, crel = open_layout_buses(LAYOUT, tc, "controller")
        try:
            for name in NAMES:
                assert ctrl[name].wait_for_peer(5), name  # type: ignore[attr-defined]
            _exchange(plant, ctrl)
        finally:
            for b in ctrl.values():
                b.shutdown()
            crel()
        # A second plant on the same endpoint cannot listen: the error names the endpoint.
        with pytest.raises(TransportError, match=f"zenoh: cannot listen on {ep}"):
            open_layout_buses(LAYOUT, tc, "plant")
    finally:
        for b in plant.values():
            b.shutdown()
        prel()


def test_socketcan_missing_interface_names_the_bus() -> None:
    tc = TransportConfig(kind="socketcan", socketcan_channels=(("can0", "hilnosuch0"),))
    with pytest.raises(TransportError, match=r"bus can0: could not open socketcan bus on channel 'hilnosuch0'"):
        open_layout_buses(LAYOUT, tc, "plant")


def _config(tmp_path: Path, text: str) -> TransportConfig:
    p = tmp_path / "buses.toml"
    p.write_text(text)
    return TransportConfig(kind="config", bus_config=str(p))


def test_bus_config_file_opens_each_table(tmp_path: Path) -> None:
    pre = f"tbc{time.monotonic_ns()}"
    tables = "".join(f'[buses.{n}]\ninterface = "virtual"\nchannel = "{pre}-{n}"\n' for n in NAMES)
    tc = _config(tmp_path, tables)
    plant, _ = open_layout_buses(LAYOUT, tc, "plant")
    ctrl, _ = open_layout_buses(LAYOUT, tc, "controller")
    try:
        _exchange(plant, ctrl)
    finally:
        for b in (*plant.values(), *ctrl.values()):
            b.shutdown()


def test_bus_config_file_errors_name_file_and_table(tmp_path: Path) -> None:
    missing = tmp_path / "none.toml"
    with pytest.raises(ConfigError, match=f"--bus-config {missing}: file not found"):
        open_layout_buses(LAYOUT, TransportConfig(kind="config", bus_config=str(missing)), "plant")
    with pytest.raises(ConfigError, match=r"--bus-config .*buses.toml: .*line 1"):
        open_layout_buses(LAYOUT, _config(tmp_path, "[buses.can0\n"), "plant")
    only_can0 = '[buses.can0]\ninterface = "virtual"\nchannel = "x0"\n'
    with pytest.raises(ConfigError, match=r"no \[buses.can1\] table for layout bus can1"):
        open_layout_buses(LAYOUT, _config(tmp_path, only_can0), "plant")
    typo = only_can0 + '[buses.can1]\ninterface = "virtual"\nchanel = "x1"\n'
    with pytest.raises(ConfigError, match=r"buses.can1: unknown key\(s\) \['chanel'\]"):
        open_layout_buses(LAYOUT, _config(tmp_path, typo), "plant")


# --------------------------------------------------------------------------- BusSet


class Broken(can.BusABC):
    """Fails every call it is asked to make, as a bus whose device went away."""

    def __init__(self, *, fail_recv: bool = False, fail_close: bool = False) -> None:
        self.fail_recv, self.fail_close = fail_recv, fail_close
        self.recv_calls = 0
        super().__init__(channel="broken")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanOperationError("device gone")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self.recv_calls += 1
        if self.fail_recv:
            raise can.CanOperationError("read failed")
        time.sleep(min(timeout or 0.0, 0.01))
        return None, False

    def shutdown(self) -> None:
        super().shutdown()
        if self.fail_close:
            raise OSError("close failed")


def test_bus_set_needs_a_bus() -> None:
    with pytest.raises(TransportError, match="at least one bus"):
        BusSet({})


def test_send_failures_name_the_bus_and_frame() -> None:
    bs = BusSet({"can3": Broken()})
    with pytest.raises(TransportError, match="bus can3: send of 0x1AB failed: device gone"):
        bs.send("can3", _m(0x1AB))
    with pytest.raises(TransportError, match=r"bus can3: send of 2 frame\(s\) failed: device gone"):
        bs.send_all("can3", [_m(1), _m(2)])
    bs.send_all("can3", [])  # nothing to send: no call, no error
    assert bs.sent == 0
    bs.close()


def test_a_failing_reader_is_logged_and_the_other_buses_go_on(caplog: pytest.LogCaptureFixture) -> None:
    ch = f"tbs{time.monotonic_ns()}"
    good = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
    bad = Broken(fail_recv=True, fail_close=True)
    bs = BusSet({"good": good, "bad": bad})
    try:
        with caplog.at_level(logging.ERROR, logger="hil.transport.busset"):
            assert bs.recv(0.0) is None  # starts the reader threads
            peer.send(_m(0x42))
            got = bs.recv(5.0)
            assert got is not None and got[0] == "good" and got[1].arbitration_id == 0x42
            deadline = time.monotonic() + 5
            while bad.recv_calls < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
        assert bad.recv_calls >= 2  # the failing reader retries instead of dying
        assert any(r.getMessage() == "bus bad: receive failed: read failed" for r in caplog.records)
        assert bs.received == 1
    finally:
        with caplog.at_level(logging.WARNING, logger="hil.transport.busset"):
            bs.close()  # Broken.shutdown raises: logged, the other buses still close
        peer.shutdown()
    assert any("bus shutdown failed: close failed" in r.getMessage() for r in caplog.records)
    with pytest.raises(can.CanOperationError):
        good.send(_m(1))  # closed by BusSet.close despite the failure before it
