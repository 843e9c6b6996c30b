"""``posecast serve``: run the daemon (REST, pose stream and control sockets)."""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from pydantic import ValidationError

from ..service.errors import describe_validation
from ..service.settings import Limits, Scope, SettingsError, load_settings

#: Flags of the limits, by field name.
LIMIT_FLAGS = {
    "max_body_bytes": int,
    "max_ws_message_bytes": int,
    "max_behaviours_per_block": int,
    "max_characters": int,
    "max_subscriptions_per_connection": int,
    "max_stream_connections": int,
    "requests_per_second": float,
    "request_burst": int,
    "slow_subscriber_seconds": float,
    "stream_send_buffer_bytes": int,
    "stream_write_limit_bytes": int,
    "control_queue_messages": int,
    "header_timeout_seconds": float,
    "keep_alive_seconds": int,
    "max_connections": int,
    "auth_failures_per_second": float,
    "auth_failure_burst": int,
}


def register(sub: Any) -> None:
    p = sub.add_parser(
        "serve",
        help="run the animation server",
        description="Run the posecast daemon: characters, BML and emotion in over REST and "
        "WebSocket, fixed-rate pose streams out. Every option can also come from the "
        "environment (POSECAST_<NAME>, limits as POSECAST_LIMITS__<NAME>) or a TOML file "
        "(--config); flags win over the environment, which wins over the file.",
    )
    p.add_argument("--config", metavar="FILE", help="TOML settings file")
    p.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (default 8765; 0 = any free port)")
    p.add_argument(
        "--stream-port",
        type=int,
        help="port of the broadcast pose stream (default: port + 1, any free one when "
        "--port is 0; 0 = any free port; -1 = off)",
    )
    p.add_argument("--tick-rate", type=float, help="ticks per second, 1-120 (default 30)")
    p.add_argument(
        "--database",
        help="motion database file (default: the built-in one, "
        "real motion capture; 'starter': the procedural starter database)",
    )
    p.add_argument(
        "--starter",
        action="store_true",
        default=None,
        help="run on the procedural starter database (same as --database starter)",
    )
    p.add_argument("--seed", type=int, help="simulation seed (default 0)")
    p.add_argument(
        "--api-key",
        action="append",
        metavar="KEY=SCOPES",
        help="an API key and its comma-separated scopes (stream, control, admin); repeatable",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        help="directory of the state kept across restarts (default: "
        "$XDG_DATA_HOME/posecast/state, i.e. ~/.local/share/posecast/state)",
    )
    p.add_argument(
        "--no-state",
        dest="state",
        action="store_false",
        default=None,
        help="keep nothing across restarts (everything lives in memory)",
    )
    p.add_argument(
        "--snapshot-seconds",
        type=float,
        help="seconds between engine snapshots (default 5; 0 = only at shutdown)",
    )
    p.add_argument(
        "--gc-freeze-every",
        type=int,
        metavar="N",
        help="after the warm-up and after every N characters that came or went, move the "
        "objects alive out of the garbage collector's full collections (default 1000; 0: "
        "never)",
    )
    p.add_argument(
        "--allowed-origin",
        action="append",
        metavar="ORIGIN",
        help="a web origin (scheme://host[:port], or '*') whose pages may call the API and "
        "open sockets; repeatable (default: same origin only)",
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        metavar="NAME",
        help="a host name the server answers to (Host header); repeatable (default without "
        "keys: localhost, 127.0.0.1, ::1 and the bind address)",
    )
    p.add_argument(
        "--insecure-bind",
        action="store_true",
        default=None,
        help="allow a non-loopback address without API keys",
    )
    p.add_argument(
        "--demo",
        type=int,
        nargs="?",
        const=12,
        metavar="N",
        help="start with a demo crowd of N characters (default 12)",
    )
    p.add_argument(
        "--no-demo-gestures",
        dest="demo_gestures",
        action="store_false",
        default=None,
        help="the demo crowd does not gesture",
    )
    p.add_argument("--pca-components", type=int, help="size of the 'pca' encoding's basis")
    p.add_argument(
        "--step-in-thread",
        dest="step_in_thread",
        action="store_true",
        default=None,
        help="run the engine step in a worker thread instead of on the event loop",
    )
    p.add_argument(
        "--engine-backend",
        choices=("auto", "numpy", "numba"),
        help="the engine's pose pipeline (default auto: numba if installed, else numpy)",
    )
    p.add_argument(
        "--no-numba-wide",
        dest="numba_wide",
        action="store_false",
        default=None,
        help="compile the numba kernels for 256-bit vectors even on AVX-512 CPUs "
        "(default: 512-bit there, ~20%% faster)",
    )
    p.add_argument("--log-level", help="uvicorn log level (default info)")
    p.add_argument(
        "--vmc",
        action="append",
        metavar="HOST:PORT:CHARACTER",
        help="send a character's pose as VMC (OSC over UDP, Unity axes) to HOST:PORT; "
        "repeatable; loopback only unless --vmc-allow-remote",
    )
    p.add_argument(
        "--vmc-allow-remote",
        action="store_true",
        default=None,
        help="allow VMC targets outside loopback",
    )
    c = p.add_argument_group(
        "cluster",
        "run as one process of a cluster on NATS (README: Running a cluster); without "
        "--nats, one process does everything",
    )
    c.add_argument(
        "--nats",
        metavar="URL",
        help="NATS server URL(s), comma-separated "
        "(nats://host:4222, tls://...); JetStream must be on",
    )
    c.add_argument(
        "--role",
        choices=("engine", "gateway"),
        help="engine: an engine shard (no HTTP); gateway: the API, sockets and viewer, no engine",
    )
    c.add_argument(
        "--shard-id",
        metavar="ID",
        help="an engine shard's id (default: random; "
        "give a fixed one to restart a shard as itself)",
    )
    c.add_argument(
        "--rebalance-rate",
        type=float,
        default=None,
        metavar="N",
        help="an engine shard holding more than its share of the cluster's characters "
        "hands at most N a second to the emptiest shard, whole state and all "
        "(default 20; 0: never)",
    )
    c.add_argument("--nats-creds", metavar="FILE", help="NATS credentials file (JWT + NKey)")
    c.add_argument("--nats-tls-ca", metavar="FILE", help="CA file to verify a tls:// server")
    c.add_argument(
        "--nats-prefix",
        default="posecast",
        help="first token of the cluster's subjects and buckets (default posecast)",
    )
    g = p.add_argument_group("limits")
    for name, kind in LIMIT_FLAGS.items():
        field = Limits.model_fields[name]
        g.add_argument(
            "--" + name.replace("_", "-"),
            type=kind,
            help=f"{field.description} (default {field.default})",
        )
    p.set_defaults(func=run)


def parse_api_keys(items: list[str]) -> dict[str, list[str]]:
    """``KEY=scope,scope`` items -> ``{KEY: [scopes]}``; raises ValueError naming the item."""
    out: dict[str, list[str]] = {}
    valid = {s.value for s in Scope}
    for item in items:
        key, sep, scopes = item.rpartition("=")
        if not sep or not key:
            raise ValueError(f"--api-key {item[:4]}...: expected KEY=SCOPES, e.g. KEY=control")
        names = [s.strip() for s in scopes.split(",") if s.strip()]
        bad = [s for s in names if s not in valid]
        if bad or not names:
            raise ValueError(
                f"--api-key {key[:3]}...: scopes must be among {', '.join(sorted(valid))}, "
                f"got {scopes!r}"
            )
        out[key] = names
    return out


def overrides_from(args: argparse.Namespace) -> dict[str, Any]:
    """The settings given as flags (flags left out do not override other sources)."""
    out: dict[str, Any] = {}
    for name in (
        "host",
        "port",
        "stream_port",
        "tick_rate",
        "database",
        "seed",
        "insecure_bind",
        "demo",
        "demo_gestures",
        "pca_components",
        "step_in_thread",
        "engine_backend",
        "numba_wide",
        "log_level",
        "vmc_allow_remote",
        "state_dir",
        "state",
        "snapshot_seconds",
        "gc_freeze_every",
    ):
        v = getattr(args, name, None)
        if v is not None:
            out[name] = v
    if args.vmc:
        from ..service.vmc_sender import parse_vmc_target

        remote = bool(args.vmc_allow_remote)
        out["vmc"] = [str(parse_vmc_target(t, allow_remote=remote)) for t in args.vmc]
    if getattr(args, "starter", None):
        if "database" in out:
            raise ValueError("give --database or --starter, not both")
        out["database"] = "starter"
    if args.api_key:
        out["api_keys"] = parse_api_keys(args.api_key)
    if args.allowed_origin:
        out["allowed_origins"] = args.allowed_origin
    if args.allowed_host:
        out["allowed_hosts"] = args.allowed_host
    limits = {n: getattr(args, n) for n in LIMIT_FLAGS if getattr(args, n, None) is not None}
    if limits:
        out["limits"] = limits
    return out


def cluster_options(args: argparse.Namespace) -> Any:
    """The NATS options of ``--nats`` (None: one process); ValueError for flags that do
    not go together."""
    from ..service.cluster.bus import BusOptions, check_prefix, check_shard_id

    if args.nats is None:
        if (
            args.role
            or args.shard_id
            or args.nats_creds
            or args.nats_tls_ca
            or (args.rebalance_rate is not None)
        ):
            raise ValueError(
                "--role, --shard-id, --rebalance-rate, --nats-creds and --nats-tls-ca need --nats"
            )
        return None
    if args.role is None:
        raise ValueError("--nats needs --role engine or --role gateway")
    if args.shard_id is not None:
        if args.role != "engine":
            raise ValueError("--shard-id is for --role engine")
        check_shard_id(args.shard_id)
    if args.rebalance_rate is not None:
        if args.role != "engine":
            raise ValueError("--rebalance-rate is for --role engine")
        if not (math.isfinite(args.rebalance_rate) and 0 <= args.rebalance_rate <= 10_000):
            raise ValueError(f"--rebalance-rate must be in [0, 10000], got {args.rebalance_rate}")
    for f in (args.nats_creds, args.nats_tls_ca):
        if f is not None:
            with open(f, "rb") as fh:  # OSError (missing, unreadable) names the file
                if not fh.read(1):
                    raise ValueError(f"{f} is empty")
    return BusOptions(args.nats, args.nats_creds, check_prefix(args.nats_prefix), args.nats_tls_ca)


def run(args: argparse.Namespace) -> int:
    from ..service.runner import run as serve

    try:
        settings = load_settings(args.config, **overrides_from(args))
        cluster = cluster_options(args)
        if cluster is not None and args.role == "engine":
            from ..service.cluster.shard import REBALANCE_RATE, run_shard

            rate = REBALANCE_RATE if args.rebalance_rate is None else args.rebalance_rate
            return run_shard(settings, cluster, args.shard_id, rate)
        return serve(settings, cluster)
    except ValidationError as e:
        print(f"posecast serve: error: {describe_validation(e.errors())}", file=sys.stderr)
        return 2
    except (SettingsError, ValueError, OSError) as e:
        print(f"posecast serve: error: {e}", file=sys.stderr)
        return 2
