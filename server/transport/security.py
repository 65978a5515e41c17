"""Who may join the bus, and with what rights: mutual TLS and Zenoh's access control.

A studio has its own certificate authority (``margsuit credentials make DIR``) and two roles,
each a folder with the CA certificate, the role's certificate and key, and ``bus.toml``:

    server/   for ``run`` and ``replay`` (and the stages ``run`` starts): every right
    worker/   for ``margsuit worker`` on other machines: a worker's rights only

With credentials every link is TLS (``transport/link/protocols: ["tls"]``, so no plain TCP
listener can be opened by mistake) and both ends show a certificate of the studio's CA
(``transport/link/tls/enable_mtls``): a peer without one, or with another studio's, is refused
during the handshake and sees nothing. A server session also enforces the roles with Zenoh's
``access_control``, on what it receives and what it sends (default deny): a peer whose
certificate's common name is ``margsuit-server`` may do anything under ``margsuit/``; one with
``margsuit-worker`` may read ``imu``, ``status`` and ``sensor_calibration``, write ``orientation`` and ``status``, and hold
and watch the pool's liveliness tokens, nothing else (no command, no pose, no samples). The
names of the peers are not checked against their addresses (``verify_name_on_connect: false``):
peers reach each other by the addresses they gossip, which a certificate cannot list in advance;
the studio's own CA and the roles' common names are what is checked.

Without credentials the bus is plain TCP: allowed on loopback, and elsewhere only when the
user says ``--insecure`` (``check_exposure``).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from margsuit.errors import UserError

ROLES = ("server", "worker")
COMMON_NAME = {"server": "margsuit-server", "worker": "margsuit-worker"}
CONFIG_NAME = "bus.toml"
CERTIFICATE_DAYS = 3650  # validity of the studio's certificates (make new ones to revoke)

# Zenoh 1.x access-control message kinds.
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]
# "@" chunks are verbatim in Zenoh key expressions: ``margsuit/**`` does not include them.
EVERY_KEY = ["margsuit/**", "margsuit/@control/*", "margsuit/@pool/**", "margsuit/@bench/*"]
WORKER_TOKENS = "margsuit/@pool/worker/*"


@dataclass(frozen=True)
class Credentials:
    """A role's certificate, key and the studio's CA, read from a ``bus.toml``."""

    role: str  # "server" | "worker"
    ca: str  # path of the studio's CA certificate (PEM)
    certificate: str  # path of this role's certificate (PEM)
    key: str  # path of this role's private key (PEM)
    source: str  # the bus.toml they came from


@dataclass(frozen=True)
class BusSecurity:
    """How a session secures itself: credentials, or the user's explicit ``--insecure``."""

    credentials: Credentials | None = None
    insecure: bool = False  # plain TCP beyond loopback, said in so many words


PLAIN = BusSecurity()


def security_from(credentials_path: str | None, insecure: bool = False) -> BusSecurity:
    """The BusSecurity of a command's ``--credentials`` and ``--insecure`` options."""
    return BusSecurity(load_credentials(credentials_path) if credentials_path else None, insecure)


def load_credentials(path: str) -> Credentials:
    """Credentials from a ``bus.toml`` or the folder holding one; UserError names what is wrong."""
    config = Path(path)
    if config.is_dir():
        config = config / CONFIG_NAME
    try:
        values = tomllib.loads(config.read_text())
    except FileNotFoundError:
        raise UserError(f"credentials {path}: no {config} (make them with `margsuit credentials make DIR`)") from None
    except OSError as error:
        raise UserError(f"cannot read credentials {config}: {error.strerror}") from None
    except tomllib.TOMLDecodeError as error:
        raise UserError(f"credentials {config} is not valid TOML: {error}") from None
    role = values.get("role")
    if role not in ROLES:
        raise UserError(f"credentials {config}: role must be {' or '.join(ROLES)} (got {role!r})")
    files = {}
    for name in ("ca", "certificate", "key"):
        value = values.get(name)
        if not isinstance(value, str) or not value:
            raise UserError(f"credentials {config}: {name} = FILE is missing")
        file = config.parent / value
        if not file.is_file():
            raise UserError(f"credentials {config}: {name} file {file} does not exist")
        files[name] = str(file.resolve())
    found = _common_name(files["certificate"])
    if found != COMMON_NAME[role]:
        raise UserError(f"credentials {config}: the certificate is for {found!r}, not the {role} role ({COMMON_NAME[role]!r})")
    return Credentials(role, files["ca"], files["certificate"], files["key"], str(config))


def _common_name(certificate_path: str) -> str:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    try:
        certificate = x509.load_pem_x509_certificate(Path(certificate_path).read_bytes())
    except ValueError:
        raise UserError(f"{certificate_path} is not a PEM certificate") from None
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


# ---- where the bus may be reached from ----


def host_of(endpoint: str) -> str | None:
    """The host of a ``PROTO/HOST:PORT`` endpoint (brackets, ``?metadata`` and ``#config`` dropped)."""
    protocol, _, address = endpoint.partition("/")
    if protocol not in ("tcp", "udp", "tls", "quic", "ws"):
        return None
    host = re.split(r"[?#]", address, maxsplit=1)[0].rpartition(":")[0]
    return host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    """Whether only this machine can use the endpoint (127.0.0.0/8, ::1, localhost, a unix socket)."""
    if endpoint.startswith("unixsock-stream/"):
        return True
    host = host_of(endpoint)
    if host is None:
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: another machine, as far as this check knows


def exposed(endpoints) -> list[str]:
    return [endpoint for endpoint in endpoints if not is_loopback(endpoint)]


def check_exposure(listen, connect, security: BusSecurity) -> None:
    """UserError unless the endpoints fit the security: credentials, loopback only, or ``--insecure``."""
    endpoints = [*connect, *listen]
    if security.credentials is not None:
        plain = [endpoint for endpoint in endpoints if not endpoint.startswith("tls/")]
        if plain:
            tls = "tls/" + plain[0].partition("/")[2]
            raise UserError(f"with --credentials the bus speaks TLS only: write {tls}, not {plain[0]}")
        return
    outside = exposed(endpoints)
    if outside and not security.insecure:
        raise UserError(
            f"{outside[0]} reaches beyond this machine and the bus has no credentials: anyone on the network could "
            "join it, publish samples and send commands. Give --credentials (a folder made by `margsuit credentials "
            "make DIR`), or --insecure to run it unauthenticated and unencrypted anyway"
        )


def insecure_warning(listen, connect, security: BusSecurity) -> str:
    """The log's line for a bus opened beyond loopback without credentials (``--insecure``), or ""."""
    outside = exposed([*listen, *connect])
    if security.credentials is not None or not outside:
        return ""
    return (f"--insecure: the bus on {', '.join(outside)} is unauthenticated and unencrypted: anyone on the network "
            "can join it, read every stream, publish samples and send commands")


# ---- the Zenoh configuration ----


def zenoh_settings(security: BusSecurity) -> dict[str, object]:
    """Zenoh config key -> value (JSON-able) for a session with these credentials ({} without)."""
    credentials = security.credentials
    if credentials is None:
        return {}
    settings: dict[str, object] = {
        "transport/link/protocols": ["tls"],
        "transport/link/tls": {
            "root_ca_certificate": credentials.ca,
            "listen_certificate": credentials.certificate,
            "listen_private_key": credentials.key,
            "connect_certificate": credentials.certificate,
            "connect_private_key": credentials.key,
            "enable_mtls": True,
            "verify_name_on_connect": False,
        },
    }
    if credentials.role == "server":
        settings["access_control"] = server_access_control()
    return settings


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, object]:
    return {"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow", "key_exprs": keys}


SENSOR_CALIBRATION = "margsuit/*/sensor_calibration"


def server_access_control() -> dict[str, object]:
    """The ``access_control`` of a server session: servers do anything, workers what a worker needs.

    Flows are seen from the server: ingress is what a peer sends it, egress what it sends a peer.
    Everything not allowed here is denied, to any peer (a certificate of the studio with another
    common name gets nothing).
    """
    pool = [WORKER_TOKENS]
    worker_rules = [
        _rule("worker-writes", ["put"], "ingress", ["margsuit/*/orientation/*", "margsuit/*/status"]),
        _rule("worker-reads", ["declare_subscriber"], "ingress", ["margsuit/*/imu/*", "margsuit/*/status", SENSOR_CALIBRATION]),
        _rule("worker-is-fed", ["put"], "egress", ["margsuit/*/imu/*", "margsuit/*/status", SENSOR_CALIBRATION]),
        # the sensor calibration in force, asked for by a worker that joins late
        _rule("worker-asks", ["query"], "ingress", [SENSOR_CALIBRATION]),
        _rule("worker-is-answered", ["declare_queryable", "reply"], "egress", [SENSOR_CALIBRATION]),
        # The server's subscriptions, so that a worker's orientations and status reach them.
        _rule("worker-is-heard", ["declare_subscriber"], "egress", ["margsuit/**"]),
        _rule("worker-pool-in", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query", "reply"],
              "ingress", pool),
        _rule("worker-pool-out", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query", "reply"],
              "egress", pool),
    ]
    server_rules = [
        _rule("server-in", ALL_MESSAGES, "ingress", EVERY_KEY),
        _rule("server-out", ALL_MESSAGES, "egress", EVERY_KEY),
    ]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": server_rules + worker_rules,
        "subjects": [
            {"id": "server", "cert_common_names": [COMMON_NAME["server"]]},
            {"id": "worker", "cert_common_names": [COMMON_NAME["worker"]]},
        ],
        "policies": [
            {"id": "servers", "rules": [rule["id"] for rule in server_rules], "subjects": ["server"]},
            {"id": "workers", "rules": [rule["id"] for rule in worker_rules], "subjects": ["worker"]},
        ],
    }


# ---- making a studio's credentials ----


def make_credentials(directory: str, days: int = CERTIFICATE_DAYS) -> list[str]:
    """A new CA and the server and worker folders under ``directory``; returns the folders made.

    The CA's private key is not kept: more machines of a role share that role's folder, and new
    credentials (all folders made again) replace the old ones. Keys are readable by their owner only.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    root = Path(directory)
    taken = [str(root / role) for role in ROLES if (root / role).exists()]
    if taken:
        raise UserError(f"{taken[0]} exists: credentials are not replaced; choose a new folder or remove the old one")
    if root.exists() and not root.is_dir():
        raise UserError(f"{directory} exists and is not a folder")
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    def name(common_name: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "margsuit studio"),
                          x509.NameAttribute(NameOID.COMMON_NAME, common_name)])

    def usage(ca: bool) -> x509.KeyUsage:
        return x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                             data_encipherment=False, key_agreement=False, key_cert_sign=ca, crl_sign=ca,
                             encipher_only=False, decipher_only=False)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name(f"margsuit studio CA {now:%Y-%m-%d %H:%M:%S}")
    ca_certificate = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(usage(ca=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    ca_pem = ca_certificate.public_bytes(serialization.Encoding.PEM)
    made = []
    root.mkdir(parents=True, exist_ok=True)
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        certificate = (
            x509.CertificateBuilder().subject_name(name(COMMON_NAME[role])).issuer_name(ca_name)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(usage(ca=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(COMMON_NAME[role])]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        folder = root / role
        folder.mkdir(mode=0o700)
        (folder / "ca.pem").write_bytes(ca_pem)
        (folder / f"{role}.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
        key_bytes = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption())
        descriptor = os.open(folder / f"{role}.key", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(descriptor, "wb") as stream:
            stream.write(key_bytes)
        (folder / CONFIG_NAME).write_text(
            f"# margsuit bus credentials, {role} role (made by `margsuit credentials make`, {now:%Y-%m-%d}).\n"
            f"# Copy this folder to the {'server' if role == 'server' else 'worker machines'}; keep it private.\n"
            f'role = "{role}"\nca = "ca.pem"\ncertificate = "{role}.pem"\nkey = "{role}.key"\n'
        )
        made.append(str(folder))
    return made
