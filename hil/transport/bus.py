"""Open any CAN bus from configuration: `BusSpec` (what a scenario / layout file says) and
`open_bus(spec)`, which goes through python-can's own configuration.

Fields the spec leaves unset (None) are filled by python-can exactly as `can.Bus()` does:
environment variables CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE / CAN_CONFIG (with the
`_<context>` suffix when `config_context` is set) and config files (~/can.conf, /etc/can.conf,
~/.can, ~/.canrc, section `[default]` or `[<config_context>]`). So a user with a PEAK, Kvaser
or gs_usb adapter changes only configuration: `interface = "pcan"`, `channel = "PCAN_USBBUS1"`.

The `zenoh` interface is this project's `ZenohBus` (registered as a `can.interface` entry
point); its endpoint fields are only valid with it. python-can's `udp_multicast` interface
is refused: it sends to a multicast group through the default route, off this host.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import can

from hil.errors import ConfigError, TransportError

log = logging.getLogger(__name__)

FORBIDDEN_INTERFACES = {
    "udp_multicast": "it sends every frame to a UDP multicast group through the default "
                     "route, off this host; use interface = \"zenoh\" (loopback TCP) or "
                     "\"virtual\" (in-process) instead",
}


@dataclass(frozen=True)
class BusSpec:
    """One bus, as configured. None = "not set here": python-can's env vars / config file /
    the interface's default decide."""

    interface: str | None = None  # "socketcan", "pcan", "kvaser", "gs_usb", "virtual", "zenoh", ...
    channel: str | int | None = None  # "vcan0", "PCAN_USBBUS1", 0, a Zenoh bus name
    bitrate: int | None = None  # nominal bit rate, bit/s
    fd: bool | None = None  # CAN FD
    data_bitrate: int | None = None  # CAN FD data-phase bit rate, bit/s
    receive_own_messages: bool | None = None
    # Zenoh only (interface "zenoh"): endpoints, mode, a user Zenoh config file (json5).
    zenoh_listen: tuple[str, ...] | None = None
    zenoh_connect: tuple[str, ...] | None = None
    zenoh_mode: str | None = None
    zenoh_config: str | None = None
    # python-can config section / env-var suffix (can.Bus's `config_context`).
    config_context: str | None = None
    # Interface-specific keyword arguments, passed through verbatim (sorted key/value pairs
    # so the spec stays hashable and frozen).
    extra: tuple[tuple[str, Any], ...] = ()

    @property
    def extra_kwargs(self) -> dict[str, Any]:
        return dict(self.extra)

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "bus") -> BusSpec:
        """From a TOML table, e.g. `[buses.arm] interface = "zenoh" channel = "arm"`.
        Unknown keys are errors naming the field; interface-specific options go into an
        `extra` sub-table."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{where}: expected a table of bus settings, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(known)} "
                              "(interface-specific options go in an [extra] table)")
        kw: dict[str, Any] = {}
        for key, value in data.items():
            field = f"{where}.{key}"
            if key in ("interface", "zenoh_mode", "zenoh_config", "config_context"):
                kw[key] = _typed(field, value, str)
            elif key == "channel":
                if isinstance(value, bool) or not isinstance(value, str | int):
                    raise ConfigError(f"{field}: expected a string or integer, got {value!r}")
                kw[key] = value
            elif key in ("bitrate", "data_bitrate"):
                v = _typed(field, value, int)
                if v <= 0:
                    raise ConfigError(f"{field}: bit rate must be > 0 bit/s, got {v}")
                kw[key] = v
            elif key in ("fd", "receive_own_messages"):
                kw[key] = _typed(field, value, bool)
            elif key in ("zenoh_listen", "zenoh_connect"):
                if isinstance(value, str):
                    value = [value]
                if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
                    raise ConfigError(f"{field}: expected a list of endpoint strings such as "
                                      f"[\"tcp/127.0.0.1:7447\"], got {value!r}")
                kw[key] = tuple(value)
            elif key == "extra":
                if not isinstance(value, Mapping):
                    raise ConfigError(f"{field}: expected a table of interface options")
                kw[key] = tuple(sorted(value.items()))
        spec = cls(**kw)
        spec.check(where)
        return spec

    def check(self, where: str = "bus") -> None:
        """Checks that need no python-can lookup (run again on the resolved interface)."""
        if self.interface in FORBIDDEN_INTERFACES:
            raise ConfigError(f"{where}.interface: {self.interface!r} is not allowed: "
                              f"{FORBIDDEN_INTERFACES[self.interface]}")
        if self.data_bitrate is not None and self.fd is False:
            raise ConfigError(f"{where}.data_bitrate is set but fd = false; set fd = true or "
                              "drop data_bitrate")
        clash = sorted(set(self.extra_kwargs) & ({f.name for f in fields(self)} | {"ignore_config"}))
        if clash:
            raise ConfigError(f"{where}.extra: {clash} are bus fields; set them directly")


def _typed(field: str, value: Any, typ: type) -> Any:
    # bool is an int in Python; a TOML `true` must not pass as a bit rate, nor 1 as fd.
    if isinstance(value, bool) != (typ is bool) or not isinstance(value, typ):
        raise ConfigError(f"{field}: expected {typ.__name__}, got {value!r}")
    return value


def resolve_config(spec: BusSpec, where: str = "bus") -> dict[str, Any]:
    """The keyword arguments python-can would use: the spec's fields over env vars and
    config files (python-can's `load_config`). Raises ConfigError for a missing, unknown
    or forbidden interface."""
    spec.check(where)
    given: dict[str, Any] = dict(spec.extra_kwargs)
    for name in ("interface", "channel", "bitrate", "fd", "data_bitrate", "receive_own_messages"):
        value = getattr(spec, name)
        if value is not None:
            given[name] = value
    zenoh_kw = {"listen": spec.zenoh_listen, "connect": spec.zenoh_connect,
                "mode": spec.zenoh_mode, "zenoh_config": spec.zenoh_config}
    zenoh_kw = {k: v for k, v in zenoh_kw.items() if v is not None}
    try:
        cfg = dict(can.util.load_config(config=given, context=spec.config_context))
    except can.CanInterfaceNotImplementedError as exc:
        if 'type "None"' in str(exc):
            raise ConfigError(f"{where}.interface is not set: set it in the bus spec, or set "
                              "CAN_INTERFACE, or add it to a python-can config file (~/.canrc)") from exc
        raise ConfigError(f"{where}.interface: {exc}; known interfaces: "
                          f"{sorted(i for i in can.VALID_INTERFACES if i not in FORBIDDEN_INTERFACES)}") from exc
    except ValueError as exc:
        raise ConfigError(f"{where}: python-can configuration rejected: {exc}") from exc
    interface = cfg.get("interface")
    if interface is None:
        raise ConfigError(f"{where}.interface is not set: set it in the bus spec, or set "
                          "CAN_INTERFACE, or add it to a python-can config file (~/.canrc)")
    if interface in FORBIDDEN_INTERFACES:
        raise ConfigError(f"{where}.interface: {interface!r} (from python-can's configuration) "
                          f"is not allowed: {FORBIDDEN_INTERFACES[interface]}")
    if zenoh_kw:
        if interface != "zenoh":
            raise ConfigError(f"{where}: zenoh_* fields {sorted(zenoh_kw)} are set but the "
                              f"interface is {interface!r}; they only apply to interface \"zenoh\"")
        cfg.update(zenoh_kw)
    return cfg


# Receive queue of a SocketCAN socket. The kernel default (net.core.rmem_default, ~208 KiB)
# holds only ~170-300 frames: a master that configures its buses one after the other over
# SDO does not read the others meanwhile, and in the emulated CI VM that took seconds; the
# queue overflowed and dropped a heartbeat that candump had. 4 MiB holds ~5000 frames.
SOCKETCAN_RCVBUF_BYTES = 4 << 20
_SO_RCVBUFFORCE = 33  # Linux: like SO_RCVBUF, past net.core.rmem_max (needs CAP_NET_ADMIN)


def grow_receive_buffer(sock: Any, nbytes: int = SOCKETCAN_RCVBUF_BYTES) -> int:
    """Ask for an `nbytes` receive queue on `sock` (forced past rmem_max when permitted, as
    candump -r does); returns the size the kernel granted (it reports twice what it keeps
    for bookkeeping). Never raises: a smaller queue still works."""
    import socket

    for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)
            break
        except OSError:
            continue
    try:
        return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    except OSError:
        return 0


def open_bus(spec: BusSpec, where: str = "bus") -> can.BusABC:
    """Open the bus a spec describes. Configuration mistakes raise ConfigError; a bus that
    cannot be opened (no such device, driver missing, port in use) raises TransportError.
    A SocketCAN bus gets a 4 MiB receive queue (`grow_receive_buffer`)."""
    cfg = resolve_config(spec, where)
    log.debug("%s: opening python-can bus %s", where, cfg)
    try:
        # ignore_config: resolve_config already merged env vars and files, with our checks.
        bus = can.Bus(ignore_config=True, **cfg)
        sock = getattr(bus, "socket", None) if cfg.get("interface") == "socketcan" else None
        if sock is not None:
            granted = grow_receive_buffer(sock)
            log.debug("%s: SocketCAN receive queue %d bytes", where, granted)
        return bus
    except ConfigError:
        raise
    except (can.CanError, OSError, ImportError, NotImplementedError) as exc:
        raise TransportError(
            f"{where}: could not open {cfg.get('interface')} bus on channel "
            f"{cfg.get('channel')!r}: {exc}. Check that the device exists and the "
            "driver is installed (for socketcan: `ip link show`).") from exc
