"""Running several local JAX processes at once in tests (gloo collectives on 127.0.0.1)."""

from __future__ import annotations

import socket
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_processes(commands: Sequence[list[str]], logs: Sequence[Path], *, cwd, env, timeout: float,
                  while_running: Callable[[], None] | None = None) -> None:  # fmt: skip
    """Start every command (stdout/stderr to its log file: a full pipe would stall gloo), call
    ``while_running`` meanwhile, and wait up to ``timeout`` s; kill leftovers. Fails the test on a
    timeout or a non-zero exit, quoting that process's log."""
    procs = []
    try:
        for cmd, log in zip(commands, logs, strict=True):
            with open(log, "w") as f:
                procs.append(subprocess.Popen(cmd, cwd=cwd, env=env, stdout=f, stderr=f))
        if while_running is not None:
            while_running()
        for p in procs:
            p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{len(commands)} processes did not finish in {timeout} s")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    for pid, (p, log) in enumerate(zip(procs, logs, strict=True)):
        assert p.returncode == 0, f"process {pid} failed:\n{Path(log).read_text()[-4000:]}"
