"""A real Prefect server and process worker for end-to-end tests, every process stopped by PID.

Each harness has its own PREFECT_HOME and port on 127.0.0.1. Processes start in their own
session (``start_new_session``) so that stopping one by its PID also reaches the children it
spawned (uvicorn workers, flow-run subprocesses, Dask worker processes): they share its
process-group id, which is that PID.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

PREFECT = str(Path(sys.executable).with_name("prefect"))
TERMINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop_process(process: subprocess.Popen, grace_s: float = 20.0) -> None:
    """SIGTERM, then SIGKILL, to the process and its process group (group id = its PID)."""
    if process.poll() is None:
        _signal_group(process.pid, signal.SIGTERM)
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            pass
    _signal_group(process.pid, signal.SIGKILL)
    if process.poll() is None:
        process.wait(timeout=10)


def _signal_group(pid: int, sig: int) -> None:
    try:
        os.killpg(pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


@dataclass
class PrefectHarness:
    """A Prefect server (and later workers) with an isolated home; use as a context manager."""

    home: Path
    logs: Path
    port: int = field(default_factory=free_port)
    processes: list[subprocess.Popen] = field(default_factory=list)

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            PREFECT_HOME=str(self.home),
            PREFECT_API_URL=self.api_url,
            PREFECT_SERVER_ANALYTICS_ENABLED="false",
            DO_NOT_TRACK="1",
            PREFECT_CLI_PROMPT="false",
            PREFECT_LOGGING_LEVEL="INFO",
        )
        return env

    def __enter__(self) -> PrefectHarness:
        self.home.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc: object) -> None:
        for process in reversed(self.processes):
            stop_process(process)

    def spawn(self, name: str, args: list[str], cwd: Path) -> subprocess.Popen:
        log = open(self.logs / f"{name}.log", "wb")
        env = self.env()
        if name == "server":
            env.pop("PREFECT_API_URL")
        process = subprocess.Popen(
            args, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        self.processes.append(process)
        return process

    def start_server(self, cwd: Path, timeout_s: float = 180.0) -> None:
        server = self.spawn(
            "server",
            [PREFECT, "server", "start", "--host", "127.0.0.1", "--port", str(self.port)],
            cwd,
        )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if server.poll() is not None:
                raise RuntimeError(f"prefect server exited early:\n{self.log_tail('server')}")
            try:
                if httpx.get(f"{self.api_url}/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.5)
        raise TimeoutError(
            f"prefect server not healthy after {timeout_s} s:\n{self.log_tail('server')}"
        )

    def cli(self, args: list[str], cwd: Path, timeout_s: float = 300.0) -> str:
        """Run a `prefect ...` command to completion; its output, or an error with the output."""
        done = subprocess.run(
            [PREFECT, *args],
            cwd=cwd,
            env=self.env(),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        if done.returncode != 0:
            raise RuntimeError(f"prefect {' '.join(args)} failed:\n{done.stdout}\n{done.stderr}")
        return done.stdout + done.stderr

    def start_worker(self, pool: str, cwd: Path) -> subprocess.Popen:
        return self.spawn(
            "worker", [PREFECT, "worker", "start", "--pool", pool, "--type", "process"], cwd
        )

    def flow_run(self, flow_run_id: str) -> dict:
        return httpx.get(f"{self.api_url}/flow_runs/{flow_run_id}", timeout=10).json()

    def wait_for_flow_run(self, flow_run_id: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            run = self.flow_run(flow_run_id)
            if run["state"] and run["state"]["type"] in TERMINAL:
                return run
            time.sleep(1.0)
        raise TimeoutError(
            f"flow run {flow_run_id} not finished after {timeout_s} s: "
            f"{json.dumps(self.flow_run(flow_run_id)['state'])}\n{self.log_tail('worker')}"
        )

    def flow_run_logs(self, flow_run_id: str) -> str:
        response = httpx.post(
            f"{self.api_url}/logs/filter",
            json={"logs": {"flow_run_id": {"any_": [flow_run_id]}}, "limit": 200},
            timeout=10,
        )
        return "\n".join(entry["message"] for entry in response.json())

    def log_tail(self, name: str, chars: int = 4000) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-chars:] if path.exists() else ""
