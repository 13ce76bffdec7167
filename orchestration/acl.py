"""Who may put what: Zenoh access control for a softfuse robot, with user-password identities.

Every process authenticates to the router with its own identity (zenoh usrpwd); the router
accepts only the identities of its credentials file and applies these rules (zenoh's
``access_control``, default deny):

* every identity may receive (egress) everything on ``softfuse/**``;
* services may put, declare subscribers, liveliness tokens and queries on ``softfuse/**``,
  except that only ``lqg`` may put on ``valves/command`` and none may put on ``valves/estop``;
* operators may put on ``valves/estop`` and subscribe;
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

SERVICES = ("imu", "wire", "fusion", "lqg", "valves", "mocap", "monitor", "plant")
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
READ_MESSAGES = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query",
                 "query"]


def access_control(services: tuple[str, ...] = SERVICES, operators: tuple[str, ...] = ("operator",),
                   readers: tuple[str, ...] = ("laptop",), commander: str = "lqg") -> dict:
    """zenoh's ``access_control`` object for these identities."""
    everyone = list(services) + list(operators) + list(readers)
    not_commander = [s for s in services if s != commander]
    rules = [
        {"id": "receive", "permission": "allow", "flows": ["egress"],
         "messages": ALL_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "service", "permission": "allow", "flows": ["ingress"],
         "messages": ALL_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": READ_MESSAGES, "key_exprs": ["softfuse/**"]},
        {"id": "estop", "permission": "allow", "flows": ["ingress"],
         "messages": ["put"], "key_exprs": ["softfuse/*/valves/estop"]},
        {"id": "no-command", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": ["softfuse/*/valves/command"]},
        {"id": "no-estop", "permission": "deny", "flows": ["ingress"],
         "messages": ["put", "delete"], "key_exprs": ["softfuse/*/valves/estop"]},
    ]
    subjects = [{"id": name, "usernames": [name]} for name in everyone]
    policies = [
        {"rules": ["receive"], "subjects": everyone},
        {"rules": ["service", "no-estop"], "subjects": list(services)},
        {"rules": ["no-command"], "subjects": not_commander},
        {"rules": ["read", "estop"], "subjects": list(operators)},
        {"rules": ["read"], "subjects": list(readers)},
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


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
