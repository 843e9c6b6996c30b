"""``posecast loadtest``: a crowd load generator against a running server (loopback only).

C characters, S subscribers (several client processes), D dialogue managers posting B BML
blocks per second and emotion changes, for T seconds from the moment every subscriber
receives frames and every dialogue manager is connected; reports the achieved tick rate,
frames per second per subscriber, frame latency (p50/p99/max), BML-to-stroke latency,
dropped frames, errors, the set-up time, and the server's CPU and memory
(``--server-pid``). Exits 1 when a given target (``--target-fps``, ``--target-p99-ms``) is
missed, 2 on bad arguments, an unreachable server or a set-up that did not finish within
``--setup-timeout`` seconds. The work is done by ``posecast_client.loadgen``.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from posecast_client.loadgen import (
    LoadConfig,
    SetupError,
    default_processes,
    missed_targets,
    run_load,
)


def register(sub: Any) -> None:
    p = sub.add_parser(
        "loadtest",
        help="crowd load generator: subscribers and dialogue managers against a server",
        description="Load a running posecast server (loopback only) with subscribers and "
        "dialogue managers for a bounded time and report what they measured.",
    )
    p.add_argument("--url", default="http://127.0.0.1:8765", help="server base URL")
    p.add_argument("--key", default=None, help="API key (stream, control and admin scopes)")
    p.add_argument("--characters", "-C", type=int, default=20, help="characters created")
    p.add_argument("--subscribers", "-S", type=int, default=5, help="stream subscribers")
    p.add_argument("--select", type=int, default=0,
                   help="characters each subscriber selects (default 0 = all)")  # fmt: skip
    p.add_argument("--dialogue-managers", "-D", type=int, default=1,
                   help="control connections posting BML and emotion")  # fmt: skip
    p.add_argument("--bml-rate", "-B", type=float, default=1.0,
                   help="BML blocks per second per dialogue manager")  # fmt: skip
    p.add_argument("--emotion-rate", type=float, default=0.5,
                   help="emotion changes per second per dialogue manager")  # fmt: skip
    p.add_argument("--seconds", "-T", type=float, default=10.0, help="measured seconds")
    p.add_argument("--processes", type=int, default=default_processes(),
                   help="subscriber processes (default: CPU count, at most 8)")  # fmt: skip
    p.add_argument("--encoding", default="q16", choices=["q16", "f32", "pca"])
    p.add_argument("--broadcast", action="store_true",
                   help="subscribe on the server's broadcast stream port (stream_port in "
                   "/v1/health) instead of the HTTP port's /v1/stream")  # fmt: skip
    p.add_argument(
        "--no-create",
        action="store_true",
        help="use existing characters load-00000 ... instead of creating them",
    )
    p.add_argument("--lexeme", default="beat", help="gesture of the BML blocks")
    p.add_argument("--server-pid", type=int, default=None,
                   help="the server's process id, for its CPU and memory (psutil)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--setup-timeout", type=float, default=120.0,
                   help="seconds for every subscriber to receive frames and every dialogue "
                   "manager to connect before the measured window; exit 2 if they do not "
                   "(default 120)")  # fmt: skip
    p.add_argument("--target-fps", type=float, default=None,
                   help="exit 1 if a subscriber received fewer frames per second")  # fmt: skip
    p.add_argument("--target-p99-ms", type=float, default=None,
                   help="exit 1 if the p99 frame latency is higher")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = LoadConfig(
        url=args.url, key=args.key, characters=args.characters, subscribers=args.subscribers,
        select=args.select, dialogue_managers=args.dialogue_managers, bml_rate=args.bml_rate,
        emotion_rate=args.emotion_rate, seconds=args.seconds, processes=args.processes,
        encoding=args.encoding, create=not args.no_create, lexeme=args.lexeme,
        server_pid=args.server_pid, seed=args.seed, broadcast=args.broadcast,
        setup_timeout=args.setup_timeout,
    )  # fmt: skip
    try:
        cfg.check()
    except ValueError as e:
        print(f"posecast loadtest: error: {e}", file=sys.stderr)
        return 2
    import httpx

    try:
        result = run_load(cfg)
    except SetupError as e:
        print(f"posecast loadtest: error: {e}", file=sys.stderr)
        return 2
    except (OSError, httpx.HTTPError, ValueError) as e:
        print(f"posecast loadtest: error: cannot reach {args.url}: {e}", file=sys.stderr)
        return 2
    missed = missed_targets(result, args.target_fps, args.target_p99_ms)
    out = result.to_dict()
    out["targets"] = {"fps": args.target_fps, "p99_ms": args.target_p99_ms, "missed": missed}
    if args.json:
        print(json.dumps(out))
    else:
        print(summary(out))
    return 1 if missed else 0


def summary(r: dict[str, Any]) -> str:
    c = r["config"]
    lat, fps, bml, srv = (
        r["latency_ms"],
        r["frames_per_second_per_subscriber"],
        r["bml"],
        r["server"],
    )
    lines = [
        f"{c['characters']} characters, {c['subscribers']} subscribers "
        f"({'all' if not c['select'] else c['select']} each, {c['encoding']}"
        f"{', broadcast port' if c.get('broadcast') else ''}), "
        f"{c['dialogue_managers']} dialogue managers x {c['bml_rate']} BML/s, {r['seconds']} s",
        f"tick rate {r['tick_rate_achieved'] or float('nan'):.2f} Hz "
        f"(server {r['tick_rate_expected']} Hz)",
        f"frames/s per subscriber: mean {fps['mean']:.2f}, min {fps['min']:.2f}; "
        f"{r['subscribers_connected']} subscribers received frames",
        f"frame latency ms: p50 {lat.get('p50', float('nan')):.2f}, p99 "
        f"{lat.get('p99', float('nan')):.2f}, max {lat.get('max', float('nan')):.2f} "
        f"({lat.get('count', 0)} frames, {r['bytes_per_frame']:.0f} bytes each)",
        f"dropped frames {r['dropped_frames']} in {r['frame_gaps']} gaps",
        f"BML: {bml['sent']} sent, {bml['starts']} started, {bml['strokes']} strokes; to start "
        f"p50 {bml['to_start_ms'].get('p50', float('nan')):.1f} ms, to stroke p50 "
        f"{bml['to_stroke_ms'].get('p50', float('nan')):.1f} ms",
        "server: " + (", ".join(f"{k} {v:.1f}" for k, v in srv.items()) or "n/a (--server-pid)"),
        f"set-up {r['setup_s']:.1f} s: {r['clients_ready']} clients ready, "
        f"{r['clients_gave_up']} gave up",
        f"client processes: {r['clients_cpu_seconds']:.1f} CPU seconds (set-up included)",
        f"errors: {len(r['errors'])}" + (f" (first: {r['errors'][0]})" if r["errors"] else ""),
    ]
    if r["targets"]["missed"]:
        lines.append("MISSED: " + "; ".join(r["targets"]["missed"]))
    return "\n".join(lines)
