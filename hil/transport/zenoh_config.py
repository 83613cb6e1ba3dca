"""Build Zenoh session configurations that stay on loopback unless the user says otherwise.

Zenoh's defaults are made for a LAN: a peer listens on `tcp/[::]:0` (every interface),
scouts with UDP multicast and gossips peer addresses. The project's network rule is loopback
only, so `zenoh_config()` starts from an empty `zenoh.Config` and sets, explicitly:

- `mode` (`peer` by default; `client` or `router` when asked),
- `scouting/multicast/enabled = false` and `scouting/gossip/enabled = false`,
- `listen/endpoints` (which *replaces* the default `tcp/[::]:0` listener, also when empty)
  and `connect/endpoints`, each `tcp/127.0.0.1:<port>`, `tcp/[::1]:<port>`,
  `tcp/localhost:<port>` or `unixsock-stream/<path>`.

A user may pass a Zenoh config file (json5; routers, TLS, access control: the TLS issue
builds on this). Then the file is the configuration and our defaults are *not* applied,
except one: multicast scouting (and gossip) are switched off unless the file sets them
explicitly (`scouting/multicast/enabled: true` is honoured, a missing key is not a yes).
Endpoints passed next to a file replace the file's. Non-loopback endpoints are refused
unless `allow_remote=True` (the "bridge to a SocketCAN bus on another host" case).
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from hil.errors import ConfigError

MODES = ("peer", "client", "router")
# A free-standing default so two processes on one host find each other with no config.
DEFAULT_PORT = 7447
_LOCAL_HOSTS = ("localhost",)


@dataclass(frozen=True)
class ZenohEndpoints:
    """Where a session listens and whom it connects to (Zenoh locator strings)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """`tcp/127.0.0.1:<port>` (IPv6 hosts get brackets)."""
    if not 0 < port < 65536:
        raise ConfigError(f"zenoh endpoint port {port} is out of range 1..65535")
    if ":" in host:
        return f"tcp/[{host}]:{port}"
    return f"tcp/{host}:{port}"


def unix_endpoint(path: str | Path) -> str:
    """A unix-domain stream socket endpoint: no IP at all."""
    return f"unixsock-stream/{Path(path)}"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on `host` a moment ago (bind to port 0, read it, close).

    There is a small window in which another process can take it; tests use a fresh one per
    test so a clash shows as a clear "address in use" error, not as crosstalk.
    """
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def tcp_port_is_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for tcp/udp on 127.0.0.0/8, ::1 or localhost, and for unix sockets."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, sep, addr = locator.partition("/")
    if not sep:
        return False
    if proto == "unixsock-stream":
        return bool(addr)
    if proto not in ("tcp", "tls", "quic", "udp", "ws"):
        return False
    host = addr[1:].split("]", 1)[0] if addr.startswith("[") else addr.rsplit(":", 1)[0]
    if host in _LOCAL_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _as_tuple(endpoints: str | Iterable[str] | None) -> tuple[str, ...]:
    """Accept a list or a comma-separated string (python-can config files hold strings)."""
    if endpoints is None:
        return ()
    if isinstance(endpoints, str):
        return tuple(e.strip() for e in endpoints.split(",") if e.strip())
    return tuple(str(e) for e in endpoints)


def _check_endpoints(kind: str, endpoints: Sequence[str], allow_remote: bool) -> None:
    for e in endpoints:
        if "/" not in e:
            raise ConfigError(f"zenoh {kind} endpoint {e!r} must look like tcp/127.0.0.1:<port> "
                              "or unixsock-stream/<path>")
        if not allow_remote and not is_loopback_endpoint(e):
            raise ConfigError(
                f"zenoh {kind} endpoint {e!r} is not on loopback; the project only opens "
                "127.0.0.1 / ::1 / unix sockets. Pass allow_remote=True (or a Zenoh config "
                "file) to reach another host on purpose."
            )


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh config {key} = {value!r} rejected by Zenoh: {exc}") from exc


def _get(cfg: zenoh.Config, key: str) -> object:
    return json.loads(cfg.get_json(key))


def zenoh_config(
    *,
    mode: str | None = None,
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    config_file: str | Path | None = None,
    allow_remote: bool = False,
) -> zenoh.Config:
    """A `zenoh.Config` for one session, loopback-only by default (see the module docstring).

    `listen` / `connect`: endpoint lists (or comma-separated strings). `None` leaves the
    file's value (with a file) or sets an empty list (without one: no listener at all, never
    Zenoh's `tcp/[::]:0`). `mode`: peer (default), client or router.
    """
    if mode is not None and mode not in MODES:
        raise ConfigError(f"zenoh mode {mode!r} is not one of {MODES}")
    listen_t = None if listen is None else _as_tuple(listen)
    connect_t = None if connect is None else _as_tuple(connect)
    for kind, eps in (("listen", listen_t), ("connect", connect_t)):
        if eps is not None:
            _check_endpoints(kind, eps, allow_remote)

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"zenoh config file {path} does not exist")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise ConfigError(f"zenoh config file {path} is not a valid Zenoh config: {exc}") from exc
        # The one default kept over a user file: no multicast / gossip unless asked for.
        for key in ("scouting/multicast/enabled", "scouting/gossip/enabled"):
            if _get(cfg, key) is None:
                _insert(cfg, key, False)
    else:
        cfg = zenoh.Config()
        _insert(cfg, "mode", mode or "peer")
        _insert(cfg, "scouting/multicast/enabled", False)
        _insert(cfg, "scouting/gossip/enabled", False)
        listen_t = listen_t if listen_t is not None else ()
        connect_t = connect_t if connect_t is not None else ()
    if config_file is not None and mode is not None:
        _insert(cfg, "mode", mode)
    if listen_t is not None:
        _insert(cfg, "listen/endpoints", list(listen_t))
    if connect_t is not None:
        _insert(cfg, "connect/endpoints", list(connect_t))
    return cfg


def config_summary(cfg: zenoh.Config) -> dict[str, object]:
    """The settings this module cares about, read back from a config (for logs and tests)."""
    return {
        "mode": _get(cfg, "mode"),
        "listen": _get(cfg, "listen/endpoints"),
        "connect": _get(cfg, "connect/endpoints"),
        "multicast": _get(cfg, "scouting/multicast/enabled"),
        "gossip": _get(cfg, "scouting/gossip/enabled"),
    }


def default_endpoints(port: int = DEFAULT_PORT) -> ZenohEndpoints:
    """No endpoints given: the first bus on the host listens on 127.0.0.1:port, later ones
    connect to it. Racy by nature (two processes probing at once); pass explicit endpoints
    for anything but a quick try."""
    ep = tcp_endpoint(port)
    if tcp_port_is_free(port):
        return ZenohEndpoints(listen=(ep,))
    return ZenohEndpoints(connect=(ep,))
