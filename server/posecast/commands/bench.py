"""``posecast bench``: the benchmark suite (engine step, arithmetic bound, encodings, BML
latency, memory, database load_database), machine-readable results and a summary table.

Sub-commands::

    posecast bench all [--quick] [--out DIR]            # everything; JSON + summary.md
    posecast bench engine --characters N [--seconds S] --json
    posecast bench bound | encode | bml | memory | dbload [--json]
    posecast bench send [--connections N] [--rate HZ] [--seconds S] [--json]

How things are measured (also in ``BENCHMARKS.md``):

* **Timing.** A measured run is split into batches of ticks; each batch's mean wall time
  per tick is taken and the best batch reported (best-of-N: on a shared machine the other
  batches include time slices given to other processes). Thread CPU time of the same best
  batch is reported beside it, and the load average before and after.
* **Engine step.** ``Simulation.step`` (decisions, emotion, the pose pipeline, layers)
  for N characters in steady state (after a warm-up long enough for rests to end and
  balance shifts and cross-fades to run). *idle*: idle motion only. *gesture*: 30% of
  the characters always have a BML gesture block running (the realizer resubmits one
  when a block ends). Submission happens between ticks and is timed apart
  (``submit_us_per_block``, and spread over the ticks: ``submit_us_per_character_tick``);
  the stroke alignment of the blocks submitted since the last tick runs at the start of
  the next tick (``Realizer._align_strokes``) and is in the figure. *full*: idle
  plus encoding one ``q16`` frame of every character (``posecast_protocol.encode_frame``).
* **Baseline.** The per-character loop: B single-character crowds (the numpy reference
  pipeline), each stepped and its one-character ``q16`` frame encoded in a Python loop,
  in the same run; B = min(N, ``--baseline-characters``).
* **Bound.** Floating-point operations and bytes per character-tick of the pipeline, by
  stage (``pipeline_counts``), against this machine's float32 matrix-product rate (numpy
  sgemm, 1024^3, one BLAS thread: the engine runs on one thread) and its memory bandwidth
  (copy of a 256 MiB array), both measured in the same run.
* **Loopback sends.** The floor under the stream fan-out's cost per frame: thread CPU
  time per ``send`` of a 20-character q16 frame (3,324 bytes) on each of 1,000 loopback
  TCP connections at 60 Hz, read by another process (``bench_send``). On loopback the
  kernel charges the receiving side's TCP work and wake-ups to the sender, so this is what
  any server written in any language pays per frame per subscriber here.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle import kernels
from posecast.engine.idle.crowd import Crowd
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.simulation import Simulation

#: Crowd sizes of ``bench all``.
SIZES = (1, 100, 1_000, 10_000, 50_000)
QUICK_SIZES = (1, 100, 1_000)
#: Share of characters with a gesture running in the *gesture* mode.
GESTURE_SHARE = 0.3
TICK_RATE = 30.0
#: Ticks before measuring: rests end after 2-6 s, so shifts and fades are under way.
WARM_TICKS = 150
#: Database ``bench all`` uses when none is given and it exists (``make db`` writes it).
DEFAULT_DB = Path("build/mocap.db")


# --------------------------------------------------------------------------- CLI
def register(sub: Any) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks: engine step, arithmetic bound, encodings, BML latency, memory",
        description="Run posecast's benchmarks (see BENCHMARKS.md for how each is measured).",
    )
    bs = p.add_subparsers(dest="suite", metavar="SUITE")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--database", default=None,
                       help=f"database file, or 'starter' (default: {DEFAULT_DB} if it "
                       "exists, else the built-in starter database)")  # fmt: skip
        q.add_argument("--json", action="store_true", help="print one JSON object")
        q.add_argument("--backend", default="auto", choices=kernels.BACKENDS,
                       help="engine backend (default auto: numba if installed)")  # fmt: skip
        q.add_argument("--no-numba-wide", dest="numba_wide", action="store_false",
                       help="compile the numba kernels for 256-bit vectors even on AVX-512 "
                       "CPUs (default: 512-bit there)")  # fmt: skip

    a = bs.add_parser("all", help="every suite at N = 1 .. 50,000; writes results")
    common(a)
    a.add_argument("--quick", action="store_true", help="N = 1, 100, 1000 and short runs")
    a.add_argument("--seconds", type=float, default=None, help="measured seconds per mode")
    a.add_argument("--out", default="benchmarks/results", help="folder for the results")
    a.add_argument("--sizes", default=None, help="comma-separated crowd sizes")
    a.add_argument("--baseline-characters", type=int, default=100)
    a.set_defaults(func=_run_all)

    e = bs.add_parser("engine", help="engine step per character-tick at one crowd size")
    common(e)
    e.add_argument("--characters", type=int, required=True, help="crowd size N")
    e.add_argument("--seconds", type=float, default=3.0, help="measured seconds per mode")
    e.add_argument("--baseline-characters", type=int, default=100,
                   help="characters of the per-character loop (at most N)")  # fmt: skip
    e.add_argument("--no-gesture", action="store_true", help="skip the gesture mode")
    e.set_defaults(func=_run_engine)

    for name, fn, text in (
        ("bound", _run_bound, "sgemm rate, memory bandwidth, flops and bytes per tick"),
        ("encode", _run_encode, "frame encoding per character for each encoding"),
        ("bml", _run_bml, "BML request to first affected frame and to stroke (engine)"),
        ("memory", _run_memory, "memory per character"),
        ("dbload", _run_dbload, "database load time"),
    ):
        q = bs.add_parser(name, help=text)
        common(q)
        q.set_defaults(func=fn)
    sd = bs.add_parser("send", help="CPU per loopback TCP send (the stream fan-out's floor)")
    sd.add_argument("--json", action="store_true", help="print one JSON object")
    sd.add_argument("--connections", type=int, default=1000, help="connections written to")
    sd.add_argument("--rate", type=float, default=60.0, help="sends per second on each")
    sd.add_argument("--seconds", type=float, default=5.0, help="measured seconds")
    sd.set_defaults(func=_run_send)
    from .soak import register as register_soak

    register_soak(bs)
    from .bench_cluster import register as register_cluster
    from .bench_cluster import register_bus, register_failover

    register_cluster(bs)
    register_bus(bs)
    register_failover(bs)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _emit(args: argparse.Namespace, result: dict[str, Any], lines: list[str]) -> int:
    if args.json:
        print(json.dumps(result, indent=None, default=_jsonable))
    else:
        print("\n".join(lines))
    return 0


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


# --------------------------------------------------------------------------- set-up
@dataclass
class Env:
    """The database and derived tables every suite shares."""

    db: MotionDB
    lib: IdleLibrary
    source: str
    path: Path | None
    backend: str
    wide_vectors: bool = True


def open_env(spec: str | None, backend: str = "auto", wide_vectors: bool = True) -> Env:
    """``spec``: a database file, ``"starter"``, or None (``DEFAULT_DB`` if it exists);
    ``backend`` and ``wide_vectors`` as ``kernels.backend`` takes them."""
    from posecast.engine.database.synthetic import build_starter_database
    from posecast.formats.database import load_database

    path: Path | None
    if spec is None:
        path = DEFAULT_DB if DEFAULT_DB.is_file() else None
    elif spec == "starter":
        path = None
    else:
        path = Path(spec)
        if not path.is_file():
            raise SystemExit(f"posecast bench: error: no database file {path}")
    db = build_starter_database() if path is None else load_database(path)
    with _one_blas_thread():
        lib = build_library(db)
    name = kernels.backend(backend, wide_vectors=wide_vectors).name
    return Env(db, lib, "starter" if path is None else str(path), path, name, wide_vectors)


class _one_blas_thread:
    """BLAS on one thread inside the block (threadpoolctl), if available."""

    def __enter__(self) -> None:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:
            self._lim: Any = None
        else:
            self._lim = threadpool_limits(1, user_api="blas")

    def __exit__(self, *exc: object) -> None:
        if self._lim is not None:
            self._lim.restore_original_limits()


def machine_info() -> dict[str, Any]:
    """What the figures ran on: CPU, cores, memory, numpy/BLAS, versions, load, date."""
    info: dict[str, Any] = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
    }
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        fields = dict(line.split(":", 1) for line in out.splitlines() if ":" in line)
        fields = {k.strip(): v.strip() for k, v in fields.items()}
        for key in ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket",
                    "L2 cache", "L3 cache", "Hypervisor vendor", "Flags"):  # fmt: skip
            if key in fields:
                v = fields[key]
                if key == "Flags":
                    v = " ".join(f for f in v.split() if f.startswith(("avx", "fma")))
                info[key.lower().replace(" ", "_").replace("(s)", "s")] = v
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        with open("/proc/meminfo") as f:
            kb = int(f.readline().split()[1])
        info["memory_gib"] = round(kb / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    try:
        cfg = np.show_config(mode="dicts")
        blas = cfg.get("Build Dependencies", {}).get("blas", {})
        info["blas"] = f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
    except Exception:  # numpy's config API varies across versions
        info["blas"] = "unknown"
    try:
        from threadpoolctl import threadpool_info

        info["blas_threads"] = [
            {k: d.get(k) for k in ("internal_api", "num_threads", "architecture")}
            for d in threadpool_info()
        ]
    except ImportError:
        pass
    try:
        import numba

        from posecast.engine.idle.kernels import target

        info["numba"] = numba.__version__
        # 512-bit vectors on AVX-512 CPUs (kernels.target, --no-numba-wide)
        info["numba_wide_vectors"] = target.wide_vectors()
    except ImportError:
        info["numba"] = None
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10)  # fmt: skip
        if rev.returncode == 0:
            info["git_commit"] = rev.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return info


# --------------------------------------------------------------------------- timing
def time_batches(
    step: Callable[[], None],
    seconds: float,
    per_tick_guess: float,
    batches: int = 6,
    before: Callable[[], None] | None = None,
) -> dict[str, float]:
    """Run ``step`` in ``batches`` batches totalling about ``seconds``; the best batch's
    mean wall and thread-CPU seconds per call (and the median batch's wall). ``before``
    runs before each call, outside the timing."""
    per_batch = max(1, int(seconds / batches / max(per_tick_guess, 1e-6)))
    walls, cpus = [], []
    for _ in range(batches):
        w = c = 0.0
        for _ in range(per_batch):
            if before is not None:
                before()
            w0, c0 = time.perf_counter(), time.thread_time()
            step()
            w += time.perf_counter() - w0
            c += time.thread_time() - c0
        walls.append(w / per_batch)
        cpus.append(c / per_batch)
    best = int(np.argmin(walls))
    return {
        "best_wall_s": walls[best],
        "best_cpu_s": cpus[best],
        "median_wall_s": float(np.median(walls)),
        "calls": per_batch * batches,
    }


# --------------------------------------------------------------------------- the engine
def _populate(sim: Simulation, n: int, seed: int = 0) -> list[str]:
    from posecast.engine.idle.profile import PRESETS

    rng = np.random.default_rng(seed)
    presets = list(PRESETS.values())
    side = int(np.ceil(np.sqrt(max(n, 1))))
    ids = []
    for i in range(n):
        e = rng.uniform(-0.7, 0.7, size=2)
        cid = f"c{i}"
        sim.add_character(cid, presets[i % len(presets)], emotion=(e[0], e[1]),
                          position=(1.5 * (i % side), 0.0, 1.5 * (i // side)),
                          heading=float(rng.uniform(-np.pi, np.pi)))  # fmt: skip
        ids.append(cid)
    return ids


class GestureDriver:
    """Keeps a BML gesture running on each of ``ids`` through the realizer."""

    def __init__(self, realizer: Any, ids: list[str], lexeme: str) -> None:
        self.realizer = realizer
        self.ids = ids
        self.lexeme = lexeme
        self.count = 0
        self.submit_seconds = 0.0
        self.due = list(ids)

    def submit_due(self) -> None:
        from ..formats.bml import parse_bml_json

        t0 = time.perf_counter()
        for cid in self.due:
            self.count += 1
            block = parse_bml_json({"id": f"bench{self.count}", "behaviors": [
                {"type": "gesture", "id": "g", "lexeme": self.lexeme}]})  # fmt: skip
            self.realizer.submit(block, None, character_id=cid)
        self.submit_seconds += time.perf_counter() - t0
        self.due = []

    def feedback(self, events: list[Any]) -> None:
        from posecast.engine.core.feedback import BlockEvent

        for ev in events:
            if isinstance(ev, BlockEvent) and ev.kind == "end" and ev.character_id:
                self.due.append(ev.character_id)


def pick_lexeme(realizer: Any) -> str:
    names = {str(e.get("lexeme", "")).lower(): str(e.get("lexeme")) for e in
             realizer.lexicon_entries()}  # fmt: skip
    for want in ("beat", "wave", "point"):
        if want in names:
            return names[want]
    return next(iter(names.values()))


def bench_engine(
    env: Env,
    n: int,
    seconds: float = 3.0,
    gesture: bool = True,
    baseline_characters: int = 100,
    warm_ticks: int = WARM_TICKS,
    numpy_baseline_characters: int = 0,
) -> dict[str, Any]:
    """Engine step per character-tick at crowd size ``n`` (idle, gesture, full) and the
    per-character loop baseline, same run. Times in microseconds per character-tick."""
    from posecast.engine.gesture.realizer import Realizer
    from posecast_protocol import encode_frame

    load0 = os.getloadavg()[0]
    sim = Simulation(env.db, tick_rate=TICK_RATE, seed=1, library=env.lib, backend=env.backend,
                     wide_vectors=env.wide_vectors, capacity=max(16, n))  # fmt: skip
    ids = _populate(sim, n)
    t0 = time.perf_counter()
    for _ in range(warm_ticks):
        sim.step()
    guess = (time.perf_counter() - t0) / warm_ticks
    crowd = sim.crowd
    slots = crowd.slots()
    fading = float(np.mean(sim.tick - crowd.blend_start[slots] < crowd.blend_ticks[slots]))

    def idle() -> None:
        sim.step()

    res: dict[str, Any] = {"characters": n, "backend": crowd.backend, "fading_share": fading}
    with _one_blas_thread():
        t_idle = time_batches(idle, seconds, guess)
    last: list[Any] = [None]

    def full() -> None:
        r = sim.step()
        p = r.poses
        last[0] = encode_frame(r.tick, time.time(), 0, p.slots, p.root_pos, p.rotations,
                               rotations_q16=p.q16)  # fmt: skip

    with _one_blas_thread():
        t_full = time_batches(full, seconds, guess)
    res["frame_bytes"] = len(last[0])
    res["idle"] = _per_char(t_idle, n)
    res["full"] = _per_char(t_full, n)
    if sim.face is not None:
        res["face"] = bench_face(sim, n, seconds, guess)

    if gesture and n >= 1:
        realizer = Realizer(sim)
        sim.layers.append(realizer)
        k = max(1, round(GESTURE_SHARE * n)) if n > 1 else 1
        pick = np.random.default_rng(7).choice(n, size=k, replace=False)
        driver = GestureDriver(realizer, [ids[i] for i in sorted(pick)], pick_lexeme(realizer))

        def gest() -> None:
            r = sim.step()
            driver.feedback(r.events)

        for _ in range(20):  # fade the first gestures in
            driver.submit_due()
            gest()
        sub0, cnt0 = driver.submit_seconds, driver.count
        with _one_blas_thread():
            # submissions (the service does them on request, between ticks) are timed apart
            t_g = time_batches(gest, seconds, guess * 1.5, before=driver.submit_due)
        res["gesture"] = _per_char(t_g, n)
        res["gesture"]["gesturing"] = k
        res["gesture"]["blocks_submitted"] = driver.count - cnt0
        res["gesture"]["submit_us_per_block"] = (
            (driver.submit_seconds - sub0) / max(driver.count - cnt0, 1) * 1e6
        )
        res["gesture"]["submit_us_per_character_tick"] = (
            (driver.submit_seconds - sub0) / (t_g["calls"] * n) * 1e6
        )
        active = sum(1 for c in driver.ids if c not in driver.due)
        res["gesture"]["active_share"] = active / n

    b = max(1, min(n, baseline_characters))
    res["baseline"] = bench_baseline(env, b, seconds, warm_ticks)
    if numpy_baseline_characters and env.backend != "numpy":
        bn = max(1, min(n, numpy_baseline_characters))
        res["baseline_numpy"] = bench_baseline(env, bn, seconds, min(warm_ticks, 60), "numpy")
    res["load_average"] = [load0, os.getloadavg()[0]]
    res["us_per_character_tick"] = res["full"]["us"]
    res["baseline_us_per_character_tick"] = res["baseline"]["full"]["us"]
    res["speedup_vs_baseline"] = res["baseline"]["full"]["us"] / max(res["full"]["us"], 1e-9)
    return res


def bench_face(sim: Simulation, n: int, seconds: float, guess: float) -> dict[str, Any]:
    """The face stage alone (``Face.step``: expressions, layers, noise, eyes, blinks) per
    character-tick, and the face channel's bytes per character-frame (with the body, and
    alone) on the crowd's faces as they are."""
    from posecast_protocol import encode_frame

    face = sim.face
    assert face is not None
    crowd = sim.crowd
    slots = crowd.slots()
    tick = [sim.tick]

    def step() -> None:
        tick[0] += 1
        face.step(tick[0], slots, crowd.emotion)

    with _one_blas_thread():
        t = time_batches(step, seconds, max(guess / 20, 1e-5))
    out = _per_char(t, n)
    # the trivial baseline: one-character faces stepped one after the other
    from posecast.engine.face.model import Face

    b = min(n, 100)
    singles = []
    for i in range(b):
        f1 = Face(sim.tick_rate, capacity=1, backend=face.kernels.name)
        f1.add(0, 1000 + i)
        singles.append(f1)
    one = np.zeros(1, np.int64)
    emo = crowd.emotion[slots[:b]]

    def loop() -> None:
        tick[0] += 1
        for i, f1 in enumerate(singles):
            f1.step(tick[0], one, emo[i : i + 1])

    loop()
    with _one_blas_thread():
        tb = time_batches(loop, seconds / 2, 1e-3)
    out["baseline"] = _per_char(tb, b)
    out["speedup_vs_baseline"] = out["baseline"]["us"] / max(out["us"], 1e-9)
    r = sim.step()
    p, f = r.poses, r.face
    assert f is not None
    body = encode_frame(r.tick, time.time(), 0, p.slots, p.root_pos, p.rotations,
                        rotations_q16=p.q16)  # fmt: skip
    both = encode_frame(r.tick, time.time(), 0, p.slots, p.root_pos, p.rotations,
                        rotations_q16=p.q16, face_weights=f.weights, eyes=f.eyes)  # fmt: skip
    alone = encode_frame(r.tick, time.time(), 0, p.slots, None, None, face_weights=f.weights,
                         eyes=f.eyes, body=False)  # fmt: skip
    out["shapes_sent"] = int((np.rint(np.clip(f.planes, 0, 1) * 255) > 0).any(axis=1).sum())

    def best(fn: Callable[[], Any], reps: int = 20) -> float:
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    alone_s = best(lambda: encode_frame(r.tick, 0.0, 0, p.slots, None, None, face_weights=f.weights,
                                        eyes=f.eyes, body=False))  # fmt: skip
    out["encode_us_per_character"] = alone_s / max(n, 1) * 1e6
    out["bytes_per_character_frame"] = (len(both) - len(body)) / max(n, 1)
    out["face_only_bytes_per_character_frame"] = len(alone) / max(n, 1)
    return out


def _per_char(t: dict[str, float], n: int) -> dict[str, Any]:
    return {
        "us": t["best_wall_s"] / n * 1e6,
        "cpu_us": t["best_cpu_s"] / n * 1e6,
        "median_us": t["median_wall_s"] / n * 1e6,
        "tick_ms": t["best_wall_s"] * 1e3,
        "ticks": t["calls"],
    }


def bench_baseline(
    env: Env, b: int, seconds: float, warm_ticks: int, backend: str | None = None
) -> dict[str, Any]:
    """The per-character loop: ``b`` one-character crowds (the engine's ``backend``,
    default the batched run's), stepped and each one's q16 frame encoded, one after the
    other."""
    from posecast.engine.idle.profile import PRESETS
    from posecast_protocol import encode_frame

    presets = list(PRESETS.values())
    rng = np.random.default_rng(0)
    crowds = []
    for i in range(b):
        c = Crowd(env.db, tick_rate=TICK_RATE, library=env.lib, backend=backend or env.backend,
                  wide_vectors=env.wide_vectors)  # fmt: skip
        e = rng.uniform(-0.7, 0.7, size=2)
        c.add(1000 + i, presets[i % len(presets)], emotion=(e[0], e[1]),
              position=(1.5 * i, 0.0, 0.0))  # fmt: skip
        crowds.append(c)
    tick = [0]

    def step() -> None:
        tick[0] += 1
        for c in crowds:
            c.step(tick[0])

    def full() -> None:
        tick[0] += 1
        ts = time.time()
        for c in crowds:
            p = c.step(tick[0])
            encode_frame(tick[0], ts, 0, p.slots, p.root_pos, p.rotations,
                         rotations_q16=p.q16)  # fmt: skip

    t0 = time.perf_counter()
    for _ in range(warm_ticks):
        step()
    guess = (time.perf_counter() - t0) / warm_ticks
    with _one_blas_thread():
        t_step = time_batches(step, seconds, guess)
        t_full = time_batches(full, seconds, guess)
    return {"characters": b, "backend": backend or env.backend, "step": _per_char(t_step, b),
            "full": _per_char(t_full, b)}  # fmt: skip


def _run_engine(args: argparse.Namespace) -> int:
    if args.characters < 1:
        print("posecast bench: error: --characters must be >= 1", file=sys.stderr)
        return 2
    if not args.seconds > 0:
        print("posecast bench: error: --seconds must be > 0", file=sys.stderr)
        return 2
    env = open_env(args.database, args.backend, args.numba_wide)
    res = bench_engine(env, args.characters, args.seconds, not args.no_gesture,
                       args.baseline_characters)  # fmt: skip
    bound = bench_bound(env, res)
    res["bound"] = bound
    res["bound_us_per_character_tick"] = bound["flop_bound_us"]
    res["memory_bound_us_per_character_tick"] = bound["byte_bound_us"]
    res["distance_to_bound"] = res["us_per_character_tick"] / bound["flop_bound_us"]
    res["database"] = env.source
    res["machine"] = machine_info()
    lines = _engine_lines(res)
    return _emit(args, res, lines)


def _engine_lines(r: dict[str, Any]) -> list[str]:
    out = [f"N = {r['characters']} ({r['backend']}), us per character-tick (best batch):"]
    for mode in ("idle", "gesture", "full"):
        if mode in r:
            m = r[mode]
            out.append(f"  {mode:8s} {m['us']:9.3f} us  (cpu {m['cpu_us']:.3f}, median "
                       f"{m['median_us']:.3f}; tick {m['tick_ms']:.2f} ms)")  # fmt: skip
    if "face" in r:
        f = r["face"]
        out.append(f"  face     {f['us']:9.3f} us  (the face stage alone; cpu {f['cpu_us']:.3f}; "
                   f"{f['bytes_per_character_frame']:.1f} bytes per character-frame beside the "
                   f"body, {f['face_only_bytes_per_character_frame']:.1f} alone, "
                   f"{f['shapes_sent']} shapes sent, encoded in "
                   f"{f['encode_us_per_character']:.3f} us; one-by-one baseline "
                   f"{f['baseline']['us']:.2f} us, {f['speedup_vs_baseline']:.0f}x)")  # fmt: skip
    if "gesture" in r:
        g = r["gesture"]
        out.append(f"  (gesture: {g['gesturing']} characters; submission between ticks "
                   f"{g['submit_us_per_block']:.0f} us per block, "
                   f"{g['submit_us_per_character_tick']:.3f} us per character-tick)")  # fmt: skip
    bl = r["baseline"]
    out.append(
        f"  baseline {bl['full']['us']:9.3f} us  (per-character loop of {bl['characters']}, "
        f"{bl['backend']}; step only {bl['step']['us']:.3f})"
    )
    if "baseline_numpy" in r:
        bn = r["baseline_numpy"]
        out.append(f"  baseline {bn['full']['us']:9.3f} us  (per-character loop of "
                   f"{bn['characters']}, numpy reference)")  # fmt: skip
    out.append(f"  speedup vs baseline {r['speedup_vs_baseline']:.1f}x")
    if "bound_us_per_character_tick" in r:
        out.append(f"  bound {r['bound_us_per_character_tick']:.4f} us (flops), memory "
                   f"{r['memory_bound_us_per_character_tick']:.4f} us; distance "
                   f"{r['distance_to_bound']:.1f}x")  # fmt: skip
    return out


# --------------------------------------------------------------------------- the bound
def sgemm_rate(size: int = 1024, repeats: int = 5, threads: int | None = 1) -> float:
    """float32 matrix-product rate, FLOP/s (best of ``repeats``; ``threads`` BLAS threads,
    None = BLAS's default)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    c = np.empty((size, size), np.float32)
    lim: Any = None
    if threads is not None:
        try:
            from threadpoolctl import threadpool_limits

            lim = threadpool_limits(threads, user_api="blas")
        except ImportError:
            lim = None
    try:
        np.matmul(a, b, out=c)
        best = min(_timed(lambda: np.matmul(a, b, out=c)) for _ in range(repeats))
    finally:
        if lim is not None:
            lim.restore_original_limits()
    return 2.0 * size**3 / best


def memory_bandwidth(mib: int = 256, repeats: int = 5) -> float:
    """Bytes per second moved by copying a ``mib`` MiB float32 array (read + write)."""
    src = np.ones(mib * 2**20 // 4, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = min(_timed(lambda: np.copyto(dst, src)) for _ in range(repeats))
    return 2.0 * src.nbytes / best


def _timed(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def pipeline_counts(
    styles: int, noise_pcs: int, fading: float = 0.1, gesturing: float = 0.0,
    near: float = 1.0,
) -> dict[str, Any]:  # fmt: skip
    """Floating-point operations and DRAM bytes per character-tick of the pose pipeline.

    Counted from the kernels (``kernels_numba``), stage by stage: an add, multiply, fused
    multiply-add (2), divide or square root counts as written; a sine or cosine from the
    polynomial as 30 (reduction + two degree-6 polynomials); atan2, acos, exp as 20.
    ``fading``, ``gesturing`` and ``near`` are the shares of characters cross-fading,
    with a gesture overlay, and with posture noise. Bytes: what a tick must read from and
    write to memory when nothing stays in cache between ticks (database frames, the
    character's state, the outputs), not the chunk's temporaries (they stay in L2).
    """
    j = NUM_JOINTS
    sample = 2 * 3 * j + 9 + 8 + 30 + 40 + 28 + 30 + 40  # lerp, root, yaw, root quat
    fade_joint = 2 * 40 + 7 + 20 + 3 * 30 + 12 + 40 + 30  # (no renormalisation)
    flops = {
        "coefficients": styles * 8 + 20 + near * noise_pcs * 2 * 25,
        "matmul": 2 * (styles + noise_pcs) * (3 + 3 * j),
        "sample": sample,
        "crossfade": fading * (sample + j * fade_joint + 9),
        "offsets_noise": 3 + 3 * j,
        "overlay": gesturing * j * 10,
        "exp_to_quat": j * (5 + 1 + 30 + 1 + 4),
        "leg_fk": 2 * 3 * (18 + 3 + 28),
        "foot_planting": 2 * 20 + 2 * 30,
        "two_joint_ik": 2 * 300,
        "scene_outputs": 38 + 24 + 28 + 60 + 6 * 40,
        # abs x4, 3 compares, 3 products, 3 roundings, 3 multiply-adds per quaternion
        "q16_words": j * 16,
    }
    frame = 4 * (3 * j + 3) + 2  # float32 exp maps and root, contacts
    nbytes = {
        "database_frames": 2 * frame * (1 + fading),
        "state": 8 * (9 + 2 + 1 + 3) + 2 * 8 * (6 + 2 + 6) + 2 + 8 + 8 * 20 + 8 * noise_pcs,
        "outputs": 4 * (j * 4 + j * 3 + 3 + 6) + 2 * 3 * j,  # + the q16 words
    }
    return {
        "flops": float(sum(flops.values())),
        "bytes": float(sum(nbytes.values())),
        "flops_by_stage": flops,
        "bytes_by_part": nbytes,
    }


def bench_bound(env: Env, engine: dict[str, Any] | None = None) -> dict[str, Any]:
    """This machine's sgemm rate and memory bandwidth, and the pipeline's bound."""
    fading = engine["fading_share"] if engine else 0.1
    counts = pipeline_counts(env.lib.style_points.shape[0], env.lib.noise_components.shape[0],
                             fading=fading)  # fmt: skip
    rate1 = sgemm_rate(threads=1)
    rate_all = sgemm_rate(threads=None)
    bw = memory_bandwidth()
    return {
        **counts,
        "sgemm_gflops_1_thread": rate1 / 1e9,
        "sgemm_gflops_all_threads": rate_all / 1e9,
        "memory_gbytes_per_s": bw / 1e9,
        "flop_bound_us": counts["flops"] / rate1 * 1e6,
        "byte_bound_us": counts["bytes"] / bw * 1e6,
        "roofline_bound_us": max(counts["flops"] / rate1, counts["bytes"] / bw) * 1e6,
    }


def _run_bound(args: argparse.Namespace) -> int:
    env = open_env(args.database, args.backend, args.numba_wide)
    r = bench_bound(env)
    lines = [
        f"sgemm 1024^3: {r['sgemm_gflops_1_thread']:.1f} GFLOP/s (1 thread), "
        f"{r['sgemm_gflops_all_threads']:.1f} (all)",
        f"copy bandwidth: {r['memory_gbytes_per_s']:.1f} GB/s",
        f"pipeline: {r['flops']:.0f} flops, {r['bytes']:.0f} bytes per character-tick",
        f"bound: {r['flop_bound_us']:.4f} us (flops), {r['byte_bound_us']:.4f} us (bytes)",
    ]
    return _emit(args, r, lines)


# --------------------------------------------------------------------------- encodings
def bench_encode(env: Env, n: int = 1000, repeats: int = 30) -> dict[str, Any]:
    """Encoding cost per character and bytes per character-frame, each encoding."""
    from posecast_protocol import encode_frame

    from ..service.state import fit_stream_basis

    sim = Simulation(env.db, tick_rate=TICK_RATE, seed=3, library=env.lib, backend=env.backend,
                     wide_vectors=env.wide_vectors)  # fmt: skip
    _populate(sim, n)
    for _ in range(40):
        r = sim.step()
    p = r.poses
    basis = fit_stream_basis(env.db, 20)
    out: dict[str, Any] = {"characters": n, "pca_components": basis.num_components}
    for enc in ("q16", "f32", "pca"):
        kw: dict[str, Any] = {"pca": basis} if enc == "pca" else {}

        def one(rows: Any = slice(None), enc: str = enc, kw: dict[str, Any] = kw) -> bytes:
            return encode_frame(r.tick, 0.0, 0, p.slots[rows], p.root_pos[rows],
                                p.rotations[rows], enc, **kw)  # fmt: skip

        data = one()
        single = one(slice(0, 1))
        best = min(_timed(one) for _ in range(repeats))
        out[enc] = {
            "us_per_character": best / n * 1e6,
            "bytes_per_character_frame": len(data) / n,
            "frame_bytes": len(data),
            "one_character_frame_bytes": len(single),
        }
    if p.q16 is not None:  # the server's path: the kernel packed the q16 words
        words = p.q16

        def packed() -> bytes:
            return encode_frame(r.tick, 0.0, 0, p.slots, p.root_pos, p.rotations,
                                rotations_q16=words)  # fmt: skip

        data = packed()
        out["q16_kernel_words"] = {
            "us_per_character": min(_timed(packed) for _ in range(repeats)) / n * 1e6,
            "bytes_per_character_frame": len(data) / n,
            "frame_bytes": len(data),
        }
    return out


def _run_encode(args: argparse.Namespace) -> int:
    env = open_env(args.database, args.backend, args.numba_wide)
    r = bench_encode(env)
    lines = [f"{e}: {r[e]['us_per_character']:.3f} us/character, "
             f"{r[e]['bytes_per_character_frame']:.1f} bytes/character-frame "
             f"({r[e]['one_character_frame_bytes']} bytes for one character)"
             for e in ("q16", "f32", "pca")]  # fmt: skip
    if "q16_kernel_words" in r:
        lines.append(f"q16 with the kernel's words: "
                     f"{r['q16_kernel_words']['us_per_character']:.3f} us/character")  # fmt: skip
    return _emit(args, r, lines)


# --------------------------------------------------------------------------- BML latency
def bench_bml(env: Env, n: int = 100, trials: int = 5) -> dict[str, Any]:
    """Ticks from a BML request (submitted between ticks, as the service does) to the first
    frame whose pose differs from a twin simulation without it, and to the stroke."""
    from posecast.engine.core.feedback import BlockEvent, SyncEvent
    from posecast.engine.gesture.realizer import Realizer

    from ..formats.bml import parse_bml_json

    first, stroke, stroke_sched, started = [], [], [], []
    for trial in range(trials):
        sims = []
        for _ in range(2):
            s = Simulation(env.db, tick_rate=TICK_RATE, seed=11, library=env.lib,
                           backend=env.backend, wide_vectors=env.wide_vectors)  # fmt: skip
            _populate(s, n, seed=5)
            rz = Realizer(s)
            s.layers.append(rz)
            sims.append((s, rz))
        for _ in range(30 + 7 * trial):
            for s, _ in sims:
                s.step()
        (a, ra), (b, _) = sims
        cid = f"c{(17 * trial) % n}"
        slot = a.get(cid).slot
        submit_tick = a.tick
        block = parse_bml_json({"id": "lat", "behaviors": [
            {"type": "gesture", "id": "g", "lexeme": pick_lexeme(ra)}]})  # fmt: skip
        res = ra.submit(block, None, character_id=cid)
        pred = [p for p in res.predictions if p.character_id == cid]
        if pred and "stroke" in pred[0].behaviors.get("g", {}):
            stroke_sched.append(pred[0].behaviors["g"]["stroke"] * TICK_RATE)
        f_tick = s_tick = b_tick = None
        for _ in range(int(10 * TICK_RATE)):
            x, y = a.step(), b.step()
            row = int(np.searchsorted(x.poses.slots, slot))
            if (
                f_tick is None
                and np.abs(x.poses.rotations[row] - y.poses.rotations[row]).max() > 1e-6
            ):
                f_tick = x.tick
            for ev in x.events:
                if isinstance(ev, SyncEvent) and ev.sync == "stroke" and ev.character_id == cid:
                    s_tick = x.tick
                if isinstance(ev, BlockEvent) and ev.kind == "start" and b_tick is None:
                    b_tick = x.tick
            if f_tick is not None and s_tick is not None:
                break
        if b_tick is not None:
            started.append(b_tick - submit_tick)
        if f_tick is not None:
            first.append(f_tick - submit_tick)
        if s_tick is not None:
            stroke.append(s_tick - submit_tick)
    ms = 1000.0 / TICK_RATE
    return {
        "characters": n,
        "tick_rate": TICK_RATE,
        "trials": trials,
        "block_start_ticks": started,
        "first_affected_frame_ticks": first,
        "stroke_ticks": stroke,
        "scheduled_stroke_ticks": stroke_sched,
        "first_affected_frame_ms_max": max(first) * ms if first else None,
        "stroke_ms_mean": float(np.mean(stroke)) * ms if stroke else None,
    }


def _run_bml(args: argparse.Namespace) -> int:
    env = open_env(args.database, args.backend, args.numba_wide)
    r = bench_bml(env)
    lines = [f"block start: {r['block_start_ticks']} ticks after submit",
             f"first affected frame: {r['first_affected_frame_ticks']} ticks after submit",
             f"stroke feedback: {r['stroke_ticks']} ticks after submit "
             f"(scheduled {[round(v, 1) for v in r['scheduled_stroke_ticks']]})"]  # fmt: skip
    return _emit(args, r, lines)


# --------------------------------------------------------------------------- memory, load
def bench_memory(env: Env, n: int = 10_000, ticks: int = 5) -> dict[str, Any]:
    """Bytes per character: Python-traced allocations (tracemalloc) and the RSS growth of
    adding ``n`` characters and stepping them."""
    try:
        import psutil

        proc: Any = psutil.Process()
    except ImportError:
        proc = None
    rss0 = proc.memory_info().rss if proc else 0
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    sim = Simulation(env.db, tick_rate=TICK_RATE, seed=2, library=env.lib, backend=env.backend,
                     wide_vectors=env.wide_vectors, capacity=n)  # fmt: skip
    _populate(sim, n)
    for _ in range(ticks):
        r = sim.step()
    traced = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    rss = (proc.memory_info().rss - rss0) if proc else None
    del r
    return {
        "characters": n,
        "traced_bytes_per_character": traced / n,
        "rss_bytes_per_character": None if rss is None else rss / n,
        "database_bytes": int(
            sum(
                np.asarray(getattr(env.db, a)).nbytes
                for a in ("expmap", "rotations", "root_pos", "contacts")
            )
        ),
    }


def bench_dbload(env: Env, repeats: int = 3) -> dict[str, Any]:
    """Seconds to open the database file (memory-mapped) and to derive the idle tables."""
    from posecast.engine.database.synthetic import build_starter_database
    from posecast.formats.database import load_database

    out: dict[str, Any] = {"database": env.source}
    if env.path is not None:
        out["file_bytes"] = env.path.stat().st_size
        out["load_s"] = min(_timed(lambda: load_database(env.path)) for _ in range(repeats))  # type: ignore[arg-type]
        db = load_database(env.path)
        # touch every frame once: the cost of bringing the mapped file into memory
        out["first_read_s"] = _timed(lambda: float(np.asarray(db.expmap).sum()))
    else:
        out["build_s"] = _timed(build_starter_database)
        db = env.db
    with _one_blas_thread():
        out["library_s"] = _timed(lambda: build_library(db))
    out["frames"] = int(db.expmap.shape[0])
    out["clips"] = len(db.clip_start)
    return out


def _run_memory(args: argparse.Namespace) -> int:
    env = open_env(args.database, args.backend, args.numba_wide)
    r = bench_memory(env)
    rss = r["rss_bytes_per_character"]
    lines = [f"{r['traced_bytes_per_character']:.0f} bytes per character traced"
             + ("" if rss is None else f", {rss:.0f} RSS")]  # fmt: skip
    return _emit(args, r, lines)


def _run_dbload(args: argparse.Namespace) -> int:
    env = open_env(args.database, args.backend, args.numba_wide)
    r = bench_dbload(env)
    lines = [f"{k}: {v}" for k, v in r.items()]
    return _emit(args, r, lines)


# --------------------------------------------------------------------------- loopback sends
def _raise_fd_limit(need: int) -> int | None:
    """Raise this process's soft limit of open files to ``need`` where the hard one allows;
    returns the limit now (None: unlimited or unknown)."""
    try:
        import resource
    except ImportError:  # not on this platform
        return None
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < need:
        top = need if hard == resource.RLIM_INFINITY else min(need, hard)
        resource.setrlimit(resource.RLIMIT_NOFILE, (top, hard))
        soft = top
    return None if soft == resource.RLIM_INFINITY else int(soft)


def _drain(port: int, connections: int, seconds: float, report: Any) -> None:
    """The reading end of ``bench_send`` (another process): ``connections`` connections
    to ``port``, read until the sender closes them or ``seconds`` pass; sends the number
    of bytes read through the pipe end ``report``."""
    import selectors

    _raise_fd_limit(connections + 64)
    sel = selectors.DefaultSelector()
    for _ in range(connections):
        c = socket.create_connection(("127.0.0.1", port))
        c.setblocking(False)
        sel.register(c, selectors.EVENT_READ)
    got, left, end = 0, connections, time.monotonic() + seconds
    while left and time.monotonic() < end:
        for key, _ in sel.select(0.1):
            sock: socket.socket = key.fileobj  # type: ignore[assignment]
            try:
                data = sock.recv(1 << 20)
            except BlockingIOError:
                continue
            got += len(data)
            if not data:
                sel.unregister(sock)
                sock.close()
                left -= 1
    report.send(got)


def bench_send(connections: int = 1000, rate: float = 60.0, seconds: float = 5.0,
               size: int = 3324) -> dict[str, Any]:  # fmt: skip
    """CPU per loopback TCP send: the floor under the stream fan-out's cost per frame.

    ``connections`` loopback TCP connections (``TCP_NODELAY``, non-blocking) read by
    another process; every ``1 / rate`` s one ``send`` of ``size`` bytes (a 20-character
    q16 frame) on each, in a plain loop, for ``seconds``. Returns the sender's thread CPU
    time per send (``cpu_us_per_send``: on loopback the kernel's receive path and the
    reader's wake-up are charged to the sender), the rate achieved, the sends that would
    have blocked (the reader behind) and the bytes sent and read. Raises RuntimeError when
    the reader cannot connect (its exit code in the message) or does not report.
    """
    import multiprocessing

    if connections < 1 or rate <= 0 or seconds <= 0 or size < 1:
        raise ValueError("connections, rate, seconds and size must be positive")
    limit = _raise_fd_limit(connections + 64)
    if limit is not None and limit < connections + 64:
        raise RuntimeError(f"bench send: {connections} connections need {connections + 64} "
                           f"open files; this process may have {limit} (ulimit -n)")  # fmt: skip
    ctx = multiprocessing.get_context("spawn")
    srv = socket.socket()
    conns: list[socket.socket] = []
    recv_end, send_end = ctx.Pipe(duplex=False)
    reader = None
    try:
        srv.bind(("127.0.0.1", 0))
        srv.listen(connections)
        srv.settimeout(0.5)
        port = srv.getsockname()[1]
        reader = ctx.Process(target=_drain, args=(port, connections, seconds + 60.0, send_end),
                             daemon=True)  # fmt: skip
        reader.start()
        deadline = time.monotonic() + 60.0
        while len(conns) < connections:
            try:
                c = srv.accept()[0]
            except TimeoutError:
                if not reader.is_alive() or time.monotonic() > deadline:
                    raise RuntimeError(f"bench send: the reader made {len(conns)} of "
                                       f"{connections} connections (exit code "
                                       f"{reader.exitcode})") from None  # fmt: skip
                continue
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c.setblocking(False)
            conns.append(c)
        data = bytes(size)
        sends = blocked = ticks = sent = 0
        c0, w0 = time.thread_time(), time.perf_counter()
        due = w0
        while time.perf_counter() - w0 < seconds:
            for c in conns:
                try:
                    sent += c.send(data)
                    sends += 1
                except BlockingIOError:
                    blocked += 1
            ticks += 1
            due += 1.0 / rate
            wait = due - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
        cpu, wall = time.thread_time() - c0, time.perf_counter() - w0
        for c in conns:
            c.close()
        conns = []
        if not recv_end.poll(30.0):
            raise RuntimeError("bench send: the reader did not report what it read")
        received = int(recv_end.recv())
    finally:
        for c in conns:
            c.close()
        srv.close()
        if reader is not None:
            reader.join(10.0)
            if reader.is_alive():
                reader.kill()
                reader.join()
        recv_end.close()
        send_end.close()
    return {
        "connections": connections,
        "rate_hz": rate,
        "achieved_hz": ticks / wall,
        "bytes": size,
        "ticks": ticks,
        "sends": sends,
        "would_block": blocked,
        "bytes_sent": sent,
        "bytes_received": received,
        "cpu_us_per_send": cpu / max(sends, 1) * 1e6,
        "cpu_share": cpu / wall,
    }


def _send_line(r: dict[str, Any]) -> str:
    return (f"loopback send: {r['cpu_us_per_send']:.1f} us CPU per {r['bytes']}-byte send to "
            f"{r['connections']} connections at {r['achieved_hz']:.1f} Hz (asked "
            f"{r['rate_hz']:g}; {r['cpu_share']:.0%} of a core; {r['would_block']} would "
            "have blocked)")  # fmt: skip


def _run_send(args: argparse.Namespace) -> int:
    if args.connections < 1 or args.rate <= 0 or args.seconds <= 0:
        print("posecast bench send: --connections, --rate and --seconds must be positive",
              file=sys.stderr)  # fmt: skip
        return 2
    try:
        r = bench_send(args.connections, args.rate, args.seconds)
    except (OSError, RuntimeError) as e:
        msg = str(e) if str(e).startswith("bench send:") else f"bench send: {e}"
        print(f"posecast {msg}", file=sys.stderr)
        return 1
    return _emit(args, r, [_send_line(r)])


# --------------------------------------------------------------------------- all
def _run_all(args: argparse.Namespace) -> int:
    sizes = (
        tuple(int(s) for s in args.sizes.split(",")) if args.sizes
        else QUICK_SIZES if args.quick else SIZES
    )  # fmt: skip
    seconds = args.seconds if args.seconds is not None else (0.5 if args.quick else 3.0)
    env = open_env(args.database, args.backend, args.numba_wide)
    results: dict[str, Any] = {"machine": machine_info(), "database": env.source,
                               "backend": env.backend, "engine": []}  # fmt: skip
    for n in sizes:
        print(f"posecast bench: engine N={n} ...", file=sys.stderr, flush=True)
        warm = WARM_TICKS if not args.quick else 60
        results["engine"].append(bench_engine(env, n, seconds, True, args.baseline_characters,
                                              warm, 20 if n >= 100 else 0))  # fmt: skip
    print("posecast bench: bound, encode, bml, memory, dbload, send ...", file=sys.stderr,
          flush=True)  # fmt: skip
    ref = next((e for e in results["engine"] if e["characters"] == 10_000),
               results["engine"][-1])  # fmt: skip
    results["bound"] = bench_bound(env, ref)
    for e in results["engine"]:
        e["bound_us_per_character_tick"] = results["bound"]["flop_bound_us"]
        e["distance_to_bound"] = e["us_per_character_tick"] / results["bound"]["flop_bound_us"]
    results["encode"] = bench_encode(env, 1000 if not args.quick else 200)
    results["bml"] = bench_bml(env, 100 if not args.quick else 20, 5 if not args.quick else 2)
    results["memory"] = bench_memory(env, 10_000 if not args.quick else 1000)
    results["dbload"] = bench_dbload(env)
    try:
        results["send"] = bench_send(1000 if not args.quick else 100, 60.0,
                                     5.0 if not args.quick else 1.0)  # fmt: skip
    except (OSError, RuntimeError) as e:  # recorded: the other suites' results are kept
        results["send"] = {"error": str(e)}
    results["machine"]["load_average_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    text = json.dumps(results, indent=1, default=_jsonable)
    (out / f"bench-{stamp}.json").write_text(text)
    (out / "latest.json").write_text(text)
    table = summary_table(results)
    (out / "summary.md").write_text(table + "\n")
    if args.json:
        print(text)
    else:
        print(table)
        print(f"\nresults: {out / f'bench-{stamp}.json'}")
    return 0


def summary_table(r: dict[str, Any]) -> str:
    """A markdown summary of a ``bench all`` result."""
    m = r["machine"]
    lines = [
        f"Machine: {m.get('model_name', '?')}, {m.get('cpus', m.get('cpu_count'))} CPUs, "
        f"{m.get('memory_gib', '?')} GiB; numpy {m['numpy']} ({m.get('blas', '?')}), numba "
        f"{m.get('numba')}; load {m['load_average'][0]:.1f} -> "
        f"{m.get('load_average_end', [float('nan')])[0]:.1f}; {m['date']}; database "
        f"{r['database']}; backend {r['backend']}",
        "",
        "| N | idle us | gesture 30% us | full (q16) us | baseline us | speedup | "
        "numpy-loop us | bound us | distance | tick ms (full) |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for e in r["engine"]:
        g = e.get("gesture", {}).get("us", float("nan"))
        bn = e.get("baseline_numpy", {}).get("full", {}).get("us", float("nan"))
        lines.append(
            f"| {e['characters']:,} | {e['idle']['us']:.2f} | {g:.2f} | {e['full']['us']:.2f} "
            f"| {e['baseline']['full']['us']:.1f} | {e['speedup_vs_baseline']:.1f}x | {bn:.0f} | "
            f"{e['bound_us_per_character_tick']:.3f} | {e['distance_to_bound']:.0f}x | "
            f"{e['full']['tick_ms']:.2f} |"
        )
    b = r["bound"]
    lines += [
        "",
        f"Bound: {b['flops']:.0f} flops and {b['bytes']:.0f} bytes per character-tick; "
        f"sgemm {b['sgemm_gflops_1_thread']:.1f} GFLOP/s on 1 thread "
        f"({b['sgemm_gflops_all_threads']:.1f} all threads), copy "
        f"{b['memory_gbytes_per_s']:.1f} GB/s -> {b['flop_bound_us']:.4f} us (flops), "
        f"{b['byte_bound_us']:.4f} us (bytes).",
        "",
        "| encoding | us per character | bytes per character-frame | 1-character frame |",
        "|---|---:|---:|---:|",
    ]
    enc = r["encode"]
    for k in ("q16", "f32", "pca"):
        lines.append(f"| {k} | {enc[k]['us_per_character']:.3f} | "
                     f"{enc[k]['bytes_per_character_frame']:.1f} | "
                     f"{enc[k]['one_character_frame_bytes']} |")  # fmt: skip
    if "q16_kernel_words" in enc:
        w = enc["q16_kernel_words"]
        lines.append(f"| q16, words from the kernel (the server's path) | "
                     f"{w['us_per_character']:.3f} | "
                     f"{w['bytes_per_character_frame']:.1f} | |")  # fmt: skip
    bml, mem, dbl = r["bml"], r["memory"], r["dbload"]
    lines += [
        "",
        f"BML (engine, {bml['tick_rate']:.0f} Hz): block start {bml['block_start_ticks']} "
        f"ticks after the request, first affected frame "
        f"{bml['first_affected_frame_ticks']} ticks after the request; stroke feedback "
        f"{bml['stroke_ticks']} ticks (scheduled "
        f"{[round(v, 1) for v in bml['scheduled_stroke_ticks']]}).",
        f"Memory: {mem['traced_bytes_per_character']:.0f} bytes per character traced, "
        f"{(mem['rss_bytes_per_character'] or 0):.0f} RSS (N = {mem['characters']:,}); "
        f"database arrays {mem['database_bytes'] / 2**20:.1f} MiB shared.",
        "Database: "
        + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in dbl.items()),
    ]
    if "send" in r:
        snd = r["send"]
        lines.append(f"loopback send: {snd['error']}" if "error" in snd else _send_line(snd) + ".")
    return "\n".join(lines)
