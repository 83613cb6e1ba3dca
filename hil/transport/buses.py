"""Open the buses of a layout for one HIL process, from a transport choice.

The layout names its buses ("can0", "can1", ...); the transport says what carries them:
- `zenoh`: one Zenoh session per process on loopback (multicast scouting and gossip off,
  explicit endpoints, see `hil.transport.zenoh_config`); the plant listens, the controller
  connects; each layout bus is one key expression `hil/can/<run>/<bus>`. A user Zenoh
  config file (routers, TLS, ACL) is the rest of the configuration; its endpoints are
  replaced by the run's (the plant listens, the controller connects).
- `socketcan`: each layout bus maps to an interface (`can0=vcan0` by default, or real
  `can0`); CAN FD buses are opened with `fd=True`.
- `virtual`: python-can's in-process bus, for both nodes in one process (tests).
- `config`: a TOML file with one `[buses.<name>]` table per layout bus, passed to
  python-can verbatim (`hil.transport.bus.BusSpec`): PEAK, Kvaser, gs_usb... by config only.
"""

from __future__ import annotations

import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can

from hil.errors import ConfigError, TransportError
from hil.fieldbus.layout import Layout
from hil.transport.bus import BusSpec, open_bus

TransportKind = Literal["zenoh", "socketcan", "virtual", "config"]
TRANSPORTS: tuple[str, ...] = ("zenoh", "socketcan", "virtual", "config")
ZENOH_TRANSPORTS: tuple[str, ...] = ("lowlatency", "universal")  # hil.transport.zenoh_config
Role = Literal["plant", "controller"]


@dataclass(frozen=True)
class TransportConfig:
    kind: TransportKind = "zenoh"
    zenoh_endpoint: str = "tcp/127.0.0.1:7447"  # the plant listens here, the controller connects
    zenoh_config: str | None = None  # a user Zenoh json5 file (replaces the endpoint)
    # Zenoh's lowlatency unicast transport; None: on, or the user file's setting
    zenoh_lowlatency: bool | None = None
    key_prefix: str = "hil/can"  # Zenoh key prefix; a run id keeps parallel runs apart
    socketcan_channels: tuple[tuple[str, str], ...] = ()  # layout bus -> interface; default vcanN
    bus_config: str | None = None  # TOML with [buses.<name>] tables (kind "config")
    virtual_prefix: str = "hil"  # python-can virtual channel prefix
    extra: tuple[tuple[str, str], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.kind not in TRANSPORTS:
            raise ConfigError(f"transport {self.kind!r}: choose from {list(TRANSPORTS)}")
        if self.kind == "config" and not self.bus_config:
            raise ConfigError("transport 'config' needs --bus-config FILE.toml with [buses.<name>] tables")


def parse_channel_map(text: str | None) -> tuple[tuple[str, str], ...]:
    """`can0=vcan0,can1=vcan1` -> (("can0", "vcan0"), ("can1", "vcan1"))."""
    if not text:
        return ()
    out = []
    for item in text.split(","):
        if "=" not in item:
            raise ConfigError(f"--channels {text!r}: expected bus=interface pairs like can0=vcan0")
        a, b = item.split("=", 1)
        out.append((a.strip(), b.strip()))
    return tuple(out)


def open_layout_buses(layout: Layout, tc: TransportConfig, role: Role
                      ) -> tuple[dict[str, can.BusABC], Callable[[], None]]:
    """The layout's buses for this process, and a function that releases what they share."""
    buses: dict[str, can.BusABC] = {}
    if tc.kind == "zenoh":
        import zenoh

        from hil.transport.zenoh_bus import ZenohBus
        from hil.transport.zenoh_config import zenoh_config

        ll = tc.zenoh_lowlatency
        # The plant listens on the endpoint, the controller connects to it, also with a
        # user file (its TLS / ACL settings are kept, its endpoints replaced): both
        # processes of a run get the same file, and two listeners on one port cannot work.
        ep = [tc.zenoh_endpoint]
        listen, connect = (ep, []) if role == "plant" else ([], ep)
        cfg = zenoh_config(config_file=tc.zenoh_config, listen=listen, connect=connect,
                           lowlatency=ll)
        try:
            session = zenoh.open(cfg)
        except zenoh.ZError as exc:
            what = "listen on" if role == "plant" else "connect to"
            raise TransportError(f"zenoh: cannot {what} {tc.zenoh_endpoint} ({exc}); "
                                 "pick another endpoint or check the TLS files") from None
        for b in layout.buses:
            buses[b.name] = ZenohBus(channel=b.name, session=session, key_prefix=tc.key_prefix,
                                     fd=b.fd)
        return buses, session.close
    if tc.kind == "socketcan":
        chans = dict(tc.socketcan_channels)
        for i, b in enumerate(layout.buses):
            spec = BusSpec(interface="socketcan", channel=chans.get(b.name, f"vcan{i}"), fd=b.fd)
            buses[b.name] = open_bus(spec, where=f"bus {b.name}")
        return buses, lambda: None
    if tc.kind == "virtual":
        for b in layout.buses:
            buses[b.name] = open_bus(BusSpec(interface="virtual", channel=f"{tc.virtual_prefix}-{b.name}",
                                             receive_own_messages=False), where=f"bus {b.name}")
        return buses, lambda: None
    assert tc.bus_config is not None
    path = Path(tc.bus_config)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--bus-config {path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--bus-config {path}: {exc}") from None
    tables: Mapping[str, object] = data.get("buses", {})
    for b in layout.buses:
        if b.name not in tables:
            raise ConfigError(f"--bus-config {path}: no [buses.{b.name}] table for layout bus {b.name}")
        spec = BusSpec.from_mapping(tables[b.name], where=f"buses.{b.name}")  # type: ignore[arg-type]
        buses[b.name] = open_bus(spec, where=f"buses.{b.name}")
    return buses, lambda: None
