"""Run the browser codec's node tests (clients/web/test) so that pytest covers them."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_web_codec_matches_the_golden_vectors() -> None:
    node = shutil.which("node")
    if node is None:
        if os.environ.get("CI"):
            pytest.fail("node is required (the web codec's tests run under node --test)")
        pytest.skip("node is not installed")
    proc = subprocess.run(
        [node, "--test", "clients/web/test/"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    summary = [line for line in proc.stdout.splitlines() if line.startswith("# ")]
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "# fail 0" in summary, summary
    passed = next(int(s.split()[-1]) for s in summary if s.startswith("# pass"))
    assert passed >= 30, summary  # one test per vector and then some
