"""Zenoh TLS / mTLS and access control on loopback, with negative cases.

A throwaway CA and certificates are made per test module with the `openssl` CLI in a
temporary directory (the `cryptography` package is not a dependency); no key is ever
written into the repository.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
import zenoh

from hil.errors import ConfigError
from hil.fieldbus import pdo
from hil.transport.zenoh_bus import ZenohBus
from hil.transport.zenoh_config import (
    acl_allow_keys,
    config_summary,
    free_tcp_port,
    security_summary,
    zenoh_config,
)

pytestmark = [pytest.mark.zenoh,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI")]

_EXT = ("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")


def _run(*args: str | Path) -> None:
    subprocess.run([str(a) for a in args], check=True, capture_output=True, timeout=30)


def _ca(d: Path, name: str) -> None:
    _run("openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256",
         "-nodes", "-keyout", d / f"{name}.key", "-out", d / f"{name}.pem", "-days", "1",
         "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
         "-addext", "keyUsage=critical,keyCertSign,cRLSign")


def _leaf(d: Path, name: str, ca: str) -> None:
    (d / "leaf.ext").write_text(_EXT)
    _run("openssl", "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
         "-keyout", d / f"{name}.key", "-out", d / f"{name}.csr", "-subj", f"/CN={name}")
    _run("openssl", "x509", "-req", "-in", d / f"{name}.csr", "-CA", d / f"{ca}.pem",
         "-CAkey", d / f"{ca}.key", "-CAcreateserial", "-out", d / f"{name}.pem", "-days", "1",
         "-extfile", d / "leaf.ext")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    _ca(d, "hil-ca")
    _ca(d, "other-ca")
    for name in ("hil-plant", "hil-controller", "hil-intruder"):
        _leaf(d, name, "hil-ca")
    _leaf(d, "rogue", "other-ca")
    return d


def _cfg(pki: Path, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
         ident: str | None, ca: str = "hil-ca", acl: bool = False) -> zenoh.Config:
    return zenoh_config(
        listen=listen, connect=connect, tls_root_ca=pki / f"{ca}.pem",
        tls_cert=None if ident is None else pki / f"{ident}.pem",
        tls_key=None if ident is None else pki / f"{ident}.key",
        mtls=ident is not None,
        access_control=acl_allow_keys(["hil-controller"]) if acl else None)


def _plant(pki: Path, acl: bool) -> tuple[str, zenoh.Session, ZenohBus]:
    """The listening side (the plant): mTLS; with `acl`, only CN=hil-controller may put."""
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    session = zenoh.open(_cfg(pki, listen=(ep,), ident="hil-plant", acl=acl))
    return ep, session, ZenohBus("arm", session=session)


@pytest.fixture()
def plant_side(pki: Path) -> Iterator[tuple[str, ZenohBus]]:
    ep, session, bus = _plant(pki, acl=True)
    yield ep, bus
    bus.shutdown()
    session.close()


@pytest.fixture()
def plant_no_acl(pki: Path) -> Iterator[tuple[str, ZenohBus]]:
    """The control case: the same mTLS listener with the ACL off."""
    ep, session, bus = _plant(pki, acl=False)
    yield ep, bus
    bus.shutdown()
    session.close()


def _frames_arrive(listener: ZenohBus, sender: ZenohBus) -> int:
    sender.wait_for_peer(2.0)
    for i in range(5):
        sender.send(pdo.encode_rpdo1(1, 0x0F, i))
    got = 0
    deadline = time.monotonic() + 1.0
    while got < 5 and (m := listener.recv(max(0.0, deadline - time.monotonic()))) is not None:
        got += m.arbitration_id == 0x201
    return got


def _connected(session: zenoh.Session, timeout_s: float = 3.0) -> bool:
    """Whether the session has a peer (the TLS handshake succeeded), waiting up to timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if list(session.info.peers_zid()):
            return True
        time.sleep(0.02)
    return bool(list(session.info.peers_zid()))


def _client(pki: Path, ep: str, ident: str | None, ca: str = "hil-ca") -> tuple[zenoh.Session, ZenohBus]:
    session = zenoh.open(_cfg(pki, connect=(ep,), ident=ident, ca=ca))
    return session, ZenohBus("arm", session=session)


def test_mtls_with_acl_delivers_frames(pki: Path, plant_side: tuple[str, ZenohBus]) -> None:
    ep, plant = plant_side
    session, ctrl = _client(pki, ep, "hil-controller")
    try:
        assert _connected(session)
        assert _frames_arrive(plant, ctrl) == 5
    finally:
        ctrl.shutdown()
        session.close()


def test_acl_refuses_a_connected_intruder(pki: Path, plant_side: tuple[str, ZenohBus]) -> None:
    """A valid certificate whose common name the ACL does not list: the TLS session is up
    (a peer is seen), and its frames are denied."""
    ep, plant = plant_side
    session, bad = _client(pki, ep, "hil-intruder")
    try:
        assert _connected(session), "the intruder did not connect: this would be a TLS refusal"
        assert _frames_arrive(plant, bad) == 0
    finally:
        bad.shutdown()
        session.close()


def test_control_tls_on_acl_off_lets_the_same_intruder_through(
        pki: Path, plant_no_acl: tuple[str, ZenohBus]) -> None:
    """The same certificate with the ACL off delivers every frame: the refusal above is the
    ACL's, not TLS's."""
    ep, plant = plant_no_acl
    session, intruder = _client(pki, ep, "hil-intruder")
    try:
        assert _connected(session)
        assert _frames_arrive(plant, intruder) == 5
    finally:
        intruder.shutdown()
        session.close()


@pytest.mark.parametrize("acl", [True, False], ids=["acl_on", "acl_off"])
@pytest.mark.parametrize(("ident", "ca", "why"), [
    (None, "hil-ca", "no client certificate (mTLS required)"),
    ("rogue", "other-ca", "certificate from another CA"),
])
def test_tls_refuses_the_connection_whatever_the_acl(pki: Path, acl: bool, ident: str | None,
                                                     ca: str, why: str) -> None:
    """TLS refusals happen at the handshake: no peer is ever seen, with the ACL on or off
    (the other way round: here the ACL plays no part), and nothing is delivered."""
    ep, psession, plant = _plant(pki, acl=acl)
    session, bad = _client(pki, ep, ident, ca)
    try:
        assert not _connected(session, timeout_s=1.0), why
        assert not list(psession.info.peers_zid()), why
        assert _frames_arrive(plant, bad) == 0, why
    finally:
        bad.shutdown()
        session.close()
        plant.shutdown()
        psession.close()


def test_tls_config_keeps_scouting_off(pki: Path) -> None:
    cfg = _cfg(pki, listen=("tls/127.0.0.1:7999",), ident="hil-plant", acl=True)
    s = config_summary(cfg)
    assert (s["multicast"], s["gossip"], s["listen"]) == (False, False, ["tls/127.0.0.1:7999"])
    sec = security_summary(cfg)
    assert sec == {"root_ca": str(pki / "hil-ca.pem"), "cert": str(pki / "hil-plant.pem"),
                   "mtls": True, "acl": True, "acl_default": "deny"}


def test_tls_config_errors(pki: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="tls_root_ca"):
        zenoh_config(listen=["tls/127.0.0.1:7998"])
    with pytest.raises(ConfigError, match="together"):
        zenoh_config(tls_root_ca=pki / "hil-ca.pem", tls_cert=pki / "hil-plant.pem")
    with pytest.raises(ConfigError, match="mTLS"):
        zenoh_config(tls_root_ca=pki / "hil-ca.pem", mtls=True)
    with pytest.raises(ConfigError, match="does not exist"):
        zenoh_config(tls_root_ca=tmp_path / "nope.pem")
    with pytest.raises(ConfigError, match="not on loopback"):
        zenoh_config(listen=["tls/192.0.2.1:7447"], tls_root_ca=pki / "hil-ca.pem")
    with pytest.raises(ConfigError, match="common name"):
        acl_allow_keys([])


def test_tls_through_a_config_file(pki: Path, tmp_path: Path) -> None:
    """The `zenoh_config` file path of BusSpec / ZenohBus carries TLS too."""
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    tls = (f'root_ca_certificate: "{pki / "hil-ca.pem"}", enable_mtls: true, '
           f'listen_certificate: "{pki / "hil-plant.pem"}", '
           f'listen_private_key: "{pki / "hil-plant.key"}", '
           f'connect_certificate: "{pki / "hil-controller.pem"}", '
           f'connect_private_key: "{pki / "hil-controller.key"}"')
    f = tmp_path / "tls.json5"
    f.write_text("{ mode: 'peer', transport: { link: { tls: { " + tls + " } } } }")
    a = can.Bus(interface="zenoh", channel="arm", zenoh_config=f, listen=[ep])
    b = can.Bus(interface="zenoh", channel="arm", zenoh_config=f, connect=[ep])
    try:
        assert isinstance(a, ZenohBus) and isinstance(b, ZenohBus)
        assert _frames_arrive(a, b) == 5
    finally:
        a.shutdown()
        b.shutdown()


def _tls_file(pki: Path, d: Path, ident: str, ca: str = "hil-ca") -> Path:
    tls = (f'root_ca_certificate: "{pki / (ca + ".pem")}", enable_mtls: true, '
           f'listen_certificate: "{pki / (ident + ".pem")}", '
           f'listen_private_key: "{pki / (ident + ".key")}", '
           f'connect_certificate: "{pki / (ident + ".pem")}", '
           f'connect_private_key: "{pki / (ident + ".key")}"')
    f = d / f"{ident}.json5"
    f.write_text("{ mode: 'peer', transport: { link: { tls: { " + tls + " } } } }")
    return f


@pytest.mark.fmu
@pytest.mark.slow
def test_mtls_through_hil_run_and_a_rogue_client_delivers_nothing(pki: Path, tmp_path: Path) -> None:
    """`hil run --zenoh-config FILE --endpoint tls/...`: the plant listens, the controller
    connects, both with the file's mTLS identity; the run completes. A client whose
    certificate another CA signed gets no session, and none of its frames reach the plant."""
    import subprocess
    import sys

    from hil.recording.reader import open_recording

    root = Path(__file__).resolve().parent.parent
    port = free_tcp_port()
    ep = f"tls/127.0.0.1:{port}"
    prefix = f"hil/can/tls{time.monotonic_ns()}"
    out = tmp_path / "out"
    run = subprocess.Popen([sys.executable, "-m", "hil.cli", "run", "plane_4_1", "--out", str(out),
                            "--set", "scenario.duration_s=2", "--zenoh-config",
                            str(_tls_file(pki, tmp_path, "hil-plant")), "--endpoint", ep,
                            "--key-prefix", prefix],
                           cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sent = 0
    try:
        t_end = time.monotonic() + 90
        while time.monotonic() < t_end and run.poll() is None:
            log = out / "controller.log"
            if log.is_file() and "progress " in log.read_text():
                break
            time.sleep(0.05)
        rogue_cfg = zenoh_config(connect=[ep], tls_root_ca=pki / "hil-ca.pem",
                                 tls_cert=pki / "rogue.pem", tls_key=pki / "rogue.key", mtls=True)
        try:
            session = zenoh.open(rogue_cfg)
        except zenoh.ZError:
            session = None  # refused outright: nothing can be sent
        if session is not None:
            bus = ZenohBus(channel="can0", session=session, key_prefix=prefix, fd=True)
            for _ in range(10):
                bus.send(pdo.encode_fd_command([(0x0F, 1000)] * 6))
                sent += 1
            bus.shutdown()
            session.close()
        _, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
            run.communicate()
    assert run.returncode == 0, err
    prec = open_recording(out / "plant.mcap")
    rogue = [f for f in prec.iter_frames(process="plant") if f.direction == "rx"
             and f.msg.arbitration_id == pdo.FD_COMMAND_ID and bytes(f.msg.data[2:4]) == b"\xe8\x03"]
    assert rogue == []
    assert not [e for e in prec.events() if e.kind == "stranger_frames"]  # it never got in
