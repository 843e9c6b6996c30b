"""Shared pytest fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from serve_process import ServeProcess

REPO_ROOT = Path(__file__).resolve().parents[1]
#: The real motion-capture sets (never copied into the repository).
MOCAP = REPO_ROOT.parent / "shared" / "mocap"


#: Fixtures that mark a test as needing the real motion capture (``-m mocap``) or a real
#: server process (``-m server``); ``make test-fast`` deselects both, and ``browser``.
MOCAP_FIXTURES = frozenset({"mocap_dir", "mocap_db", "mocap_db_build"})
SERVER_FIXTURES = frozenset({"serve", "service", "strict_service"})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Add the ``mocap`` and ``server`` markers from the fixtures each test uses (directly
    or through other fixtures), so that the lanes never depend on a hand-kept list."""
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if names & MOCAP_FIXTURES:
            item.add_marker(pytest.mark.mocap)
        if names & SERVER_FIXTURES:
            item.add_marker(pytest.mark.server)


@pytest.fixture(scope="session")
def mocap_dir() -> Path:
    """``../shared/mocap``; missing: a failure under CI (env CI set), else a skip."""
    if not MOCAP.is_dir():
        msg = f"real motion-capture data not found at {MOCAP}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return MOCAP


@pytest.fixture(scope="session")
def starter_db():  # type: ignore[no-untyped-def]
    """The built-in synthetic starter database (built once per test session)."""
    from posecast.engine.database.synthetic import build_starter_database

    return build_starter_database()


@pytest.fixture(scope="session")
def mocap_db_build(mocap_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    """The database built from all of ``../shared/mocap`` with the committed manifest,
    once per session: ``(path of the saved file, build seconds)``."""
    import time

    from posecast.formats.database import save_database
    from posecast.formats.mocapdb import build_database

    out = tmp_path_factory.mktemp("mocapdb") / "mocap.db"
    t0 = time.perf_counter()
    db = build_database([mocap_dir], progress=False)
    save_database(db, out)
    return out, time.perf_counter() - t0


@pytest.fixture(scope="session")
def mocap_db(mocap_db_build: tuple[Path, float]) -> Path:
    """Path of the motion-capture database built once per session (see mocap_db_build)."""
    return mocap_db_build[0]


# --------------------------------------------------------------------------- posecast serve
# Service tests run a real ``posecast serve`` in a subprocess on a free port (``--port 0``;
# the server prints the URL it listens on), so that they exercise uvicorn, real sockets and
# the process's own event loop and tick thread, and compete for the CPU like real clients.


class RunningServer(ServeProcess):
    """A ``posecast serve --port 0 ARGS`` subprocess (``serve_process.ServeProcess``):
    ``url`` (waits up to 120 s, fails with its log), its log file, ``stop()``, ``kill()``;
    ``nofile``: its open-file limit (soft and hard)."""

    def __init__(
        self,
        args: list[str],
        log_path: Path,
        env: dict[str, str] | None = None,
        nofile: int | None = None,
    ):
        def limit_files() -> None:  # in the child: its open-file limit (soft and hard)
            import resource

            assert nofile is not None
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

        super().__init__(
            ["--port", "0", *args], log_path, env, limit_files if nofile is not None else None
        )


@pytest.fixture(scope="session")
def starter_db_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The starter database saved once, so servers map it instead of rebuilding it."""
    from posecast.engine.database.synthetic import build_starter_database
    from posecast.formats.database import save_database

    path = tmp_path_factory.mktemp("starterdb") / "starter.db"
    save_database(build_starter_database(), path)
    return path


@pytest.fixture(scope="session")
def serve(tmp_path_factory: pytest.TempPathFactory, starter_db_file: Path):  # type: ignore[no-untyped-def]
    """Factory of ``posecast serve`` subprocesses on the starter database, stopped at the
    end of the session: ``serve(*flags, env=None, nofile=None) -> RunningServer`` (starts
    at once; ``.url`` waits until it listens; ``nofile``: its open-file limit)."""
    servers: list[RunningServer] = []
    logs = tmp_path_factory.mktemp("serve")

    def make(
        *flags: str, env: dict[str, str] | None = None, nofile: int | None = None
    ) -> RunningServer:
        args = ["--database", str(starter_db_file), "--log-level", "warning", *flags]
        if "--state-dir" not in flags:  # never the user's own state directory
            args.append("--no-state")
        srv = RunningServer(args, logs / f"server{len(servers)}.log", env, nofile)
        servers.append(srv)
        return srv

    yield make
    for srv in servers:
        srv.stop()


#: API keys of the shared test server, by scope.
ADMIN_KEY = "test-admin-key-0001"
CONTROL_KEY = "test-control-key-0001"
STREAM_KEY = "test-stream-key-0001"


@pytest.fixture(scope="session")
def service(serve, strict_service) -> RunningServer:  # type: ignore[no-untyped-def]
    """The shared service-test server: API keys for each scope, 30 Hz, default limits
    except a 64 KiB body/message limit, 4 subscriptions per connection, 400 characters,
    and 2,000 requests a second per key (burst 4,000: the suite's walkers send hundreds
    back to back; rate limiting is the strict server's test). (It starts the strict
    server too, so that both boot in parallel.)"""
    return serve(  # type: ignore[no-any-return]
        "--api-key", f"{ADMIN_KEY}=admin", "--api-key", f"{CONTROL_KEY}=control",
        "--api-key", f"{STREAM_KEY}=stream",
        "--max-body-bytes", "65536", "--max-ws-message-bytes", "65536",
        "--max-subscriptions-per-connection", "4", "--max-characters", "400",
        "--requests-per-second", "2000", "--request-burst", "4000",
    )  # fmt: skip


#: Admin keys of the strict test server, one per test (each key has its own rate bucket).
STRICT_KEYS = {name: f"strict-{name}-key-0001" for name in ("limits", "rate", "stream", "ws")}


@pytest.fixture(scope="session")
def strict_service(serve) -> RunningServer:  # type: ignore[no-untyped-def]
    """A server with tight limits: subscribers are dropped after 1.5 s without progress
    (64 KiB socket buffers), 4 KiB bodies and messages, 2 subscriptions per connection,
    30 characters, 40 requests per second (burst 40) per key; admin keys ``STRICT_KEYS``."""
    keys = [a for k in STRICT_KEYS.values() for a in ("--api-key", f"{k}=admin")]
    return serve(  # type: ignore[no-any-return]
        *keys,
        "--max-body-bytes", "4096", "--max-ws-message-bytes", "4096",
        "--max-subscriptions-per-connection", "2", "--max-characters", "30",
        "--requests-per-second", "40", "--request-burst", "40",
        "--slow-subscriber-seconds", "1.5", "--stream-send-buffer-bytes", "65536",
    )  # fmt: skip
