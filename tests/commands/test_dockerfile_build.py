"""``docker/Dockerfile`` built without Docker (no engine runs here, and the base images'
registry is not reachable): its stages replayed instruction by instruction on this
machine, from a clean build context (the repository's tracked files), each stage in a
directory of its own that stands for its root file system. ``COPY`` (``--from`` too),
``WORKDIR``, ``ENV`` and ``RUN`` are carried out as written, with the stage's absolute
paths under that directory; the Python stage's ``python`` and ``pip`` are a fresh virtual
environment (the base image's Python is 3.11, as this one must be at least), the node
stage's ``npm`` and ``node`` this machine's. Then the image's ``ENTRYPOINT`` and ``CMD``
run with its environment (API keys given, as its comment says; another port, as
``docker run -e`` would): the server must answer, serve the viewer the web stage built,
and step its characters with the kernels compiled at build time.

What this cannot check is the base images themselves (``node:20-slim``,
``python:3.11-slim``): their system libraries are this machine's here."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from serve_process import READY

pytestmark = [pytest.mark.server, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "docker" / "Dockerfile"
KEY = "dockerfile-test-key-1"
#: The first component of an absolute path that is the image's own (mapped under the
#: stage's directory); other absolute paths are the system's.
IMAGE_DIRS = ("app", "src", "var", "opt", "srv", "data")


def instructions(text: str) -> list[tuple[str, str]]:
    """``(INSTRUCTION, rest)`` in order, continuation lines joined, comments dropped."""
    out = []
    for line in re.sub(r"\\\n", " ", text).splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


class Stage:
    def __init__(self, root: Path, name: str | None, base: str) -> None:
        self.root, self.name, self.base = root, name, base
        root.mkdir(parents=True)
        self.cwd = root
        self.env: dict[str, str] = {}
        self.entry: list[str] = []
        self.cmd: list[str] = []
        self.venv: Path | None = None
        if base.startswith("python:"):  # its python: a fresh virtual environment
            self.venv = root / "venv"
            subprocess.run([sys.executable, "-m", "venv", str(self.venv)], check=True)

    def path(self, p: str) -> Path:
        """An absolute path of the image: under this stage's directory."""
        return self.root / p.lstrip("/")

    def mapped(self, text: str) -> str:
        """``text`` with the image's own absolute paths under this stage's directory."""
        dirs = "|".join(IMAGE_DIRS)
        return re.sub(rf"(?<![\w./$-])/(?=(?:{dirs})(?:/|\b))", str(self.root) + "/", text)

    def environ(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH")}
        path = env.get("PATH", "/usr/bin:/bin")
        if self.venv is not None:
            path = f"{self.venv / 'bin'}:{path}"
            env["VIRTUAL_ENV"] = str(self.venv)
        env["PATH"] = path
        env.update(self.env)
        return env


def build(context: Path, work: Path) -> Stage:
    """Replay the Dockerfile on ``context``; the last stage."""
    stages: list[Stage] = []
    named: dict[str, Stage] = {}
    st: Stage | None = None
    for word, rest in instructions(DOCKERFILE.read_text()):
        if word == "FROM":
            parts = rest.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else None
            st = Stage(work / f"stage{len(stages)}", name, parts[0])
            stages.append(st)
            if name:
                named[name] = st
            continue
        assert st is not None, f"{word} before FROM"
        if word == "WORKDIR":
            st.cwd = st.path(rest) if rest.startswith("/") else st.cwd / rest
            st.cwd.mkdir(parents=True, exist_ok=True)
        elif word == "ENV":
            parts = shlex.split(rest)
            pairs = ([(parts[0], " ".join(parts[1:]))] if "=" not in parts[0]
                     else [tuple(p.split("=", 1)) for p in parts])  # fmt: skip
            for k, v in pairs:
                st.env[k] = st.mapped(v)
        elif word == "COPY":
            args = rest.split()
            src_stage = None
            if args[0].startswith("--from="):
                src_stage = named[args[0].split("=", 1)[1]]
                args = args[1:]
            *srcs, dst = args
            target = st.path(dst) if dst.startswith("/") else st.cwd / dst
            for s in srcs:
                src = src_stage.path(s) if src_stage else context / s
                assert src.exists(), f"COPY {s}: not in the build context"
                if src.is_dir():
                    shutil.copytree(src, target, dirs_exist_ok=True)
                elif dst.endswith("/") or target.is_dir() or len(srcs) > 1:
                    target.mkdir(parents=True, exist_ok=True)  # (into the directory)
                    shutil.copy2(src, target / src.name)
                else:
                    target.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, target)
        elif word == "RUN":
            cmd = st.mapped(rest)
            r = subprocess.run(["bash", "-ec", cmd], cwd=st.cwd, env=st.environ(),
                               capture_output=True, text=True, timeout=1200)  # fmt: skip
            assert r.returncode == 0, f"RUN {rest}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
        elif word == "ENTRYPOINT":
            st.entry = json.loads(rest)
        elif word == "CMD":
            st.cmd = json.loads(rest)
        elif word in ("EXPOSE", "VOLUME", "USER", "LABEL", "ARG"):
            pass  # (nothing a build makes; the run below is this test's user)
        else:
            raise AssertionError(f"the rehearsal does not know {word}")
    assert st is not None
    return st


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Stage:
    work = tmp_path_factory.mktemp("dockerbuild")
    # the build context of a clean clone: the tracked files only
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")  # fmt: skip
    context = work / "context"
    for f in filter(None, files):
        src = ROOT / f
        if src.is_file():
            (context / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, context / f)
    return build(context, work / "image")


def test_the_image_builds_and_serves(image: Stage) -> None:
    assert image.entry == ["posecast"] and image.cmd[:1] == ["serve"], (image.entry, image.cmd)
    assert image.venv is not None
    exe = shutil.which(image.entry[0], path=image.environ()["PATH"])
    assert exe is not None and exe.startswith(str(image.root)), exe
    # the viewer the web stage built is in the package the image installed
    site = next((image.root / "venv" / "lib").glob("python3*/site-packages"))
    static = site / "posecast" / "static"
    assert (static / "index.html").is_file(), sorted(p.name for p in static.glob("*"))
    # the kernels compiled at build time, in the cache the image names
    cache = Path(image.env["NUMBA_CACHE_DIR"])
    assert cache.is_relative_to(image.root) and any(cache.rglob("*.nbi")), cache
    env = image.environ()
    env.update(POSECAST_API_KEYS=json.dumps({KEY: ["admin"]}), POSECAST_PORT="0")
    env["POSECAST_HOST"] = "127.0.0.1"  # (the image binds 0.0.0.0; here, loopback)
    log = image.root / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([exe, *image.cmd], cwd=image.cwd,
                                env=env, stdout=out, stderr=subprocess.STDOUT)  # fmt: skip
    try:
        t_end = time.monotonic() + 300
        url = None
        while url is None:
            m = re.search(READY, log.read_text(errors="replace"))
            if m:
                url = m.group(1)
            elif proc.poll() is not None or time.monotonic() > t_end:
                pytest.fail(f"the image's server did not start:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)
        h = {"X-API-Key": KEY}
        t_end = time.monotonic() + 60
        while True:  # its --demo crowd, stepping
            health = httpx.get(f"{url}/v1/health", headers=h, timeout=10).json()
            if health.get("characters", 0) > 0 and health.get("tick", 0) > 30:
                break
            assert time.monotonic() < t_end, health
            time.sleep(0.5)
        assert health["status"] == "ok", health
        page = httpx.get(f"{url}/", headers=h, timeout=10, follow_redirects=True)
        assert page.status_code == 200 and "<html" in page.text.lower()
        # the engine the image's server picks ("auto"): the compiled kernels, not numpy
        probe = "from posecast.engine.idle.kernels import backend; print(backend().name)"
        r = subprocess.run([str(image.venv / "bin" / "python"), "-c", probe], env=env,
                           capture_output=True, text=True, timeout=300)  # fmt: skip
        assert r.stdout.strip() == "numba", (r.stdout, r.stderr[-2000:])
    finally:
        proc.terminate()
        proc.wait(30)
