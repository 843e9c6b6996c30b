"""NATS decentralized authentication made here for a test: an operator, a system account,
an account with JetStream, a user of it, their JWTs (ed25519 over ``header.claims``,
as the ``nats-io/jwt`` v2 library writes them), a nats-server configuration that trusts
the operator (memory resolver, the accounts preloaded) and the user's credentials file."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import nkeys


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


@dataclass(frozen=True)
class Key:
    """One nkey: its seed (``S...``) and public key (``O...``, ``A...``, ``U...``)."""

    seed: bytes
    public: str

    @classmethod
    def new(cls, prefix: int) -> Key:
        seed = nkeys.encode_seed(os.urandom(32), prefix)
        kp = nkeys.from_seed(bytearray(seed))
        return cls(bytes(seed), kp.public_key.decode())

    def sign(self, data: bytes) -> bytes:
        return bytes(nkeys.from_seed(bytearray(self.seed)).sign(data))


def jwt(issuer: Key, subject: str, name: str, nats: dict[str, Any]) -> str:
    """A JWT of ``nats`` claims about ``subject``, issued and signed by ``issuer``."""
    claims: dict[str, Any] = {
        "iat": int(time.time()),
        "iss": issuer.public,
        "name": name,
        "sub": subject,
        "nats": {**nats, "version": 2},
    }
    digest = hashlib.sha256(json.dumps(claims, sort_keys=True).encode()).digest()
    claims["jti"] = base64.b32encode(digest).decode().rstrip("=")
    head = _b64(json.dumps({"typ": "JWT", "alg": "ed25519-nkey"}).encode())
    body = _b64(json.dumps(claims).encode())
    sig = _b64(issuer.sign(f"{head}.{body}".encode()))
    return f"{head}.{body}.{sig}"


UNLIMITED = {
    "subs": -1, "data": -1, "payload": -1, "imports": -1, "exports": -1, "wildcards": True,
    "conn": -1, "leaf": -1, "mem_storage": -1, "disk_storage": -1, "streams": -1,
    "consumer": -1,
}  # fmt: skip


def operator_setup(d: Path, port: int) -> tuple[Path, Path]:
    """Write ``server.conf`` (loopback ``port``; JetStream comes from the command line,
    ``-js -sd``) and the user's ``user.creds`` in ``d``; returns their paths."""
    op = Key.new(nkeys.PREFIX_BYTE_OPERATOR)
    sys_acc = Key.new(nkeys.PREFIX_BYTE_ACCOUNT)
    acc = Key.new(nkeys.PREFIX_BYTE_ACCOUNT)
    user = Key.new(nkeys.PREFIX_BYTE_USER)
    op_jwt = jwt(op, op.public, "posecast-test-operator", {"type": "operator"})
    sys_jwt = jwt(op, sys_acc.public, "SYS", {"type": "account", "limits": {
        k: v for k, v in UNLIMITED.items() if k not in ("mem_storage", "disk_storage",
                                                        "streams", "consumer")}})  # fmt: skip
    acc_jwt = jwt(op, acc.public, "posecast", {"type": "account", "limits": UNLIMITED})
    user_jwt = jwt(acc, user.public, "posecast-user", {
        "type": "user", "pub": {}, "sub": {}, "subs": -1, "data": -1, "payload": -1})  # fmt: skip
    (d / "operator.jwt").write_text(op_jwt)
    conf = d / "server.conf"
    conf.write_text(
        f'host: "127.0.0.1"\nport: {port}\n'
        f'operator: "{d / "operator.jwt"}"\n'
        f'system_account: "{sys_acc.public}"\n'
        "resolver: MEMORY\n"
        f'resolver_preload: {{\n  {sys_acc.public}: "{sys_jwt}"\n  {acc.public}: "{acc_jwt}"\n}}\n'
    )
    creds = d / "user.creds"
    creds.write_text(
        "-----BEGIN NATS USER JWT-----\n"
        f"{user_jwt}\n"
        "------END NATS USER JWT------\n\n"
        "************************* IMPORTANT *************************\n"
        "NKEY Seed printed below can be used to sign and prove identity.\n\n"
        "-----BEGIN USER NKEY SEED-----\n"
        f"{user.seed.decode()}\n"
        "------END USER NKEY SEED------\n"
    )
    creds.chmod(0o600)
    return conf, creds
