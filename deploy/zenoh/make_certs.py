#!/usr/bin/env python3
"""Certificates for a uavbridge Zenoh deployment with mTLS (and the tests use it too).

Writes into ``--out DIR`` (PEM, keys PKCS#8, EC P-256, readable by the owner only):

* ``ca.pem`` / ``ca.key`` — the swarm's certificate authority (keep ``ca.key`` offline);
* ``router.pem`` / ``router.key`` — the router, SAN = the ``--router-host`` names
  (default ``127.0.0.1`` and ``localhost``: ``verify_name_on_connect`` checks them);
* ``client-<i>.pem`` / ``client-<i>.key`` — UAV ``i``'s agent, CN ``uav-<i>`` (the router's
  access control matches this common name), i = 1..``--uavs``;
* ``client-monitor.pem`` / ``client-monitor.key`` — the ground station's read-only
  session (``uavbridge fly``'s own), CN ``monitor``.

With ``--port P`` it also writes ``router.json5`` and ``agent.json5`` next to them (the
templates of this folder with absolute certificate paths, the router listening on
``tls/127.0.0.1:P``, one ACL rule pair per UAV): ``uavbridge router --zenoh-config
DIR/router.json5`` and ``uavbridge fly --processes --zenoh-config DIR/agent.json5``.

Usage: ``python deploy/zenoh/make_certs.py --out certs --uavs 6 [--port 7447]``.
Only the ``cryptography`` package is needed (no openssl binary); README.md in this
folder gives the equivalent openssl commands.
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

MONITOR = "monitor"
#: Zenoh discards longer messages before reassembly (default 1 GiB; a state sample is 64 B)
MAX_MESSAGE_BYTES = 16 << 20


def client_cn(identity: int | str) -> str:
    """The certificate common name of an identity: ``uav-<i>`` or ``monitor``."""
    return MONITOR if str(identity) == MONITOR else f"uav-{int(identity)}"


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _write(path: Path, data: bytes, private: bool = False) -> None:
    path.write_bytes(data)
    if private:
        os.chmod(path, 0o600)


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "uavbridge"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(cn: str = "uavbridge swarm CA", days: int = 365):
    """(certificate, key) of a self-signed CA."""
    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def make_leaf(ca_cert, ca_key, cn: str, *, server_names: tuple[str, ...] = (), days: int = 365):
    """(certificate, key) signed by the CA; a server certificate when ``server_names``
    (DNS names or IP addresses in the SAN), a client certificate otherwise."""
    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    usage = [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH] if server_names \
        else [ExtendedKeyUsageOID.CLIENT_AUTH]
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                      content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=True,
                                      encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    sans: list[x509.GeneralName] = []
    for n in server_names:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            sans.append(x509.DNSName(n))
    if not sans:  # webpki wants a SAN on every end-entity certificate; the CN is what ACL matches
        sans.append(x509.DNSName(cn))
    b = b.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return b.sign(ca_key, hashes.SHA256()), key


def make_certs(out_dir: str | Path, n_uav: int, *, router_hosts: tuple[str, ...] = ("127.0.0.1", "localhost"),
               ca_cn: str = "uavbridge swarm CA", days: int = 365) -> dict[str, Path]:
    """Write the CA, router, per-UAV and monitor certificates; returns name -> path
    (``ca``, ``ca_key``, ``router``, ``router_key``, ``client-<i>``, ``client-<i>_key``, ...)."""
    if n_uav < 1:
        raise ValueError("n_uav must be >= 1")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ca_cert, ca_key = make_ca(ca_cn, days)
    paths: dict[str, Path] = {}

    def save(stem: str, cert, key) -> None:
        _write(out / f"{stem}.pem", _pem(cert))
        _write(out / f"{stem}.key", _key_pem(key), private=True)
        paths[stem], paths[f"{stem}_key"] = out / f"{stem}.pem", out / f"{stem}.key"

    save("ca", ca_cert, ca_key)
    save("router", *make_leaf(ca_cert, ca_key, "router", server_names=router_hosts, days=days))
    for ident in [*range(1, n_uav + 1), MONITOR]:
        save(f"client-{ident}", *make_leaf(ca_cert, ca_key, client_cn(ident), days=days))
    return paths


# ------------------------------------------------------------------------ configurations
def _acl_rules(n_uav: int) -> tuple[list[dict], list[dict], list[dict]]:
    """(rules, subjects, policies): everyone with a certificate of this CA may read the
    swarm (subscribe, liveliness subscribe/query and their replies); uav-<i> may publish
    only its own state key and hold only its own liveliness token; ``monitor`` reads."""
    read = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query", "reply"]
    rules = [{"id": "read-swarm", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": read, "key_exprs": ["uavbridge/**"]},
             # what the router forwards to its clients: every state sample and token
             {"id": "deliver-swarm", "permission": "allow", "flows": ["egress"],
              "messages": ["put", "liveliness_token"], "key_exprs": ["uavbridge/**"]}]
    subjects = [{"id": "swarm", "cert_common_names": [client_cn(i) for i in range(1, n_uav + 1)] + [MONITOR]}]
    policies = [{"id": "swarm-reads", "rules": ["read-swarm", "deliver-swarm"], "subjects": ["swarm"]}]
    for i in range(1, n_uav + 1):
        rules.append({"id": f"own-{i}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": [f"uavbridge/*/uav/{i}/state"]})
        rules.append({"id": f"alive-{i}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"], "key_exprs": [f"uavbridge/*/alive/{i}"]})
        subjects.append({"id": f"uav-{i}", "cert_common_names": [client_cn(i)]})
        policies.append({"id": f"uav-{i}-own", "rules": [f"own-{i}", f"alive-{i}"], "subjects": [f"uav-{i}"]})
    return rules, subjects, policies


def router_config(paths: dict[str, Path], port: int, n_uav: int, host: str = "127.0.0.1") -> dict:
    """The router of :func:`make_certs`'s certificates: TLS listen, mTLS required, ACL."""
    rules, subjects, policies = _acl_rules(n_uav)
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/{host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"rx": {"max_message_size": MAX_MESSAGE_BYTES}, "tls": {
            "root_ca_certificate": str(paths["ca"]),
            "listen_certificate": str(paths["router"]),
            "listen_private_key": str(paths["router_key"]),
            "enable_mtls": True,
        }}},
        "access_control": {"enabled": True, "default_permission": "deny",
                           "rules": rules, "subjects": subjects, "policies": policies},
    }


def agent_config(out_dir: str | Path, port: int, host: str = "127.0.0.1") -> dict:
    """A client connecting to the router with mTLS; ``{id}`` in the certificate file names
    (``uavbridge`` expands it to the UAV id, or ``monitor`` for the fly process)."""
    out = Path(out_dir).resolve()
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"rx": {"max_message_size": MAX_MESSAGE_BYTES}, "tls": {
            "root_ca_certificate": str(out / "ca.pem"),
            "connect_certificate": str(out / "client-{id}.pem"),
            "connect_private_key": str(out / "client-{id}.key"),
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }}},
    }


def write_configs(out_dir: str | Path, paths: dict[str, Path], port: int, n_uav: int,
                  host: str = "127.0.0.1") -> tuple[Path, Path]:
    """``router.json5`` and ``agent.json5`` in ``out_dir`` (JSON is valid JSON5)."""
    out = Path(out_dir)
    rp, ap = out / "router.json5", out / "agent.json5"
    rp.write_text(json.dumps(router_config(paths, port, n_uav, host), indent=1) + "\n")
    ap.write_text(json.dumps(agent_config(out, port, host), indent=1) + "\n")
    return rp, ap


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--uavs", type=int, default=6, help="number of UAV client certificates (default 6)")
    p.add_argument("--router-host", action="append", default=None,
                   help="router DNS name or IP in its certificate (repeatable; default 127.0.0.1 and localhost)")
    p.add_argument("--days", type=int, default=365, help="validity (default 365 days)")
    p.add_argument("--port", type=int, default=None, help="also write router.json5 and agent.json5 for this port")
    a = p.parse_args(argv)
    if a.uavs < 1 or a.days < 1:
        p.error("--uavs and --days must be >= 1")
    hosts = tuple(a.router_host or ("127.0.0.1", "localhost"))
    paths = make_certs(a.out, a.uavs, router_hosts=hosts, days=a.days)
    print(f"wrote {len(paths)} files to {a.out}")
    if a.port is not None:
        for f in write_configs(a.out, paths, a.port, a.uavs, hosts[0]):
            print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
