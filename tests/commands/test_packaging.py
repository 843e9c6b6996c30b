"""The shipped container: what its Dockerfile installs and prepares.

No Docker engine runs on the test machines, so the image itself is not built here; these
checks pin the two things the image must do for the engine to run as benchmarked: install
the extra that brings the compiled kernels, and compile them at build time into a cache the
unprivileged user can use.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run_lines() -> list[str]:
    text = (ROOT / "docker" / "Dockerfile").read_text().replace("\\\n", " ")
    return [ln.strip()[4:] for ln in text.splitlines() if ln.strip().startswith("RUN ")]


def test_the_image_installs_the_compiled_kernels() -> None:
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    needs = {name for name, deps in extras.items() if any(d.startswith("numba") for d in deps)}
    installs = [m.group(1) for ln in _run_lines() for m in re.finditer(r"'\.\[([\w,]+)\]'", ln)]
    assert installs, "the Dockerfile installs posecast with no extras"
    assert set(installs[0].split(",")) & (needs - {"dev"}), (installs, needs)


def test_the_image_compiles_the_kernels_at_build_time() -> None:
    text = (ROOT / "docker" / "Dockerfile").read_text()
    assert re.search(r"^ENV NUMBA_CACHE_DIR=\S+", text, re.M)
    assert any("import posecast.engine.idle.kernels.compiled" in ln for ln in _run_lines())
    # the compile step comes before the image drops to an unprivileged user
    assert text.index("kernels.compiled") < text.index("USER nobody")
