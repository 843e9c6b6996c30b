"""A ``posecast serve`` subprocess for the tests (``conftest.RunningServer``, the cluster
tests' ``cluster_support.ClusterProcess``): its log file, waiting for a line of it (the
URL it listens on), SIGTERM or SIGKILL."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

#: The line ``posecast serve`` prints once it listens (group 1: its base URL).
READY = r"posecast: listening on (http://\S+)"


def terminate(proc: subprocess.Popen[bytes], timeout: float) -> int:
    """SIGTERM, then wait (SIGKILL after ``timeout`` seconds); returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


class ServeProcess:
    """``posecast serve ARGS`` with its output in ``log_path``.

    Args:
        args: the flags after ``serve``.
        log_path: the file its stdout and stderr go to.
        env: variables added to this process's environment.
        preexec_fn: run in the child before ``exec`` (e.g. resource limits).
        start_seconds: how long :meth:`wait_for` (and so :attr:`url`) waits.
        prefix: words before the command that run it elsewhere and exec it (e.g. ``ip netns
            exec NS``: the process keeps its pid, so its signals still reach it).
    """

    def __init__(
        self,
        args: list[str],
        log_path: Path,
        env: dict[str, str] | None = None,
        preexec_fn: Callable[[], None] | None = None,
        start_seconds: float = 120.0,
        prefix: list[str] | None = None,
    ) -> None:
        self.args = args
        self.log_path = log_path
        self.start_seconds = start_seconds
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [*(prefix or []), sys.executable, "-m", "posecast.cli", "serve", *args],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, **(env or {})},
            preexec_fn=preexec_fn,
        )
        self._url: str | None = None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_for(self, pattern: str) -> re.Match[str]:
        """The first match of ``pattern`` in the log, once it is there; fails the test
        with the log if the process exits first or ``start_seconds`` pass (then it is
        killed)."""
        t_end = time.monotonic() + self.start_seconds
        while True:
            m = re.search(pattern, self.log())
            if m:
                return m
            if self.proc.poll() is not None:
                pytest.fail(
                    f"posecast serve {self.args} exited with {self.proc.returncode}:\n{self.log()}"
                )
            if time.monotonic() > t_end:
                self.kill()
                pytest.fail(f"posecast serve {self.args} did not start in time:\n{self.log()}")
            time.sleep(0.05)

    @property
    def url(self) -> str:
        """The server's base URL, once it listens."""
        if self._url is None:
            self._url = self.wait_for(READY).group(1)
        return self._url

    def kill(self) -> int:
        """SIGKILL (``kill -9``: no shutdown at all); returns the exit code (-9)."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        return int(self.proc.returncode)

    def stop(self, timeout: float = 15.0) -> int:
        """SIGTERM, then wait (SIGKILL after ``timeout``); returns the exit code."""
        code = terminate(self.proc, timeout)
        self._log.close()
        return code
