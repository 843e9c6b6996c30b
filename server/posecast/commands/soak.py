"""``posecast bench soak``: a long run of mixed traffic against a real server, watching its
memory and latency for leaks and drift.

For ``--minutes M`` (after a warm-up of ``--warmup`` seconds that is not measured), one
asyncio process keeps up, all at once:

* **character churn**: a pool of ``--characters`` characters, one created and the
  oldest deleted every ``1 / --churn`` seconds (random presets, emotions, positions);
* **dialogue managers** (``--dialogue-managers``, control sockets): BML blocks (a
  gesture or a head nod) at ``--bml-rate`` and emotions at ``--emotion-rate`` per
  second each, to random characters of the pool (a character deleted meanwhile is
  answered ``unknown_character``: counted as a race, not an error);
* **REST traffic**: a PATCH of a profile and a PUT of an emotion per churn step;
* **subscribers** (``--subscribers``) that connect, subscribe to every character (q16),
  read frames for 5 to 20 seconds, leave and come back;
* a **sampler** every ``--sample-seconds``: the server's resident memory (``/proc``),
  ``GET /v1/health`` latency and status, and ``/metrics`` (ticks run, skipped, failed,
  characters isolated).

Without ``--url`` it starts ``posecast serve`` itself (its own state directory in a
temporary folder, so the store's writes are part of the load) and stops it with SIGTERM
at the end. The report: resident memory at the start of the measured part and at the
end, its growth and least-squares slope (MiB per hour), REST and frame latency
percentiles, counts of everything done, and every error by kind; exit status 1 when
there were errors (or the server exited badly).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


def register(bs: Any) -> None:
    """Add ``soak`` to the ``bench`` sub-commands."""
    q = bs.add_parser("soak", help="long mixed traffic against a server: memory and latency")
    q.add_argument("--minutes", type=float, required=True, help="measured minutes")
    q.add_argument("--url", default=None, help="a running server (default: start one)")
    q.add_argument("--key", default=None, help="its admin API key, if it has keys")
    q.add_argument("--server-pid", type=int, default=None, help="its process id (memory)")
    q.add_argument("--database", default=None, help="database of the server it starts")
    q.add_argument("--characters", type=int, default=100, help="characters in the pool")
    q.add_argument("--churn", type=float, default=2.0, help="creations (and deletions) /s")
    q.add_argument("--subscribers", type=int, default=8, help="subscribers at a time")
    q.add_argument("--dialogue-managers", type=int, default=4, help="control sockets")
    q.add_argument("--bml-rate", type=float, default=2.0, help="blocks /s per manager")
    q.add_argument("--emotion-rate", type=float, default=2.0, help="emotions /s per manager")
    q.add_argument("--sample-seconds", type=float, default=10.0, help="sampling period")
    q.add_argument("--warmup", type=float, default=30.0, help="unmeasured seconds first")
    q.add_argument("--seed", type=int, default=0, help="seed of the traffic's choices")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run)


@dataclass
class Tally:
    """What the traffic did and saw (appended to by every task)."""

    measuring: bool = False
    counts: Counter[str] = field(default_factory=Counter)
    errors: Counter[str] = field(default_factory=Counter)
    error_examples: dict[str, str] = field(default_factory=dict)
    rest_ms: list[float] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)
    health_ms: list[float] = field(default_factory=list)
    samples: list[dict[str, Any]] = field(default_factory=list)

    def error(self, kind: str, detail: str) -> None:
        self.errors[kind] += 1
        self.error_examples.setdefault(kind, detail[:300])


def rss_mib(pid: int) -> float | None:
    """Resident memory of process ``pid``, MiB (Linux ``/proc``; else psutil if present)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
        m = re.search(r"^VmRSS:\s+(\d+)\s+kB", text, re.MULTILINE)
        return int(m.group(1)) / 1024 if m else None
    except OSError:
        pass
    try:
        import psutil

        return float(psutil.Process(pid).memory_info().rss) / 2**20
    except Exception:
        return None


def start_server(
    database: str | None, state_dir: Path
) -> tuple[subprocess.Popen[bytes], str, Path]:
    """``posecast serve`` on a free loopback port with its state in ``state_dir``."""
    log_path = state_dir.parent / "server.log"
    log = open(log_path, "wb")  # handed to the child, closed right after
    cmd = [
        sys.executable,
        "-m",
        "posecast.cli",
        "serve",
        "--port",
        "0",
        "--log-level",
        "warning",
        "--state-dir",
        str(state_dir),
        "--requests-per-second",
        "0",
    ]
    if database:
        cmd += ["--database", database]
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    log.close()  # the child has its own copy of the descriptor
    t_end = time.monotonic() + 180
    while time.monotonic() < t_end:
        m = re.search(r"posecast: listening on (http://\S+)", log_path.read_text(errors="replace"))
        if m:
            return proc, m.group(1), log_path
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    proc.kill()
    proc.wait()
    raise RuntimeError(f"the server did not start:\n{log_path.read_text(errors='replace')[-3000:]}")


def _pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None, "n": 0}
    a = np.asarray(values)
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "n": int(a.size),
    }


def _metric(text: str, name: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and (line[len(name)] in " {"):
            total += float(line.rsplit(" ", 1)[1])
    return total


async def soak(args: argparse.Namespace, url: str, pid: int | None) -> dict[str, Any]:
    import httpx

    from posecast_client import Disconnected, ServerError, connect

    rng = random.Random(args.seed)
    tally = Tally()
    headers = {"Authorization": f"Bearer {args.key}"} if args.key else {}
    http = httpx.AsyncClient(base_url=url, headers=headers, timeout=30.0)
    pool: list[str] = []
    serial = 0
    presets = ["default", "acted", "calm", "restless", "fidgety", "stoic"]
    stop = asyncio.Event()
    lexicon = (await http.get("/v1/lexicon")).json()["lexemes"]
    lexemes = [lx for lx in ("beat", "wave", "nod", "shrug", "offer") if lx in lexicon] or lexicon[
        :3
    ]

    async def rest(method: str, path: str, **kw: Any) -> httpx.Response | None:
        t0 = time.perf_counter()
        try:
            r = await http.request(method, path, **kw)
        except httpx.HTTPError as e:
            tally.error("rest_transport", f"{method} {path}: {e!r}")
            return None
        if tally.measuring:
            tally.rest_ms.append((time.perf_counter() - t0) * 1e3)
        tally.counts[f"rest_{r.status_code}"] += 1
        return r

    def expect(r: httpx.Response | None, ok: tuple[int, ...], what: str) -> bool:
        if r is None:
            return False
        if r.status_code in ok:
            return True
        code = r.json().get("error", {}).get("code", "?") if r.content else "?"
        if code == "unknown_character":
            tally.counts["races"] += 1  # deleted by the churn meanwhile
        else:
            tally.error(f"{what}_{r.status_code}_{code}", r.text)
        return False

    async def create() -> None:
        nonlocal serial
        serial += 1
        cid = f"soak-{serial:06d}"
        body = {
            "id": cid,
            "profile": rng.choice(presets),
            "emotion": {"evaluation": rng.uniform(-0.7, 0.7), "activation": rng.uniform(-0.7, 0.7)},
            "position": [rng.uniform(-20, 20), 0.0, rng.uniform(-20, 20)],
            "heading": rng.uniform(-3, 3),
        }
        if expect(await rest("POST", "/v1/characters", json=body), (201,), "create"):
            pool.append(cid)
            tally.counts["created"] += 1

    async def churner() -> None:
        while len(pool) < args.characters and not stop.is_set():
            await create()
        period = 1.0 / args.churn
        while not stop.is_set():
            await asyncio.sleep(period)
            await create()
            if len(pool) > args.characters:
                old = pool.pop(0)
                if expect(await rest("DELETE", f"/v1/characters/{old}"), (204,), "delete"):
                    tally.counts["deleted"] += 1
            if pool:
                c = rng.choice(pool)
                prof = {"preset": rng.choice(presets), "pause_min": rng.uniform(0.5, 4.0)}
                expect(
                    await rest("PATCH", f"/v1/characters/{c}", json={"profile": prof}),
                    (200,),
                    "patch",
                )
                emo = {
                    "evaluation": rng.uniform(-1, 1) * 0.7,
                    "activation": rng.uniform(-1, 1) * 0.7,
                }
                expect(
                    await rest("PUT", f"/v1/characters/{c}/emotion", json=emo), (200,), "emotion"
                )

    async def manager(i: int) -> None:
        n = 0
        while not stop.is_set():
            try:
                client = await connect(url, args.key, endpoint="control")
            except (OSError, Disconnected, TimeoutError) as e:
                tally.error("control_connect", repr(e))
                await asyncio.sleep(1.0)
                continue
            try:
                while not stop.is_set():
                    await asyncio.sleep(1.0 / (args.bml_rate + args.emotion_rate))
                    if not pool:
                        continue
                    c = rng.choice(pool)
                    try:
                        if rng.random() < args.bml_rate / (args.bml_rate + args.emotion_rate):
                            n += 1
                            lx = rng.choice(lexemes)
                            kind = "head" if lx in ("nod", "shake") else "gesture"
                            await client.post_bml(
                                c,
                                {
                                    "id": f"m{i}b{n}",
                                    "behaviors": [{"type": kind, "id": "g", "lexeme": lx}],
                                },
                                via="socket",
                            )
                            tally.counts["bml_acked"] += 1
                        else:
                            await client.set_emotion(
                                c, rng.uniform(-0.7, 0.7), rng.uniform(-0.7, 0.7), via="socket"
                            )
                            tally.counts["emotion_acked"] += 1
                    except ServerError as e:
                        if e.code == "unknown_character":
                            tally.counts["races"] += 1
                        else:
                            tally.error(f"control_{e.code}", str(e))
            except (Disconnected, TimeoutError, OSError) as e:
                if not stop.is_set():
                    tally.error("control_disconnected", repr(e))
            finally:
                await client.close()

    async def subscriber(i: int) -> None:
        await asyncio.sleep(i * 0.7)
        while not stop.is_set():
            try:
                client = await connect(url, args.key)
                await client.subscribe("all", encoding="q16")
                tally.counts["subscriptions"] += 1
                t_end = time.monotonic() + rng.uniform(5.0, 20.0)
                k = 0
                async for frame in client.frames(timeout=10.0):
                    k += 1
                    if tally.measuring and k % 5 == 0:
                        tally.frame_ms.append(frame.latency * 1e3)
                    tally.counts["frames"] += 1
                    if time.monotonic() > t_end or stop.is_set():
                        break
                await client.close()
            except (OSError, Disconnected, TimeoutError, ServerError) as e:
                if not stop.is_set():
                    tally.error("subscriber", repr(e))
                await asyncio.sleep(1.0)
            await asyncio.sleep(0.3)

    async def sampler(t_measure: float) -> None:
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                h = (await http.get("/v1/health")).json()
                ms = (time.perf_counter() - t0) * 1e3
                m = (await http.get("/metrics")).text
            except httpx.HTTPError as e:
                tally.error("sampler", repr(e))
                await asyncio.sleep(args.sample_seconds)
                continue
            if tally.measuring:
                tally.health_ms.append(ms)
            if h.get("status") != "ok":
                tally.error(f"health_{h.get('status')}", json.dumps(h.get("reasons", "")))
            tally.samples.append(
                {
                    "t": round(time.monotonic() - t_measure, 2),
                    "measuring": tally.measuring,
                    "rss_mib": rss_mib(pid) if pid else None,
                    "health_ms": round(ms, 2),
                    "characters": h.get("characters"),
                    "subscribers": h.get("subscribers"),
                    "tick": h.get("tick"),
                    "ticks": _metric(m, "posecast_ticks_total"),
                    "ticks_skipped": _metric(m, "posecast_ticks_skipped_total"),
                    "ticks_failed": _metric(m, "posecast_ticks_failed_total"),
                    "isolated": _metric(m, "posecast_characters_isolated_total"),
                }
            )
            await asyncio.sleep(args.sample_seconds)

    t_start = time.monotonic()
    t_measure = t_start + args.warmup
    tasks = [asyncio.create_task(churner()), asyncio.create_task(sampler(t_measure))]
    tasks += [asyncio.create_task(manager(i)) for i in range(args.dialogue_managers)]
    tasks += [asyncio.create_task(subscriber(i)) for i in range(args.subscribers)]
    await asyncio.sleep(max(0.0, t_measure - time.monotonic()))
    tally.measuring = True
    before = dict(tally.counts)
    errors_before = sum(tally.errors.values())
    await asyncio.sleep(args.minutes * 60.0)
    tally.measuring = False
    stop.set()
    await asyncio.sleep(0.5)
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    await http.aclose()
    measured = [s for s in tally.samples if s["measuring"]]
    rss = [(s["t"], s["rss_mib"]) for s in measured if s["rss_mib"] is not None]
    out: dict[str, Any] = {
        "minutes": args.minutes,
        "warmup_seconds": args.warmup,
        "config": {
            k: getattr(args, k)
            for k in (
                "characters",
                "churn",
                "subscribers",
                "dialogue_managers",
                "bml_rate",
                "emotion_rate",
                "sample_seconds",
            )
        },
        "counts": {k: v - before.get(k, 0) for k, v in sorted(tally.counts.items())},
        "errors": dict(tally.errors),
        "error_examples": tally.error_examples,
        "errors_during_warmup": errors_before,
        "rest_ms": _pct(tally.rest_ms),
        "frame_latency_ms": _pct(tally.frame_ms),
        "health_ms": _pct(tally.health_ms),
        "samples": tally.samples,
    }
    if len(rss) >= 2:
        t, r = np.asarray(rss).T
        slope = float(np.polyfit(t, r, 1)[0]) * 3600 if np.ptp(t) > 0 else 0.0
        out["rss_mib"] = {
            "start": round(float(r[0]), 1),
            "end": round(float(r[-1]), 1),
            "max": round(float(r.max()), 1),
            "growth": round(float(r[-1] - r[0]), 1),
            "slope_mib_per_hour": round(slope, 2),
        }
    if measured:
        first, last = measured[0], measured[-1]
        out["server"] = {
            k: last[k] - first[k] for k in ("ticks", "ticks_skipped", "ticks_failed", "isolated")
        }
        span = last["t"] - first["t"]
        out["server"]["tick_rate"] = round(out["server"]["ticks"] / span, 2) if span else None
    return out


def run(args: argparse.Namespace) -> int:
    if not (
        args.minutes > 0
        and args.characters >= 1
        and args.churn > 0
        and args.bml_rate > 0
        and args.emotion_rate > 0
        and args.sample_seconds > 0
    ):
        print(
            "posecast bench soak: error: --minutes, --churn, rates and --sample-seconds "
            "must be > 0, --characters >= 1",
            file=sys.stderr,
        )
        return 2
    proc = None
    tmp = None
    url, pid = args.url, args.server_pid
    if url is None:
        tmp = tempfile.TemporaryDirectory(prefix="posecast-soak-")
        proc, url, _ = start_server(args.database, Path(tmp.name) / "state")
        pid = proc.pid
    try:
        result = asyncio.run(soak(args, url, pid))
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            try:
                result_rc = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                result_rc = -9
    if proc is not None:
        result["server_exit_code"] = result_rc
        assert tmp is not None
        tmp.cleanup()
    failed = bool(result["errors"]) or result.get("server_exit_code", 0) != 0
    if args.json:
        print(json.dumps(result))
    else:
        rss = result.get("rss_mib", {})
        print(
            f"soak {args.minutes:g} min: RSS {rss.get('start')} -> {rss.get('end')} MiB "
            f"({rss.get('slope_mib_per_hour')} MiB/h), REST p99 "
            f"{result['rest_ms']['p99']} ms, frame latency p99 "
            f"{result['frame_latency_ms']['p99']} ms, errors {result['errors'] or 'none'}"
        )
        print(json.dumps(result["counts"]))
    return 1 if failed else 0
