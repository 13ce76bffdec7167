"""Who may put what: Zenoh access control for a softfuse robot, with user-password identities.

Every process authenticates to the router with its own identity (zenoh usrpwd); the router
accepts only the identities of its credentials file and applies these rules (zenoh's
``access_control``, default deny):

* every identity may receive (egress) everything on ``softfuse/**``;
* services may put, declare subscribers, liveliness tokens and queries on ``softfuse/**``,
  except that only ``lqg`` may put on ``valves/command``, only ``chain_lqg`` on an arm's
  ``segment/{j}/valves/command``, and none on ``valves/estop`` or ``segment/{j}/valves/estop``;
* operators may put on ``valves/estop`` and ``segment/{j}/valves/estop``, and subscribe;
* readers (the laptop) may only subscribe.

A put that no rule allows is dropped by the router: it never reaches the valves.
``softfuse acl DIR`` writes ``access_control.json5``, ``credentials.txt`` (user:password lines
for the router) and one ``USER.password`` file per identity (mode 0600) to hand to each process
with ``--user USER --password-file DIR/USER.password``.
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path

from orchestration.catalog import SERVICES as _CATALOG

SERVICES = tuple(_CATALOG)
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                 "query"]


def access_control(services: tuple[str, ...] = SERVICES, operators: tuple[str, ...] = ("operator",),
                   readers: tuple[str, ...] = ("laptop",), commander: str = "lqg",
                   identity: str = "usernames", arm_commander: str = "chain_lqg") -> dict:
    """zenoh's ``access_control`` object for these identities.

    ``identity``: how a session proves who it is: ``usernames`` (user-password) or
    ``cert_common_names`` (mutual TLS: its certificate's CN). ``commander`` alone may command
    the robot's valves, ``arm_commander`` alone an arm's segments' valves.
    """
    if identity not in ("usernames", "cert_common_names"):
        raise ValueError(f"identity must be usernames or cert_common_names, got {identity!r}")
    everyone = list(services) + list(operators) + list(readers)
    not_commander = [s for s in services if s != commander]
    not_arm_commander = [s for s in services if s != arm_commander]
    rules = [
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": ALL_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "service", "permission": "allow", "flows": ["ingress"],
         "messages": ALL_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": READ_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "estop", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": ["softfuse/*/valves/estop",
                                            "softfuse/*/segment/*/valves/estop"]},
        {"id": "no-command", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": ["softfuse/*/valves/command"]},
        {"id": "no-segment-command", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": ["softfuse/*/segment/*/valves/command"]},
        {"id": "no-estop", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": ["softfuse/*/valves/estop",
                                                      "softfuse/*/segment/*/valves/estop"]},
    ]
    subjects = [{"id": name, identity: [name]} for name in everyone]
    policies = [
        {"rules": ["receive"], "subjects": everyone},
        {"rules": ["service", "no-estop"], "subjects": list(services)},
        {"rules": ["no-command"], "subjects": not_commander},
        {"rules": ["no-segment-command"], "subjects": not_arm_commander},
        {"rules": ["read", "estop"], "subjects": list(operators)},
        {"rules": ["read"], "subjects": list(readers)},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def write_certificates(directory: str | Path, router_names: tuple[str, ...] = ("localhost",),
                       router_ips: tuple[str, ...] = ("127.0.0.1",),
                       identities: tuple[str, ...] | None = None, days: int = 825) -> list[Path]:
    """A private CA and one certificate per identity (CN = the identity), with the
    ``cryptography`` package; plus ``access_control_tls.json5`` with subjects by common name.

    The router's certificate (CN ``router``) carries the names and addresses the others
    connect to (subject alternative names), so clients verify it by name. Every certificate
    serves both as client and server (mutual TLS). Keys are EC P-256, mode 0600.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError as exc:
        raise RuntimeError("softfuse acl --tls needs the cryptography package: "
                           "pip install 'softfuse[tls]'") from exc
    import datetime
    import ipaddress

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())

    def cn(name: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])

    def key_usage(*allowed: str) -> x509.KeyUsage:
        return x509.KeyUsage(**{u: u in allowed for u in (
            "digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
            "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only")})

    def issue(file: str, name: str, key: ec.EllipticCurvePrivateKey, ca: bool,
              *extensions: x509.ExtensionType) -> list[Path]:
        """FILE.pem (CN NAME, signed by the CA) and FILE.key (mode 0600)."""
        builder = (x509.CertificateBuilder().subject_name(cn(name)).issuer_name(cn("softfuse CA"))
                   .public_key(key.public_key()).serial_number(x509.random_serial_number())
                   .not_valid_before(now).not_valid_after(now + datetime.timedelta(days=days)))
        usage = ("key_cert_sign", "crl_sign") if ca else ("digital_signature",)
        for ext in (x509.BasicConstraints(ca=ca, path_length=None), key_usage(*usage),
                    x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                    x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                    *extensions):
            critical = isinstance(ext, x509.BasicConstraints | x509.KeyUsage)
            builder = builder.add_extension(ext, critical=critical)
        cert_file, key_file = out / f"{file}.pem", out / f"{file}.key"
        cert_file.write_bytes(builder.sign(ca_key, hashes.SHA256())
                              .public_bytes(serialization.Encoding.PEM))
        key_file.touch(mode=0o600)
        os.chmod(key_file, 0o600)  # before the key goes in, whatever the file was
        key_file.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                               serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
        return [cert_file, key_file]

    written = issue("ca", "softfuse CA", ca_key, True)[:1]  # ca.key: written, not listed
    both_ways = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                       ExtendedKeyUsageOID.CLIENT_AUTH])
    router_sans = [*map(x509.DNSName, router_names),
                   *(x509.IPAddress(ipaddress.ip_address(a)) for a in router_ips)]
    for name in ("router", *(identities or (*SERVICES, "operator", "laptop"))):
        sans = router_sans if name == "router" else [x509.DNSName(name)]
        written += issue(name, name, ec.generate_private_key(ec.SECP256R1()), False,
                         x509.SubjectAlternativeName(sans), both_ways)
    acl = out / "access_control_tls.json5"
    acl.write_text(json.dumps(access_control(identity="cert_common_names"), indent=2) + "\n")
    return [acl, *written]


def write_acl(directory: str | Path, identities: tuple[str, ...] | None = None) -> list[Path]:
    """access_control.json5, credentials.txt and USER.password files in ``directory``."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    names = identities or (*SERVICES, "operator", "laptop")
    lines = []
    written = [out / "access_control.json5", out / "credentials.txt"]
    for name in names:
        password = secrets.token_urlsafe(24)
        lines.append(f"{name}:{password}")
        path = out / f"{name}.password"
        path.write_text(password + "\n")
        os.chmod(path, 0o600)
        written.append(path)
    (out / "access_control.json5").write_text(json.dumps(access_control(), indent=2) + "\n")
    creds = out / "credentials.txt"
    creds.write_text("\n".join(lines) + "\n")
    os.chmod(creds, 0o600)
    return written
