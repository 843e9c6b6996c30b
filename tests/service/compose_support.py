"""``docker/compose.cluster.yml`` and ``docker/Dockerfile`` read as Docker reads them, for
the tests that run the compose file's services without Docker (no engine runs here):
``test_compose_cluster`` (local processes on loopback) and ``test_cluster_network`` (a
host of its own for each service)."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "docker" / "compose.cluster.yml"
DOCKERFILE = REPO / "docker" / "Dockerfile"


def compose_services() -> dict[str, Any]:
    """The compose file's ``services``."""
    return yaml.safe_load(COMPOSE.read_text())["services"]  # type: ignore[no-any-return]


def container_port(mapping: str | int) -> int:
    """The container's side of a ``ports`` entry (``"8765:8765"``, ``"8766/tcp"``, 8765)."""
    return int(str(mapping).split(":")[-1].split("/")[0])


def dockerfile() -> tuple[list[str], dict[str, str]]:
    """The last stage's ENTRYPOINT (exec form) and ENV of ``docker/Dockerfile``."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    entry: list[str] = []
    env: dict[str, str] = {}
    for line in text.splitlines():
        word, _, rest = line.strip().partition(" ")
        word = word.upper()
        if word == "FROM":
            entry, env = [], {}
        elif word == "ENV":
            parts = shlex.split(rest)
            if parts and "=" not in parts[0]:  # the legacy form: ENV NAME value
                env[parts[0]] = " ".join(parts[1:])
            else:
                env.update(p.split("=", 1) for p in parts)  # type: ignore[misc]
        elif word == "ENTRYPOINT":
            entry = json.loads(rest)
    return entry, env


def interpolate(value: str, outside: dict[str, str]) -> str:
    """Compose's ``${NAME}``, ``${NAME:-default}``, ``${NAME:?error}`` and ``$$``."""

    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        got = outside.get(name)
        if op == ":?" and not got:
            raise ValueError(f"the compose file needs {name}: {arg}")
        if op == ":-" and not got:
            return arg
        return got or ""

    # the error and default texts may hold braces of their own (a JSON example)
    return re.sub(r"\$\$|\$\{(\w+)(?:(:[?-])((?:[^{}]|\{[^{}]*\})*))?\}", one, value)
