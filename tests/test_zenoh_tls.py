"""The shore <-> vessel link as shipped (deploy/zenoh/*.json5), run for real on loopback.

The two router configs are loaded as they ship, with only their endpoints moved to free loopback
ports and their certificate paths moved to a temporary folder where the test has made a CA, the
vessel's server certificate and the shore's client certificate. Around them: an on-board peer
(the runtime's own zenoh_config, connecting to the vessel router as docs/vessel-install.md says)
and a dashboard client on the shore LAN. The tests show the perception keys reach the shore, a
session without a client certificate is refused, and nothing the shore sends reaches the vessel.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from helpers import free_port, wait_until

from edge_runtime import topics
from edge_runtime.config import load_config
from edge_runtime.outputs.zenoh_session import zenoh_config

ROOT = Path(__file__).resolve().parents[1]
ROUTERS = ROOT / "deploy" / "zenoh"
VESSEL_CN, SHORE_CN = "vessel-1.usv-edge.local", "shore.usv-edge.local"  # as docs/vessel-install.md makes them
PREFIX = topics.default_prefix("vessel-1")
INFO_REPLY = b"info from the vessel"
LINK_TIMEOUT_S = 30.0  # a busy two-core machine; the link itself comes up in well under a second


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_pair(folder: Path, stem: str, cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> None:
    (folder / f"{stem}-cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    (folder / f"{stem}-key.pem").write_bytes(key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))


def make_certificates(folder: Path) -> Path:
    """A throwaway CA (ca.pem), the vessel's server pair (vessel-cert.pem, vessel-key.pem: CN
    VESSEL_CN, valid for 127.0.0.1 and localhost) and the shore's client pair (shore-cert.pem,
    shore-key.pem: CN SHORE_CN), named as the shipped configs name them; P-256 keys like the docs'."""
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())

    def certificate(subject: str, public_key, ca: bool, extensions: list[x509.ExtensionType]) -> x509.Certificate:
        builder = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(_name("usv-edge test CA"))
                   .public_key(public_key).serial_number(x509.random_serial_number())
                   .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
                   .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
        for extension in extensions:
            builder = builder.add_extension(extension, critical=False)
        return builder.sign(ca_key, hashes.SHA256())

    ca_usage = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                             data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                             encipher_only=False, decipher_only=False)
    ca = certificate("usv-edge test CA", ca_key.public_key(), True, [ca_usage])
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    vessel_key, shore_key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    names = x509.SubjectAlternativeName([x509.DNSName(VESSEL_CN), x509.DNSName("localhost"),
                                         x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    _write_pair(folder, "vessel", certificate(VESSEL_CN, vessel_key.public_key(), False, [
        names, x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH])]), vessel_key)
    _write_pair(folder, "shore", certificate(SHORE_CN, shore_key.public_key(), False, [
        x509.SubjectAlternativeName([x509.DNSName(SHORE_CN)]), x509.ExtendedKeyUsage([ExtendedKeyUsageOID.CLIENT_AUTH])]),
        shore_key)
    return folder


def _on_loopback(endpoint: str, ports: dict[int, int]) -> str:
    """``tls/vessel-1.usv-edge.local:7443`` -> ``tls/127.0.0.1:<ports[7443]>``."""
    protocol, address = endpoint.split("/", 1)
    assert "#" not in address and "?" not in address, f"{endpoint}: endpoint options are not handled here"
    _, port = address.rsplit(":", 1)
    return f"{protocol}/127.0.0.1:{ports[int(port)]}"


def shipped_router(name: str, ports: dict[int, int], tls_dir: Path) -> zenoh.Config:
    """deploy/zenoh/``name`` as zenoh reads it, with its endpoints on loopback (shipped port ->
    ``ports``) and each certificate or key path moved into ``tls_dir`` under the same file name."""
    config = zenoh.Config.from_json5((ROUTERS / name).read_text())
    for field in ("listen/endpoints", "connect/endpoints"):
        endpoints = json.loads(config.get_json(field))
        config.insert_json5(field, json.dumps([_on_loopback(e, ports) for e in endpoints]))
    for key, value in json.loads(config.get_json("transport/link/tls")).items():
        if isinstance(value, str) and value.endswith(".pem"):
            moved = tls_dir / Path(value).name
            assert moved.exists(), f"{name}: transport.link.tls.{key} names {value}, which the docs do not make"
            config.insert_json5(f"transport/link/tls/{key}", json.dumps(str(moved)))
    return config


def tls_client(port: int, tls_dir: Path, client_certificate: bool) -> zenoh.Config:
    """A client dialling the vessel's TLS port directly, trusting our CA, with or without the shore's pair."""
    config = zenoh_config("client", connect=[f"tls/127.0.0.1:{port}"])
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tls_dir / "ca.pem")))
    if client_certificate:
        config.insert_json5("transport/link/tls/enable_mtls", "true")
        config.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(tls_dir / "shore-cert.pem")))
        config.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(tls_dir / "shore-key.pem")))
    return config


def _answer_info(query: zenoh.Query) -> None:
    with query:  # ends the query, so the querier does not wait for its timeout
        query.reply(query.key_expr, INFO_REPLY)


@dataclass
class Link:
    vessel: zenoh.Session  # the vessel router
    shore: zenoh.Session  # the shore router
    onboard: zenoh.Session  # a peer on the vessel, as the runtime connects
    dashboard: zenoh.Session  # a client on the shore LAN
    tls_port: int
    tls_dir: Path


@pytest.fixture(scope="module")
def link(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Link]:
    tls_dir = make_certificates(tmp_path_factory.mktemp("tls"))
    vessel_tcp, tls_port, shore_tcp = free_port(), free_port(), free_port()
    sessions: list[zenoh.Session] = []
    try:
        for config in (shipped_router("vessel-router.json5", {7447: vessel_tcp, 7443: tls_port}, tls_dir),
                       shipped_router("shore-router.json5", {7443: tls_port, 7447: shore_tcp}, tls_dir),
                       zenoh_config("peer", connect=[f"tcp/127.0.0.1:{vessel_tcp}"]),
                       zenoh_config("client", connect=[f"tcp/127.0.0.1:{shore_tcp}"])):
            sessions.append(zenoh.open(config))
        vessel, shore, onboard, dashboard = sessions
        wait_until(lambda: vessel.info.zid() in list(shore.info.routers_zid()), LINK_TIMEOUT_S,
                   "the shore router to open its TLS session to the vessel router")
        yield Link(vessel, shore, onboard, dashboard, tls_port, tls_dir)
    finally:
        for session in reversed(sessions):
            session.close()


def test_the_shore_receives_every_perception_key(link: Link) -> None:
    received: dict[str, bytes] = {}

    def keep(sample: zenoh.Sample) -> None:
        received.setdefault(str(sample.key_expr), sample.payload.to_bytes())

    everything = f"{PREFIX}/**"
    subscriber = link.dashboard.declare_subscriber(everything, keep)
    queryable = token = None
    try:
        for topic in topics.TOPICS:
            key = topics.key(PREFIX, topic.suffix)
            if topic.kind == topics.PUT:
                def arrived(key: str = key) -> bool:
                    link.onboard.put(key, f"{key} from the vessel")  # again until the route is declared
                    return key in received
                wait_until(arrived, LINK_TIMEOUT_S, f"{key} at the shore dashboard", step_s=0.2)
                assert received[key] == f"{key} from the vessel".encode()
            elif topic.kind == topics.LIVELINESS:
                token = link.onboard.liveliness().declare_token(key)
                wait_until(lambda: [r for r in link.dashboard.liveliness().get(key, timeout=2.0) if r.ok],
                           LINK_TIMEOUT_S, f"the {key} liveliness token at the shore dashboard")
            else:
                assert topic.kind == topics.QUERYABLE, topic
                queryable = link.onboard.declare_queryable(key, _answer_info)
                replies = wait_until(lambda: [r.ok.payload.to_bytes() for r in link.dashboard.get(key, timeout=2.0)
                                              if r.ok], LINK_TIMEOUT_S, f"a reply to {key} at the shore dashboard")
                assert replies == [INFO_REPLY]
    finally:
        for declared in (subscriber, queryable, token):
            if declared is not None:
                declared.undeclare()


def test_a_session_without_the_client_certificate_is_refused(link: Link) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(tls_client(link.tls_port, link.tls_dir, client_certificate=False)).close()
    with zenoh.open(tls_client(link.tls_port, link.tls_dir, client_certificate=True)) as allowed:
        assert link.vessel.info.zid() in list(allowed.info.routers_zid())  # the same client, with the pair, gets in


def test_the_shore_cannot_publish_onto_the_perception_keys(link: Link) -> None:
    heard: list[str] = []
    info_key = topics.key(PREFIX, "info")

    subscriber = link.onboard.declare_subscriber(f"{PREFIX}/**", lambda sample: heard.append(f"{sample.key_expr}: {sample.payload.to_bytes().decode()}"))
    queryable = link.onboard.declare_queryable(info_key, _answer_info)
    try:
        for _ in range(3):
            for topic in topics.TOPICS:
                if topic.kind == topics.PUT:
                    link.shore.put(topics.key(PREFIX, topic.suffix), b"injected at the shore router")
                    link.dashboard.put(topics.key(PREFIX, topic.suffix), b"injected from the shore LAN")
            # A query goes the same way as the puts and is allowed: once its reply is back, a put sent
            # before it would have reached the on-board subscriber.
            wait_until(lambda: [r for r in link.shore.get(info_key, timeout=2.0) if r.ok], LINK_TIMEOUT_S,
                       "the vessel to answer a query from the shore")
        assert heard == []
    finally:
        subscriber.undeclare()
        queryable.undeclare()


def _exposed_plain_endpoints(endpoints: list[str]) -> list[str]:
    """The endpoints that accept plain sessions from beyond this computer."""
    exposed = []
    for endpoint in endpoints:
        protocol, address = endpoint.split("/", 1)
        host = address.rsplit(":", 1)[0].strip("[]")
        if protocol != "tls" and not (host == "localhost" or ipaddress.ip_address(host).is_loopback):
            exposed.append(endpoint)
    return exposed


def test_the_shipped_vessel_configs_accept_plain_sessions_only_on_loopback() -> None:
    for shipped in (ROOT / "deploy" / "config" / "usv-edge.example.toml", None):  # None: the embedded default
        config = load_config(shipped)
        assert _exposed_plain_endpoints(list(config.zenoh.listen)) == [], config.origin
        assert not config.zenoh.multicast_scouting, config.origin
    vessel = zenoh.Config.from_json5((ROUTERS / "vessel-router.json5").read_text())
    assert _exposed_plain_endpoints(json.loads(vessel.get_json("listen/endpoints"))) == []
    assert json.loads(vessel.get_json("transport/link/tls/enable_mtls")) is True
