"""Real services for the tests: a PostgreSQL server and an S3-compatible server (moto), each started in a
temporary folder on a free port and stopped at exit.

Where a service cannot be had, the tests that need it skip with the reason outside CI and fail in CI
(`CI` set), so a CI run can never pass without having run them.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest


def unavailable(reason: str) -> None:
    """Skip outside CI, fail in CI."""
    if os.environ.get("CI"):
        pytest.fail(f"{reason} (CI must run these tests: see .ci/run)", pytrace=False)
    pytest.skip(reason)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen | None = None) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return False
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
        time.sleep(0.1)
    return False


# --- PostgreSQL ------------------------------------------------------------------------------------


def postgres_bin_dir() -> Path | None:
    """The folder with initdb and pg_ctl: on PATH, or Debian's /usr/lib/postgresql/<version>/bin."""
    initdb = shutil.which("initdb")
    if initdb and shutil.which("pg_ctl"):
        return Path(os.path.realpath(initdb)).parent
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(p.split("/")[4]))
    return Path(found[-1]).parent if found else None


@dataclass
class PostgresServer:
    """A throw-away PostgreSQL server; ``new_database()`` gives each test its own database."""

    port: int
    datadir: Path
    bin_dir: Path
    superuser: str = "postgres"

    def url(self, database: str = "postgres", user: str | None = None, password: str | None = None) -> str:
        auth = user or self.superuser
        if password:
            auth += f":{password}"
        return f"postgresql+psycopg://{auth}@127.0.0.1:{self.port}/{database}"

    def execute(self, sql: str, database: str = "postgres") -> None:
        import psycopg

        with psycopg.connect(self.url(database).replace("+psycopg", ""), autocommit=True) as conn:
            conn.execute(sql)

    def new_database(self) -> str:
        """The URL of a new empty database (dropped with the server)."""
        name = f"t_{uuid.uuid4().hex[:12]}"
        self.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def pg_ctl(self, *args: str) -> subprocess.CompletedProcess:
        return _as_postgres([str(self.bin_dir / "pg_ctl"), "-D", str(self.datadir), *args])

    def stop(self) -> None:
        self.pg_ctl("stop", "-m", "immediate", "-w")

    def start(self) -> None:
        log = self.datadir.parent / "server.log"
        options = f"-p {self.port} -k {self.datadir.parent} -c listen_addresses=127.0.0.1 -c fsync=off"
        result = self.pg_ctl("start", "-w", "-t", "60", "-l", str(log), "-o", options)
        if result.returncode != 0:
            tail = log.read_text()[-2000:] if log.exists() else ""
            raise RuntimeError(f"pg_ctl start failed: {result.stdout}{result.stderr}{tail}")


def _as_postgres(cmd: list[str]) -> subprocess.CompletedProcess:
    """Run `cmd` as the `postgres` user when we are root (the server refuses to run as root)."""
    if os.geteuid() == 0:
        cmd = ["runuser", "-u", "postgres", "--", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd="/")


@contextlib.contextmanager
def postgres_server() -> Iterator[PostgresServer]:
    bin_dir = postgres_bin_dir()
    if bin_dir is None:
        unavailable("PostgreSQL is not installed (Debian: apt-get install -y postgresql)")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        unavailable("psycopg is not installed (pip install 'psycopg[binary]')")
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            unavailable("running as root and there is no `postgres` user to run the server as")
    tmp = Path(tempfile.mkdtemp(prefix="orch-pg-"))
    datadir = tmp / "data"
    if os.geteuid() == 0:
        owner = pwd.getpwnam("postgres")
        os.chown(tmp, owner.pw_uid, owner.pw_gid)
    server = PostgresServer(port=free_port(), datadir=datadir, bin_dir=bin_dir)
    try:
        init = _as_postgres(
            [str(bin_dir / "initdb"), "-D", str(datadir), "-U", "postgres", "--auth=trust", "-E", "UTF8"]
        )
        if init.returncode != 0:
            raise RuntimeError(f"initdb failed: {init.stdout}{init.stderr}")
        server.start()
        yield server
    finally:
        if (datadir / "postmaster.pid").exists():
            server.stop()
        shutil.rmtree(tmp, ignore_errors=True)


# --- S3 (moto's server mode) ------------------------------------------------------------------------

S3_ENV = {
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_DEFAULT_REGION": "us-east-1",
}


class TcpProxy:
    """Forwards 127.0.0.1:`port` to `upstream`; ``pause()`` refuses and drops connections, as an
    unreachable server does, until ``resume()``."""

    def __init__(self, port: int, upstream: int) -> None:
        self.port = port
        self.upstream = upstream
        self._listener: socket.socket | None = None
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()

    def resume(self) -> None:
        if self._listener is not None:
            return
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def pause(self) -> None:
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)
            listener.close()
        with self._lock:
            conns, self._conns = self._conns, []
        for conn in conns:
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
            conn.close()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            try:
                server = socket.create_connection(("127.0.0.1", self.upstream))
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns += [client, server]
            for a, b in ((client, server), (server, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for s in (source, sink):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)


@dataclass
class S3Server:
    """moto's S3 server in a subprocess, reached through a proxy: ``stop()`` makes it unreachable (its
    data kept) and ``start()`` brings it back, as a store that goes away for a while."""

    port: int
    moto_port: int
    proc: subprocess.Popen | None = None
    proxy: TcpProxy | None = None

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def launch(self) -> None:
        cmd = [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(self.moto_port)]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, **S3_ENV}
        )
        if not wait_for_port(self.moto_port, 60, self.proc):
            self.shutdown()
            raise RuntimeError("moto's S3 server did not start")
        self.proxy = TcpProxy(self.port, self.moto_port)
        self.proxy.resume()

    def stop(self) -> None:
        assert self.proxy is not None
        self.proxy.pause()

    def start(self) -> None:
        assert self.proxy is not None
        self.proxy.resume()

    def shutdown(self) -> None:
        if self.proxy is not None:
            self.proxy.pause()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc = None

    def new_bucket(self) -> str:
        import boto3

        name = f"orch-{uuid.uuid4().hex[:12]}"
        boto3.client("s3", endpoint_url=self.endpoint, **_boto_credentials()).create_bucket(Bucket=name)
        return name


def _boto_credentials() -> dict[str, str]:
    return {
        "aws_access_key_id": S3_ENV["AWS_ACCESS_KEY_ID"],
        "aws_secret_access_key": S3_ENV["AWS_SECRET_ACCESS_KEY"],
        "region_name": S3_ENV["AWS_DEFAULT_REGION"],
    }


@contextlib.contextmanager
def s3_server() -> Iterator[S3Server]:
    for module in ("moto.server", "s3fs", "flask"):
        try:
            __import__(module)
        except ImportError:
            unavailable(f"{module} is not installed (pip install 'moto[server]' s3fs)")
    server = S3Server(port=free_port(), moto_port=free_port())
    server.launch()
    try:
        yield server
    finally:
        server.shutdown()


# --- a Ray cluster of several nodes on this machine -------------------------------------------------


@dataclass
class RayCluster:
    """A head node and workers, each a `ray start --block` in its own process group and temp dir."""

    address: str
    temp_dirs: list[Path]
    procs: list[subprocess.Popen]
    node_ids: list[str]
    dashboard: str | None = None
    """the job server's URL (`ray job submit --address`), where the head runs its dashboard"""

    def raylets(self) -> dict[str, tuple[int, int]]:
        """Each live node's (index in `temp_dirs`, raylet pid), by node id: the head is index 0.

        Read from the raylets' command lines (`--node_id=`, `--session_dir=` under the node's temp dir).
        """
        found = {}
        for cmdline_file in Path("/proc").glob("[0-9]*/cmdline"):
            with contextlib.suppress(OSError):
                args = cmdline_file.read_bytes().decode(errors="replace").split("\0")
                if not args or Path(args[0]).name != "raylet":
                    continue
                flags = dict(a[2:].split("=", 1) for a in args if a.startswith("--") and "=" in a)
                session = Path(flags.get("session_dir", "/"))
                for index, temp in enumerate(self.temp_dirs):
                    if session.is_relative_to(temp) and "node_id" in flags:
                        found[flags["node_id"]] = (index, int(cmdline_file.parent.name))
        return found

    def kill_node(self, node_id: str) -> list[int]:
        """What a machine's loss does to a node: SIGKILL, at once, its raylet and every process under it
        (its workers and what they started) and in its process group. The pids killed.

        Killing the raylet alone is not a lost node: its workers notice only at their next check of the
        raylet (about a second) and may go on training and writing results until then.
        """
        index, raylet = self.raylets()[node_id]
        group = os.getpgid(self.procs[index].pid)
        parents: dict[int, int] = {}
        groups: dict[int, int] = {}
        for stat_file in Path("/proc").glob("[0-9]*/stat"):
            with contextlib.suppress(OSError, ValueError, IndexError):
                fields = stat_file.read_text().rsplit(")", 1)[1].split()
                pid = int(stat_file.parent.name)
                parents[pid], groups[pid] = int(fields[1]), int(fields[2])
        doomed = {pid for pid, pgid in groups.items() if pgid == group} | {raylet}
        grew = True
        while grew:
            below = {pid for pid, ppid in parents.items() if ppid in doomed} - doomed
            doomed |= below
            grew = bool(below)
        for pid in doomed:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        return sorted(doomed)

    def log_text(self) -> str:
        """Everything the nodes' workers wrote to their logs."""
        parts = []
        for temp in self.temp_dirs:
            for path in sorted(temp.glob("session_*/logs/worker-*")):
                with contextlib.suppress(OSError):
                    parts.append(path.read_text(errors="replace"))
        return "\n".join(parts)


def _ray_start(*args: str, temp_dir: Path, env: dict[str, str]) -> subprocess.Popen:
    ray = shutil.which("ray") or str(Path(sys.executable).parent / "ray")
    cmd = [ray, "start", "--block", "--disable-usage-stats", "--temp-dir", str(temp_dir), *args]
    log = open(temp_dir.parent / f"{temp_dir.name}.log", "wb")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _alive_nodes(address: str, want: int, timeout_s: float) -> list[str]:
    """The node ids once `want` nodes are alive (a helper process: this one stays no Ray driver)."""
    code = (
        "import ray, sys, time\n"
        f"ray.init(address={address!r}, logging_level='ERROR', include_dashboard=False)\n"
        f"deadline = time.monotonic() + {timeout_s}\n"
        "while True:\n"
        "    ids = sorted(n['NodeID'] for n in ray.nodes() if n['Alive'])\n"
        f"    if len(ids) >= {want} or time.monotonic() > deadline: break\n"
        "    time.sleep(0.5)\n"
        "print(' '.join(ids))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout_s + 120, env=env
    )
    return out.stdout.split()


def _stop(procs: list[subprocess.Popen]) -> None:
    for proc in reversed(procs):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
    for proc in reversed(procs):
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # what the node started and left behind
        proc.wait()


@contextlib.contextmanager
def ray_cluster(
    nodes: int = 2, cpus_per_node: int = 1, *, head_cpus: int | None = None, dashboard: bool = False
) -> Iterator[RayCluster]:
    """`nodes` Ray nodes on this machine, each with `cpus_per_node` CPUs (the head `head_cpus` if given)
    and its own temp dir; with `dashboard`, the head runs Ray's dashboard and job server."""
    if shutil.which("ray") is None and not (Path(sys.executable).parent / "ray").exists():
        unavailable("the `ray` command is not installed")
    base = Path(tempfile.mkdtemp(prefix="orch-ray-", dir="/tmp"))  # Ray's socket paths must stay short
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.setdefault("RAY_worker_niceness", "0")
    port = free_port()
    address = f"127.0.0.1:{port}"
    procs: list[subprocess.Popen] = []
    temp_dirs = [base / f"node{i}" for i in range(nodes)]
    try:

        def resources(cpus: int) -> tuple[str, ...]:
            # the agent's port is fixed by default: another cluster on this machine may hold it
            own_ports = ("--dashboard-agent-listen-port", str(free_port()))
            return ("--num-cpus", str(cpus), "--node-ip-address", "127.0.0.1", *own_ports)

        head_cpus = cpus_per_node if head_cpus is None else head_cpus
        head_args = ["--head", "--port", str(port), *resources(head_cpus)]
        head_args += ["--ray-client-server-port", str(free_port())]
        dashboard_port = free_port()
        if dashboard:
            head_args += ["--include-dashboard=true", "--dashboard-host", "127.0.0.1"]
            head_args += ["--dashboard-port", str(dashboard_port)]
        else:
            head_args.append("--include-dashboard=false")
        procs.append(_ray_start(*head_args, temp_dir=temp_dirs[0], env=env))
        if not wait_for_port(port, 120, procs[0]):
            raise RuntimeError(f"the Ray head did not start: {(base / 'node0.log').read_text()[-2000:]}")
        if dashboard and not wait_for_port(dashboard_port, 180, procs[0]):
            raise RuntimeError(f"Ray's dashboard did not start: {(base / 'node0.log').read_text()[-2000:]}")
        for temp in temp_dirs[1:]:
            procs.append(
                _ray_start(f"--address={address}", *resources(cpus_per_node), temp_dir=temp, env=env)
            )
        node_ids = _alive_nodes(address, nodes, 180)
        if len(node_ids) < nodes:
            logs = "".join((base / f"node{i}.log").read_text()[-1000:] for i in range(nodes))
            raise RuntimeError(f"{len(node_ids)} of {nodes} Ray nodes came up: {logs}")
        yield RayCluster(
            address=address,
            temp_dirs=temp_dirs,
            procs=procs,
            node_ids=node_ids,
            dashboard=f"http://127.0.0.1:{dashboard_port}" if dashboard else None,
        )
    finally:
        _stop(procs)
        shutil.rmtree(base, ignore_errors=True)
