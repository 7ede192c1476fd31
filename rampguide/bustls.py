"""The bus across hosts, secured by Zenoh itself: mutual TLS and access control at the router.

    rampguide keys bus --dir DIR --router-listen tls/10.0.0.1:7447
                       --identity twin:trajectories,sim.clock --identity guidance:guidance,control
                       [--identity NAME:TOPIC,...] [--router-host 10.0.0.1]

writes, in DIR (0700; private keys 0600):

    ca.pem, ca.key          the deployment's own certificate authority (keep ca.key off the hosts)
    router.pem, router.key  the router's certificate (its host names and addresses in it)
    NAME.pem, NAME.key      one client certificate per identity (common name NAME)
    router.json5            the router's Zenoh configuration: listens on --router-listen with
                            TLS, accepts only clients whose certificate the CA signed (mTLS),
                            and lets each identity publish only its topics (access control)
    NAME.json5              each identity's client configuration: connects to the router with
                            its certificate (`rampguide <service> --zenoh-config DIR/NAME.json5`)

What it stops: a session without a certificate of this CA cannot connect at all; a session with
one can subscribe to everything, declare liveliness and publish heartbeats, but publishes data
only on the topics its identity names (keys `**/rampguide/*/<topic>...`, so in any deployment
namespace). What it does not: a host holding an identity's key is that identity; keep the keys
on the hosts that run those services.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from schemas import topics

__all__ = ["acl", "client_config", "make", "router_config"]

_DAYS = 825  # about two years and three months, the longest most TLS clients accept


def _key_pem(key: object) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM,  # type: ignore[attr-defined]
                             serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def _write(path: Path, data: bytes, private: bool) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _certificate(name: str, issuer: tuple[object, object] | None, hosts: Sequence[str],
                 ca: bool) -> tuple[object, object]:
    """(private key, certificate) for common name `name`, signed by issuer (key, cert), or
    self-signed where issuer is None."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    signer_key, signer = (key, None) if issuer is None else issuer
    b = (x509.CertificateBuilder().subject_name(subject)
         .issuer_name(subject if signer is None else signer.subject)  # type: ignore[attr-defined]
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=_DAYS))
         .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if ca:
        b = b.add_extension(x509.KeyUsage(
            digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
            key_encipherment=False, data_encipherment=False, key_agreement=False,
            encipher_only=False, decipher_only=False), critical=True)
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    if names:
        b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return key, b.sign(signer_key, hashes.SHA256())  # type: ignore[arg-type]


def acl(identities: Mapping[str, Sequence[str]]) -> dict[str, object]:
    """The router's access control: every identity may subscribe, query, declare liveliness
    and publish heartbeats; each publishes data only on its own topics."""
    common = ["subscribe", "deliver", "health"]
    rules: list[dict[str, object]] = [
        {"id": "subscribe", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_subscriber", "declare_queryable", "query", "reply",
                      "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": ["**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete"], "key_exprs": ["**"]},
        {"id": "health", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": ["**/" + topics.wildcard("health")]},
    ]
    subjects, policies = [], []
    for name, allowed in sorted(identities.items()):
        keys = ["**/" + topics.wildcard(t) for t in allowed]
        rule = f"publish-{name}"
        if keys:
            rules.append({"id": rule, "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete"], "key_exprs": keys})
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"subjects": [name], "rules": common + ([rule] if keys else [])})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def _tls(d: Path, name: str, side: str) -> dict[str, object]:
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
            f"{side}_private_key": str(d / f"{name}.key"),
            f"{side}_certificate": str(d / f"{name}.pem")}


def router_config(d: Path, listen: str, identities: Mapping[str, Sequence[str]]) -> dict:
    return {"mode": "router", "listen": {"endpoints": [listen]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": _tls(d, "router", "listen")}},
            "access_control": acl(identities)}


def client_config(d: Path, name: str, connect: str) -> dict:
    return {"mode": "client", "connect": {"endpoints": [connect]},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": _tls(d, name, "connect")}}}


def make(d: Path, router_listen: str, identities: Mapping[str, Sequence[str]],
         router_hosts: Sequence[str] = ()) -> list[Path]:
    """Write the CA, the router's and every identity's certificate and Zenoh configuration into
    d (the module docstring). A ValueError names a bad endpoint, identity or topic."""
    if not router_listen.startswith("tls/") or ":" not in router_listen:
        raise ValueError(f"--router-listen {router_listen!r}: a TLS endpoint, "
                         "tls/HOST:PORT")
    host = router_listen[4:].rsplit(":", 1)[0].strip("[]")
    wildcard = host in ("0.0.0.0", "::")
    if wildcard and not router_hosts:
        raise ValueError(f"--router-listen {router_listen!r} listens on every interface: give "
                         "the address clients connect to with --router-host")
    for name, allowed in identities.items():
        why = topics.bad_chunk(name)
        if why or name in ("ca", "router"):
            raise ValueError(f"identity {name!r} {why or 'is taken by the CA or the router'}")
        for t in allowed:
            if t not in topics.TOPICS:
                raise ValueError(f"identity {name}: unknown topic {t!r}; known: "
                                 f"{', '.join(sorted(topics.TOPICS))}")
    router = router_config(d, router_listen, identities)
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca_key, ca = _certificate("rampguide bus CA", None, (), ca=True)
    hosts = list(dict.fromkeys([*([] if wildcard else [host]), *router_hosts, "localhost",
                                "127.0.0.1"]))
    out = []
    for name, key, cert in [("ca", ca_key, ca),
                            ("router", *_certificate("router", (ca_key, ca), hosts, ca=False)),
                            *[(n, *_certificate(n, (ca_key, ca), (), ca=False))
                              for n in sorted(identities)]]:
        from cryptography.hazmat.primitives import serialization

        _write(d / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM),  # type: ignore
               private=False)
        _write(d / f"{name}.key", _key_pem(key), private=True)
        out += [d / f"{name}.pem", d / f"{name}.key"]
    to = router_hosts[0] if wildcard else host
    connect = f"tls/{'[' + to + ']' if ':' in to else to}:{router_listen.rsplit(':', 1)[1]}"
    _write(d / "router.json5", json.dumps(router, indent=2).encode(), False)
    out.append(d / "router.json5")
    for name in sorted(identities):
        _write(d / f"{name}.json5", json.dumps(client_config(d, name, connect),
                                               indent=2).encode(), private=False)
        out.append(d / f"{name}.json5")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rampguide keys bus",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--dir", type=Path, required=True, help="where to write (created, 0700)")
    ap.add_argument("--router-listen", required=True, metavar="tls/HOST:PORT")
    ap.add_argument("--router-host", action="append", default=[], metavar="HOST",
                    help="another name or address of the router's host (repeatable)")
    ap.add_argument("--identity", action="append", required=True, metavar="NAME:TOPIC,...",
                    help="a client identity and the topics it may publish (repeatable), e.g. "
                         "guidance:guidance,control")
    args = ap.parse_args(argv)
    identities: dict[str, list[str]] = {}
    for item in args.identity:
        name, _, rest = item.partition(":")
        identities[name] = [t.strip() for t in rest.split(",") if t.strip()]
    try:
        paths = make(args.dir, args.router_listen, identities, args.router_host)
    except ValueError as e:
        print(f"rampguide keys bus: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {len(paths)} files to {args.dir}: the router runs with --zenoh-config "
          f"{args.dir / 'router.json5'}, each service with --zenoh-config "
          f"{args.dir}/<identity>.json5; keep ca.key off the hosts")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
