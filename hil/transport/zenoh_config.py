"""Build Zenoh session configurations that stay on loopback unless the user says otherwise.

Zenoh's defaults are made for a LAN: a peer listens on `tcp/[::]:0` (every interface),
scouts with UDP multicast and gossips peer addresses. The project's network rule is loopback
only, so `zenoh_config()` starts from an empty `zenoh.Config` and sets, explicitly:

- `mode` (`peer` by default; `client` or `router` when asked),
- `scouting/multicast/enabled = false` and `scouting/gossip/enabled = false`,
- `listen/endpoints` (which *replaces* the default `tcp/[::]:0` listener, also when empty)
  and `connect/endpoints`, each `tcp/127.0.0.1:<port>`, `tcp/[::1]:<port>`,
  `tcp/localhost:<port>` or `unixsock-stream/<path>`.

- `transport/unicast/lowlatency = true` with `transport/unicast/qos/enabled = false`
  (Zenoh requires QoS off for it): `put()` writes the sample to the socket on the caller's
  thread instead of handing it to Zenoh's batching pipeline and its transmit thread. On
  this VM that halved `put()` (160 -> 83 us median) and made lock-step 1.2x faster
  (docs/performance.md, 2026-12-16). The mode is negotiated per link: a peer without it
  falls back to Zenoh's default ("universal") transport, and frames still flow. It drops
  Zenoh priorities, which nothing here uses. Zenoh 1.10's lowlatency link lost a sample of
  56 kB or more sent back to back with others, and every sample after it in the burst
  (48 kB passed), so ZenohBus keeps every sample under `zenoh_bus.MAX_SAMPLE_BYTES`.
  `lowlatency=False` gives Zenoh's default transport (`--zenoh-transport universal`).

A user may pass a Zenoh config file (json5; routers, TLS, access control: the TLS issue
builds on this). Then the file is the configuration and our defaults are *not* applied,
except one: multicast scouting (and gossip) are switched off unless the file sets them
explicitly (`scouting/multicast/enabled: true` is honoured, a missing key is not a yes).
Endpoints passed next to a file replace the file's; the file's transport mode is kept
unless `lowlatency` is passed explicitly. Non-loopback endpoints are refused unless
`allow_remote=True` (the "bridge to a SocketCAN bus on another host" case).

TLS and access control (docs/security.md): `tls_root_ca` (the CA that signs the peers),
`tls_cert` / `tls_key` (this session's certificate and key, used both to listen and, with
`mtls=True`, to authenticate when connecting) set `transport/link/tls/*`; endpoints are
then `tls/127.0.0.1:<port>`. `access_control` is a Zenoh ACL table (`acl_allow_keys`
builds the usual one: default deny, allow put/subscribe on the CAN keys for the listed
certificate common names).
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Iterable, Mapping, Sequence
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


def check_endpoint(what: str, endpoint: str) -> None:
    """Refuse a malformed locator (no protocol, a port that is not 1..65535) with a message,
    before Zenoh refuses it with a traceback."""
    locator = endpoint.split("#", 1)[0].split("?", 1)[0]
    proto, sep, addr = locator.partition("/")
    if not sep or not addr:
        raise ConfigError(f"{what} {endpoint!r} must look like tcp/127.0.0.1:<port> "
                          "or unixsock-stream/<path>")
    if proto in ("tcp", "tls", "quic", "udp", "ws"):
        port = addr.rsplit(":", 1)[1] if ":" in addr else ""
        if not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"{what} {endpoint!r}: port {port!r} is not a number in 1..65535")
    elif proto != "unixsock-stream":
        raise ConfigError(f"{what} {endpoint!r}: protocol {proto!r} is not one of tcp, tls, "
                          "quic, udp, ws, unixsock-stream")


def _check_endpoints(kind: str, endpoints: Sequence[str], allow_remote: bool) -> None:
    for e in endpoints:
        check_endpoint(f"zenoh {kind} endpoint", e)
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


def acl_allow_keys(
    cert_common_names: Sequence[str],
    key_exprs: Sequence[str] = ("hil/can/**",),
    *,
    messages: Sequence[str] = ("put", "declare_subscriber"),
) -> dict[str, object]:
    """A Zenoh 1.x `access_control` table: deny by default, allow `messages` on `key_exprs`
    both ways for peers whose TLS certificate common name is one of `cert_common_names`."""
    if not cert_common_names:
        raise ConfigError("acl_allow_keys needs at least one certificate common name")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [{"id": "hil_can", "permission": "allow", "flows": ["ingress", "egress"],
                   "messages": list(messages), "key_exprs": list(key_exprs)}],
        "subjects": [{"id": "hil_rig", "cert_common_names": list(cert_common_names)}],
        "policies": [{"id": "hil_rig_can", "rules": ["hil_can"], "subjects": ["hil_rig"]}],
    }


def _existing_file(what: str, path: str | Path) -> str:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"zenoh {what} {p} does not exist (PEM file expected)")
    return str(p)


def _apply_tls(cfg: zenoh.Config, root_ca: str | Path | None, cert: str | Path | None,
               key: str | Path | None, mtls: bool, verify_name: bool,
               endpoints: Sequence[str]) -> None:
    if (cert is None) != (key is None):
        raise ConfigError("zenoh TLS: give tls_cert and tls_key together (one PEM each)")
    uses_tls = any(e.startswith("tls/") for e in endpoints)
    if root_ca is None and cert is None and not mtls:
        if uses_tls:
            raise ConfigError("zenoh tls/ endpoint without tls_root_ca: pass the CA that "
                              "signed the peers' certificates (and tls_cert/tls_key to listen)")
        return
    if root_ca is None:
        raise ConfigError("zenoh TLS: tls_root_ca is required to verify the other side")
    if mtls and cert is None:
        raise ConfigError("zenoh mTLS: tls_cert and tls_key are required (the client "
                          "authenticates with them)")
    prefix = "transport/link/tls/"
    _insert(cfg, prefix + "root_ca_certificate", _existing_file("tls_root_ca", root_ca))
    if cert is not None and key is not None:
        c, k = _existing_file("tls_cert", cert), _existing_file("tls_key", key)
        # One identity for both roles: a session may listen and connect.
        _insert(cfg, prefix + "listen_certificate", c)
        _insert(cfg, prefix + "listen_private_key", k)
        _insert(cfg, prefix + "connect_certificate", c)
        _insert(cfg, prefix + "connect_private_key", k)
    _insert(cfg, prefix + "enable_mtls", bool(mtls))
    _insert(cfg, prefix + "verify_name_on_connect", bool(verify_name))


# long function: every Zenoh setting the project fixes, each with why, in one place.
def zenoh_config(
    *,
    mode: str | None = None,
    listen: str | Iterable[str] | None = None,
    connect: str | Iterable[str] | None = None,
    config_file: str | Path | None = None,
    allow_remote: bool = False,
    tls_root_ca: str | Path | None = None,
    tls_cert: str | Path | None = None,
    tls_key: str | Path | None = None,
    mtls: bool = False,
    tls_verify_name: bool = True,
    access_control: Mapping[str, object] | None = None,
    lowlatency: bool | None = None,
) -> zenoh.Config:
    """A `zenoh.Config` for one session, loopback-only by default (see the module docstring).

    `listen` / `connect`: endpoint lists (or comma-separated strings). `None` leaves the
    file's value (with a file) or sets an empty list (without one: no listener at all, never
    Zenoh's `tcp/[::]:0`). `mode`: peer (default), client or router.
    `tls_*`, `mtls`, `access_control`: see the module docstring and docs/security.md;
    `tls_verify_name` checks the listener's certificate names the host it was reached at
    (127.0.0.1 / localhost in the certificate's subjectAltName).
    `lowlatency`: Zenoh's lowlatency unicast transport (None: on without a file, the file's
    setting with one).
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
        if lowlatency is None:
            lowlatency = True
    if lowlatency is not None:
        _insert(cfg, "transport/unicast/lowlatency", bool(lowlatency))
        # Zenoh refuses lowlatency with QoS on; universal keeps Zenoh's default (QoS on).
        _insert(cfg, "transport/unicast/qos/enabled", not lowlatency)
    if config_file is not None and mode is not None:
        _insert(cfg, "mode", mode)
    if listen_t is not None:
        _insert(cfg, "listen/endpoints", list(listen_t))
    if connect_t is not None:
        _insert(cfg, "connect/endpoints", list(connect_t))
    # With a file, its own transport/link/tls section may hold the TLS settings.
    tls_eps = () if config_file is not None else (*(listen_t or ()), *(connect_t or ()))
    _apply_tls(cfg, tls_root_ca, tls_cert, tls_key, mtls, tls_verify_name, tls_eps)
    if access_control is not None:
        _insert(cfg, "access_control", dict(access_control))
    return cfg


def security_summary(cfg: zenoh.Config) -> dict[str, object]:
    """TLS and ACL settings read back from a config (logs, tests)."""
    tls = _get(cfg, "transport/link/tls")
    acl = _get(cfg, "access_control")
    tls_d = tls if isinstance(tls, dict) else {}
    acl_d = acl if isinstance(acl, dict) else {}
    return {
        "root_ca": tls_d.get("root_ca_certificate"),
        "cert": tls_d.get("listen_certificate"),
        "mtls": tls_d.get("enable_mtls"),
        "acl": acl_d.get("enabled"),
        "acl_default": acl_d.get("default_permission"),
    }


def config_summary(cfg: zenoh.Config) -> dict[str, object]:
    """The settings this module cares about, read back from a config (for logs and tests)."""
    return {
        "mode": _get(cfg, "mode"),
        "listen": _get(cfg, "listen/endpoints"),
        "connect": _get(cfg, "connect/endpoints"),
        "multicast": _get(cfg, "scouting/multicast/enabled"),
        "gossip": _get(cfg, "scouting/gossip/enabled"),
        "lowlatency": _get(cfg, "transport/unicast/lowlatency"),
        "qos": _get(cfg, "transport/unicast/qos/enabled"),
    }


def default_endpoints(port: int = DEFAULT_PORT) -> ZenohEndpoints:
    """No endpoints given: the first bus on the host listens on 127.0.0.1:port, later ones
    connect to it. Racy by nature (two processes probing at once); pass explicit endpoints
    for anything but a quick try."""
    ep = tcp_endpoint(port)
    if tcp_port_is_free(port):
        return ZenohEndpoints(listen=(ep,))
    return ZenohEndpoints(connect=(ep,))
