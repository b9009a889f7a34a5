"""Starting and stopping the package's nodes as processes (demo, bringup, bench loop): each one is
its executable's `main()` in this Python, with ROS arguments, in its own process group."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from ..nodes import entry_point


def ros_args(params: dict, params_files: tuple[str, ...] = ()) -> list[str]:
    """`--ros-args [--params-file F ...] -p k:=v ...` (files first: the -p values win)."""
    out = ["--ros-args"]
    for f in params_files:
        out += ["--params-file", f]
    for k, v in params.items():
        if isinstance(v, bool):
            v = "true" if v else "false"
        out += ["-p", f"{k}:={v}"]
    return out


def node_command(name: str, params: dict, params_files: tuple[str, ...] = ()) -> list[str]:
    """The command line that runs executable `name` with ROS parameters, in this Python."""
    mod, _, fn = entry_point(name).partition(":")
    code = f"import sys; from {mod} import {fn} as m; sys.exit(m())"
    return [sys.executable, "-c", code, *ros_args(params, params_files)]


def start(cmd: list[str], env: dict | None = None, **popen) -> subprocess.Popen:
    """A node process in its own session (a Ctrl-C of the terminal reaches only us; we stop it)."""
    return subprocess.Popen(cmd, env=env, start_new_session=True, **popen)


def stop_processes(procs: list[subprocess.Popen], timeout_s: float = 5.0) -> None:
    """SIGINT to each running process group (the nodes' clean shutdown), SIGKILL after timeout_s."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    end = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait()
