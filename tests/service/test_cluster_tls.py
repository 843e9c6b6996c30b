"""A cluster over TLS with a user and password: nats-server with a certificate of a test
CA made here (openssl), the shard and the gateway given ``tls://user:pass@...`` and
``--nats-tls-ca``; they reach each other, and characters are created and streamed."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest
from cluster_support import ClusterProcess, NatsServer, frame_ids_with, shard_and_gateway

pytestmark = pytest.mark.server


def _certificates(d: Path) -> tuple[Path, Path, Path]:
    """A CA, and a certificate for 127.0.0.1 it signed: (ca.pem, server.pem, server.key)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.fail("openssl is needed to make the test's certificates")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-subj", "/CN=posecast test CA", "-days", "2")  # fmt: skip
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr",
        "-subj", "/CN=127.0.0.1")  # fmt: skip
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "san.ext")  # fmt: skip
    return d / "ca.pem", d / "server.pem", d / "server.key"


def test_a_cluster_over_tls_with_a_password(tmp_path: Path, starter_db_file: Path) -> None:
    ca, cert, key = _certificates(tmp_path)
    nats = NatsServer(tmp_path / "js", tmp_path / "nats.log",
                      extra=["--tls", "--tlscert", str(cert), "--tlskey", str(key),
                             "--user", "posecast", "--pass", "s3cret-pass"])  # fmt: skip
    url = f"tls://posecast:s3cret-pass@127.0.0.1:{nats.port}"
    common = ["--database", str(starter_db_file), "--nats", url, "--nats-tls-ca", str(ca),
              "--log-level", "warning"]  # fmt: skip
    procs: list[ClusterProcess] = []
    try:
        gw = shard_and_gateway(common, "t1", tmp_path, procs)
        with httpx.Client(timeout=30) as h:
            assert h.post(f"{gw.url}/v1/characters", json={"id": "over-tls"}).status_code == 201

        assert "over-tls" in frame_ids_with(gw.url, "over-tls")

        async def without_password() -> str:
            import ssl

            import nats

            ctx = ssl.create_default_context(cafile=str(ca))
            try:
                nc = await nats.connect(f"tls://127.0.0.1:{nats_port}", tls=ctx,
                                        allow_reconnect=False, connect_timeout=5,
                                        max_reconnect_attempts=0)  # fmt: skip
            except Exception as e:
                return f"{type(e).__name__}: {e}"
            await nc.close()
            return "connected"

        nats_port = nats.port
        refused = asyncio.run(without_password())
        assert refused != "connected" and "uthoriz" in refused, refused
    finally:
        for p in reversed(procs):
            p.stop()
        nats.stop()
