"""BusSpec parsing and open_bus: python-can's own configuration (env vars, config files),
the zenoh entry point, and the refusals (udp_multicast, unknown keys, misplaced fields)."""

from __future__ import annotations

import tomllib
import uuid
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus

from hil.errors import ConfigError, TransportError
from hil.transport.bus import BusSpec, open_bus, resolve_config
from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import free_tcp_port, tcp_endpoint


@pytest.fixture(autouse=True)
def _clean_can_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    # python-can reads these and ~/.canrc: isolate every test from the developer's machine
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG",
                "CAN_INTERFACE_ARM", "CAN_CHANNEL_ARM", "CAN_BITRATE_ARM", "CAN_CONFIG_ARM"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))


TOML = """
[buses.arm]
interface = "zenoh"
channel = "arm"
fd = true
bitrate = 1000000
data_bitrate = 5000000
zenoh_listen = ["tcp/127.0.0.1:7447"]

[buses.pcan]
interface = "pcan"
channel = "PCAN_USBBUS1"
bitrate = 1000000
[buses.pcan.extra]
f_clock_mhz = 80
"""


def test_from_toml_mapping() -> None:
    buses = tomllib.loads(TOML)["buses"]
    arm = BusSpec.from_mapping(buses["arm"], "buses.arm")
    assert arm == BusSpec(interface="zenoh", channel="arm", fd=True, bitrate=1_000_000,
                          data_bitrate=5_000_000, zenoh_listen=("tcp/127.0.0.1:7447",))
    pcan = BusSpec.from_mapping(buses["pcan"], "buses.pcan")
    assert pcan.extra_kwargs == {"f_clock_mhz": 80}
    hash(pcan)  # frozen and hashable, usable as a dict key


@pytest.mark.parametrize("table, match", [
    ({"interface": "virtual", "chanel": "x"}, r"buses\.b.*unknown key\(s\) \['chanel'\]"),
    ({"bitrate": "1M"}, r"buses\.b\.bitrate: expected int"),
    ({"bitrate": True}, r"buses\.b\.bitrate: expected int"),
    ({"bitrate": -5}, r"buses\.b\.bitrate: bit rate must be > 0"),
    ({"fd": 1}, r"buses\.b\.fd: expected bool"),
    ({"channel": 1.5}, r"buses\.b\.channel"),
    ({"zenoh_listen": [7447]}, r"buses\.b\.zenoh_listen"),
    ({"interface": "udp_multicast", "channel": "239.0.0.1"}, r"buses\.b\.interface.*not allowed.*multicast"),
    ({"fd": False, "data_bitrate": 2_000_000}, r"data_bitrate is set but fd = false"),
    ({"extra": {"bitrate": 5}}, r"buses\.b\.extra.*bus fields"),
])
def test_from_mapping_errors_name_the_field(table: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        BusSpec.from_mapping(table, "buses.b")


def test_open_virtual_by_config_only() -> None:
    ch = f"v-{uuid.uuid4().hex[:8]}"
    with open_bus(BusSpec(interface="virtual", channel=ch)) as a, \
            open_bus(BusSpec(interface="virtual", channel=ch)) as b:
        a.send(can.Message(arbitration_id=0x42, is_extended_id=False, data=b"hi"))
        got = b.recv(1.0)
        assert got is not None and bytes(got.data) == b"hi"


def test_env_vars_fill_unset_fields(monkeypatch: pytest.MonkeyPatch) -> None:
    ch = f"env-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", ch)
    monkeypatch.setenv("CAN_BITRATE", "500000")
    cfg = resolve_config(BusSpec())
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", ch, 500000)
    # the spec wins over the environment
    assert resolve_config(BusSpec(bitrate=250000))["bitrate"] == 250000
    with open_bus(BusSpec()) as bus:
        assert isinstance(bus, VirtualBus) and bus.channel_id == ch


def test_context_env_vars(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE_ARM", "virtual")
    monkeypatch.setenv("CAN_CHANNEL_ARM", "arm-bus")
    cfg = resolve_config(BusSpec(config_context="ARM"))
    assert (cfg["interface"], cfg["channel"]) == ("virtual", "arm-bus")


def test_config_file_is_honoured(tmp_path: Path) -> None:
    (tmp_path / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-file\n"
                                     "bitrate = 125000\n\n[arm]\ninterface = virtual\n"
                                     "channel = arm-file\n")
    cfg = resolve_config(BusSpec())
    assert (cfg["interface"], cfg["channel"], cfg["bitrate"]) == ("virtual", "from-file", 125000)
    assert resolve_config(BusSpec(config_context="arm"))["channel"] == "arm-file"


def test_udp_multicast_from_environment_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(ConfigError, match="not allowed"):
        open_bus(BusSpec(channel="239.74.163.2"))


def test_missing_and_unknown_interface() -> None:
    with pytest.raises(ConfigError, match="interface is not set"):
        open_bus(BusSpec(channel="x"))
    with pytest.raises(ConfigError, match=r"known interfaces.*socketcan"):
        open_bus(BusSpec(interface="nosuchcan", channel="x"))


def test_zenoh_fields_only_with_zenoh() -> None:
    with pytest.raises(ConfigError, match="only apply to interface \"zenoh\""):
        open_bus(BusSpec(interface="virtual", channel="x", zenoh_listen=("tcp/127.0.0.1:1",)))


def test_unopenable_bus_is_a_transport_error() -> None:
    # no such SocketCAN interface here (or AF_CAN unsupported at all): either way a
    # TransportError naming the bus, not a bare OSError
    with pytest.raises(TransportError, match=r"buses\.x: could not open socketcan bus"):
        open_bus(BusSpec(interface="socketcan", channel="nonexistent-can9"), "buses.x")


@pytest.mark.zenoh
def test_open_zenoh_through_spec() -> None:
    port = free_tcp_port()
    a_spec = BusSpec(interface="zenoh", channel="spec", fd=True, bitrate=1_000_000,
                     data_bitrate=5_000_000, zenoh_listen=(tcp_endpoint(port),))
    b_spec = BusSpec(interface="zenoh", channel="spec", fd=True, zenoh_connect=(tcp_endpoint(port),))
    with open_bus(a_spec) as a, open_bus(b_spec) as b:
        assert isinstance(a, ZenohBus) and isinstance(b, ZenohBus)
        assert a.fd and a.bitrate == 1_000_000 and a.data_bitrate == 5_000_000
        assert a.wait_for_peer(5) and b.wait_for_peer(5)
        a.send(can.Message(arbitration_id=1, is_fd=True, data=bytes(range(24)), is_extended_id=False))
        got = b.recv(2.0)
        assert got is not None and bytes(got.data) == bytes(range(24))
    with pytest.raises(ConfigError, match="not on loopback"):
        open_bus(BusSpec(interface="zenoh", channel="x", zenoh_connect=("tcp/10.1.2.3:7447",)))


def test_grow_receive_buffer_asks_for_a_deep_queue_and_never_raises() -> None:
    import os
    import socket

    from hil.transport.bus import SOCKETCAN_RCVBUF_BYTES, grow_receive_buffer

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        before = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        granted = grow_receive_buffer(s)
        assert granted == s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if os.geteuid() == 0:  # SO_RCVBUFFORCE: past net.core.rmem_max
            assert granted >= SOCKETCAN_RCVBUF_BYTES
        else:
            assert granted >= before

    class Closed:
        def setsockopt(self, *_a: object) -> None:
            raise OSError(9, "Bad file descriptor")

        def getsockopt(self, *_a: object) -> int:
            raise OSError(9, "Bad file descriptor")

    assert grow_receive_buffer(Closed()) == 0
