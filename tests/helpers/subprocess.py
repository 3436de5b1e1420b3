"""Python subprocesses with several forced CPU devices, or several ``jax.distributed``
processes on the loopback interface.

Forced CPU devices need ``XLA_FLAGS`` before JAX starts, and a multi-process run needs
processes, so such tests (and ``benchmarks/sweep.py``) run their code in children. A child
finds the repository on ``PYTHONPATH`` (set here): it imports ``epvajax`` and
``tests.helpers`` as the parent does. No pytest import: the benchmark uses this module too.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from collections.abc import Sequence

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
#: Seconds a child may run by default.
TIMEOUT = 240


def device_env(n_devices: int = 1, *, paths: Sequence[str] = (), cpu_only: bool = False):
    """The environment of a child: this one, with ``n_devices`` forced host (CPU) devices
    appended to ``XLA_FLAGS``, the repository root and ``paths`` first on ``PYTHONPATH``,
    and ``JAX_PLATFORMS=cpu`` if `cpu_only`."""
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "")
    env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n_devices}".strip()
    env["PYTHONPATH"] = os.pathsep.join([ROOT, *paths, env.get("PYTHONPATH", "")])
    if cpu_only:
        env["JAX_PLATFORMS"] = "cpu"
    return env


def _check(returncode: int, stderr: str, what: str) -> None:
    if returncode != 0:
        raise AssertionError(f"{what} exited with {returncode}:\n{stderr[-3000:]}")


def run_python(code: str, *args: str, n_devices: int = 1, timeout: float = TIMEOUT,
               env=None, what: str = "child") -> str:
    """Run ``python -c code args...`` (environment `env`, default
    :func:`device_env(n_devices) <device_env>`); returns its stdout. Raises
    ``AssertionError`` with the end of its stderr if it fails."""
    p = subprocess.run(
        [sys.executable, "-c", code, *args],
        env=device_env(n_devices) if env is None else env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    _check(p.returncode, p.stderr, what)
    return p.stdout


def last_json(stdout: str):
    """The JSON value on the last line of a child's stdout."""
    return json.loads(stdout.strip().splitlines()[-1])


def run_json(code: str, *args: str, n_devices: int = 1, timeout: float = TIMEOUT,
             env=None, what: str = "child"):
    """:func:`run_python`, returning the JSON value its last line of stdout prints."""
    return last_json(run_python(code, *args, n_devices=n_devices, timeout=timeout, env=env,
                                what=what))


def free_port() -> int:
    """A TCP port free on 127.0.0.1 (for a ``jax.distributed`` coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_together(commands: Sequence[Sequence[str]], *, env=None, timeout: float = TIMEOUT,
                 what: str = "processes") -> list[str]:
    """Start every command at once (e.g. the processes of one ``jax.distributed`` run) and
    wait for all; returns their stdouts in order. Raises ``AssertionError`` if one fails or
    they run past `timeout` seconds (the others are then killed)."""
    env = device_env(1) if env is None else env
    procs = [subprocess.Popen(list(cmd), env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for cmd in commands]
    outs = []
    try:
        for p in procs:
            try:
                so, se = p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                raise AssertionError(f"{what} timed out") from None
            _check(p.returncode, se, what)
            outs.append(so)
    finally:
        for q in procs:  # the others, if one failed or timed out
            if q.poll() is None:
                q.kill()
                q.communicate()
    return outs


def python_processes(code: str, args_per_process: Sequence[Sequence[str]], **kw) -> list[str]:
    """:func:`run_together` of ``python -c code args`` for each argument list."""
    cmds = [[sys.executable, "-c", code, *args] for args in args_per_process]
    return run_together(cmds, **kw)
