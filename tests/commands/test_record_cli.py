"""``posecast record``: its arguments are checked before it connects and records."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from posecast.cli import main


@pytest.mark.parametrize(
    ("output", "message"),
    [
        ("/no/such/dir/x.bvh", "the directory /no/such/dir does not exist"),
        ("{tmp}/dir.bvh", "is a directory"),
    ],
)
def test_record_checks_the_output_before_recording(
    output: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # issue 17, finding 8: the take used to be recorded for the whole duration before the
    # missing directory was noticed. Port 9 on loopback has no server: a check that came
    # after connecting would fail with a connection error instead.
    (tmp_path / "dir.bvh").mkdir()
    t0 = time.monotonic()
    rc = main(["record", "--url", "http://127.0.0.1:9", "--character", "demo01",
               "--seconds", "30", "-o", output.format(tmp=tmp_path)])  # fmt: skip
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("posecast record: error:") and message in err
    assert time.monotonic() - t0 < 5.0


@pytest.mark.parametrize("seconds", ["inf", "nan", "-1", "1e9"])
def test_record_refuses_seconds_out_of_range(
    seconds: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["record", "--url", "http://127.0.0.1:9", "--character", "demo01",
               "--seconds", seconds, "-o", str(tmp_path / "x.bvh")])  # fmt: skip
    assert rc == 1
    assert "--seconds must be in (0, 3600]" in capsys.readouterr().err
