"""Loopback-only Zenoh configs: what the builder writes, how a user file is treated, and an
`ss` check of the sockets a process with several Zenoh buses really opens."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil.errors import ConfigError
from hil.transport.zenoh_config import (
    config_summary,
    free_tcp_port,
    is_loopback_endpoint,
    tcp_endpoint,
    unix_endpoint,
    zenoh_config,
)


def test_defaults_are_loopback_and_silent() -> None:
    s = config_summary(zenoh_config(listen=[tcp_endpoint(7001)], connect="tcp/127.0.0.1:7002"))
    assert s == {"mode": "peer", "listen": ["tcp/127.0.0.1:7001"],
                 "connect": ["tcp/127.0.0.1:7002"], "multicast": False, "gossip": False,
                 "lowlatency": True, "qos": False}


def test_lowlatency_transport_default_and_choice(tmp_path: Path) -> None:
    # Our own configs take the lowlatency transport (Zenoh refuses it with QoS on).
    universal = config_summary(zenoh_config(lowlatency=False))
    assert (universal["lowlatency"], universal["qos"]) == (False, True)
    # A user file keeps its own transport unless asked; Zenoh's default is universal.
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer" }')
    s = config_summary(zenoh_config(config_file=f))
    assert (s["lowlatency"], s["qos"]) == (False, True)
    f.write_text('{ transport: { unicast: { lowlatency: true, qos: { enabled: false } } } }')
    s = config_summary(zenoh_config(config_file=f))
    assert (s["lowlatency"], s["qos"]) == (True, False)
    s = config_summary(zenoh_config(config_file=f, lowlatency=False))
    assert (s["lowlatency"], s["qos"]) == (False, True)


def test_no_endpoints_replaces_zenohs_wildcard_listener() -> None:
    # Zenoh's own default would be {"peer": ["tcp/[::]:0"]}: every interface.
    s = config_summary(zenoh_config())
    assert s["listen"] == [] and s["connect"] == []


def test_modes_and_bad_mode() -> None:
    assert config_summary(zenoh_config(mode="router"))["mode"] == "router"
    assert config_summary(zenoh_config(mode="client", connect=[tcp_endpoint(7447)]))["mode"] == "client"
    with pytest.raises(ConfigError, match="mode"):
        zenoh_config(mode="satellite")


@pytest.mark.parametrize("ep, ok", [
    ("tcp/127.0.0.1:7447", True), ("tcp/127.3.2.1:1", True), ("tcp/[::1]:7447", True),
    ("tcp/localhost:7447", True), ("unixsock-stream//tmp/x.sock", True),
    ("tcp/0.0.0.0:7447", False), ("tcp/[::]:0", False), ("tcp/192.168.1.5:7447", False),
    ("udp/224.0.0.224:7446", False), ("tcp/example.com:7447", False), ("bogus", False),
])
def test_loopback_classification(ep: str, ok: bool) -> None:
    assert is_loopback_endpoint(ep) is ok


def test_non_loopback_refused_unless_allowed() -> None:
    with pytest.raises(ConfigError, match="not on loopback"):
        zenoh_config(listen=["tcp/0.0.0.0:7447"])
    s = config_summary(zenoh_config(connect=["tcp/192.0.2.10:7447"], allow_remote=True))
    assert s["connect"] == ["tcp/192.0.2.10:7447"] and s["multicast"] is False


def test_user_file_is_used_as_is_except_multicast(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:7555"] } }')
    s = config_summary(zenoh_config(config_file=f))
    # our listen default is not applied (the file has none: Zenoh's stays), multicast is off
    assert s["mode"] == "client" and s["connect"] == ["tcp/127.0.0.1:7555"]
    assert s["multicast"] is False and s["gossip"] is False
    # an explicit yes in the file is honoured (documented)
    f.write_text('{ scouting: { multicast: { enabled: true }, gossip: { enabled: true } } }')
    s = config_summary(zenoh_config(config_file=f))
    assert s["multicast"] is True and s["gossip"] is True
    # endpoints passed next to a file replace the file's
    f.write_text('{ listen: { endpoints: ["tcp/127.0.0.1:7556"] } }')
    s = config_summary(zenoh_config(config_file=f, listen=[tcp_endpoint(7557)]))
    assert s["listen"] == ["tcp/127.0.0.1:7557"]


def test_user_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        zenoh_config(config_file=tmp_path / "missing.json5")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ listen: { endpoints: [\"nonsense\"] } }")
    with pytest.raises(ConfigError, match="not a valid Zenoh config"):
        zenoh_config(config_file=bad)


_PROBE = textwrap.dedent("""
    import json, os, subprocess, sys, can
    from hil.transport.zenoh_config import tcp_endpoint, unix_endpoint
    p1, p2, sock = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    buses = [
        can.Bus(interface="zenoh", channel="ss", listen=[tcp_endpoint(p1)], ignore_config=True),
        can.Bus(interface="zenoh", channel="ss", connect=[tcp_endpoint(p1)], ignore_config=True),
        can.Bus(interface="zenoh", channel="r", listen=[tcp_endpoint(p2)], mode="router", ignore_config=True),
        can.Bus(interface="zenoh", channel="r", connect=[tcp_endpoint(p2)], mode="client", ignore_config=True),
        can.Bus(interface="zenoh", channel="u", listen=[unix_endpoint(sock)], ignore_config=True),
        can.Bus(interface="zenoh", channel="u", connect=[unix_endpoint(sock)], ignore_config=True),
    ]
    for b in buses:
        assert b.wait_for_peer(5.0), b
    b = buses[1]; b.send(can.Message(arbitration_id=1, is_extended_id=False)); assert buses[0].recv(2.0)
    out = subprocess.run(["ss", "-tuxanpH"], capture_output=True, text=True, timeout=10).stdout
    mine = [l.split() for l in out.splitlines() if f"pid={os.getpid()}," in l]
    for b in buses:
        b.shutdown()
    print(json.dumps(mine))
""")


@pytest.mark.zenoh
def test_ss_shows_only_loopback_tcp_and_unix_sockets(tmp_path: Path) -> None:
    assert shutil.which("ss"), "iproute2's ss is required for this check (apt-get install iproute2)"
    sock = tmp_path / "zenoh.sock"
    repo = Path(__file__).resolve().parent.parent
    r = subprocess.run([sys.executable, "-c", _PROBE, str(free_tcp_port()), str(free_tcp_port()), str(sock)],
                       capture_output=True, text=True, timeout=60, cwd=repo,
                       env={**os.environ, "PYTHONPATH": str(repo)})
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout.strip().splitlines()[-1])
    netids = {row[0] for row in rows}
    assert "udp" not in netids, rows
    tcp = [row for row in rows if row[0] == "tcp"]
    unix = [row for row in rows if row[0].startswith("u_")]
    assert len(tcp) >= 6 and len(unix) >= 1, rows  # 2 listeners + 2x2 connection ends; unix pair
    assert netids <= {"tcp", "u_str", "u_seq", "u_dgr"}, rows
    for row in tcp:
        local, peer = row[4], row[5]  # Netid State Recv-Q Send-Q Local Peer Process
        assert local.startswith("127.0.0.1:"), row
        assert peer.startswith("127.0.0.1:") or peer in ("0.0.0.0:*", "*:*"), row
        if not peer.startswith("127.0.0.1:"):
            assert row[1] == "LISTEN", row  # only listeners have no peer, bound to 127.0.0.1
    assert any(str(sock) in " ".join(row) for row in unix), unix


def test_unix_endpoint_string() -> None:
    assert unix_endpoint("/tmp/a.sock") == "unixsock-stream//tmp/a.sock"
    assert free_tcp_port() > 0
    assert json.dumps(tcp_endpoint(1, "::1")) == '"tcp/[::1]:1"'


def test_endpoint_helpers_edge_cases() -> None:
    import socket

    from hil.transport import zenoh_config as zc

    with pytest.raises(ConfigError, match=r"out of range 1\.\.65535"):
        tcp_endpoint(0)
    assert tcp_endpoint(7447, "::1") == "tcp/[::1]:7447"
    assert zc._as_tuple(None) == () and zc._as_tuple(" tcp/127.0.0.1:1, ,tcp/127.0.0.1:2") == \
        ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert not is_loopback_endpoint("unixsock-stream/") and is_loopback_endpoint("unixsock-stream/x")
    assert not is_loopback_endpoint("serial//dev/ttyS0")
    assert is_loopback_endpoint("tcp/[::1]:7447") and not is_loopback_endpoint("tcp/[2001:db8::1]:7447")
    with pytest.raises(ConfigError, match=r"must look like tcp/127\.0\.0\.1:<port>"):
        zenoh_config(listen=["127.0.0.1:7447"])
    # A port held by a socket is not free; default_endpoints then connects instead of listening.
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert not zc.tcp_port_is_free(port)
        assert zc.default_endpoints(port) == zc.ZenohEndpoints(connect=(tcp_endpoint(port),))
    assert zc.tcp_port_is_free(port)  # released
    assert zc.default_endpoints(port) == zc.ZenohEndpoints(listen=(tcp_endpoint(port),))


def test_tls_settings_that_cannot_work_are_refused(tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("not checked here")
    with pytest.raises(ConfigError, match="tls_root_ca is required"):
        zenoh_config(tls_cert=ca, tls_key=ca)
    import zenoh

    from hil.transport import zenoh_config as zc

    with pytest.raises(ConfigError, match="zenoh config scouting/multicast/enabled = 'x' rejected by Zenoh"):
        zc._insert(zenoh.Config(), "scouting/multicast/enabled", "x")


def test_mode_is_applied_over_a_config_file(tmp_path: Path) -> None:
    f = tmp_path / "z.json5"
    f.write_text("{ mode: 'peer', scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }")
    s = config_summary(zenoh_config(config_file=f, mode="client", connect=["tcp/127.0.0.1:7005"]))
    assert s["mode"] == "client" and s["connect"] == ["tcp/127.0.0.1:7005"]
