"""Component processes forked from one that has already imported what they run.

A component process starts in seconds, not because of what it does but because of what it
imports: numpy, numba and the compiled kernels, scipy, zenoh, python-can, pymavlink. A
component killed on the vehicle (a hang, a crash) is data lost for that long. The fork
server imports all of that once, loads the estimator's kernels (ekf.estimator.warm_up), and
then forks each component on request: the child starts with everything in memory, opens its
own Zenoh session and runs (gateway/services/supervisor.py child_main). The children share the
server's pages until they write them (copy on write), so the modules' memory is paid once.

Each child is still a process of its own, with the isolation that pays: a child that
segfaults in a C extension, hangs in a read or grows its memory is killed and forked again
without touching the others. The server itself runs no component code (it imports, forks and
reaps) and holds no Zenoh session and no thread (``OPENBLAS_NUM_THREADS=1``: BLAS threads
would not survive a fork, and the components' matrices are far too small to use them).

Protocol (the supervisor's :class:`ForkServer`): JSON lines. The server's stdin: first
``{"config": tables, "source": path}``, then one spec per child (the spec of
supervisor.child_main). Its stdout: ``{"ready": true}`` once loaded, ``{"pid": N}`` per fork
in request order, ``{"exit": N, "code": C}`` when child N ends (C negative: the signal).
"""
from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time

log = logging.getLogger(__name__)

PRELOAD = ("numpy", "zenoh", "can", "serial", "cantools", "pymavlink.dialects.v20.common",
           "gateway.services.supervisor", "drivers.runner", "gateway.services.estimator_service",
           "gateway.services.mavlink.bridge", "gateway.services.recorder")
READY_TIMEOUT_S = 120.0


# ----------------------------------------------------------------------------- server side

def serve() -> int:
    import importlib
    from gateway.services.supervisor import _die_with_parent, configure_logging
    first = json.loads(sys.stdin.readline())
    _die_with_parent(first["parent"])
    configure_logging(first["log_format"], "forkserver", first.get("log_level", logging.INFO))
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except Exception as e:  # a child that needs it will say so itself
            log.warning("fork server: %s not preloaded: %s", name, e)
    from ekf.estimator import warm_up
    from gateway.contract.config import from_dict
    warm_up(from_dict(first["config"], first["source"]))
    out = sys.stdout
    lock = threading.Lock()

    def say(d: dict) -> None:
        with lock:
            out.write(json.dumps(d) + "\n")
            out.flush()

    say({"ready": True})
    r, w = os.pipe()   # SIGCHLD -> the reaping loop
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    stdin = sys.stdin.buffer
    os.set_blocking(stdin.fileno(), True)
    import selectors
    sel = selectors.DefaultSelector()
    sel.register(stdin, selectors.EVENT_READ)
    sel.register(r, selectors.EVENT_READ)
    buf = b""
    while True:
        for key, _ in sel.select(1.0):
            if key.fileobj == r:
                os.read(r, 4096)
                continue
            chunk = os.read(stdin.fileno(), 1 << 20)
            if not chunk:   # the supervisor is gone
                return 0
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                pid = os.fork()
                if pid == 0:
                    sel.close()
                    os.close(r)
                    os.close(w)
                    _child(json.loads(line))   # never returns
                say({"pid": pid})
        while True:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            say({"exit": pid, "code": os.waitstatus_to_exitcode(status)})


def _child(spec: dict) -> None:
    """In the forked child: a process of its own, then the component."""
    code = 1
    try:
        os.setpgid(0, 0)
        signal.set_wakeup_fd(-1)
        for s in (signal.SIGCHLD, signal.SIGTERM, signal.SIGINT):
            signal.signal(s, signal.SIG_DFL)
        devnull = os.open(os.devnull, os.O_RDWR)
        os.dup2(devnull, 0)
        os.dup2(2, 1)   # the server's stdout is its channel to the supervisor
        from gateway.services.supervisor import run_spec
        code = run_spec({**spec, "parent": os.getppid()})   # dies with the server, which dies with the supervisor
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


# ----------------------------------------------------------------------------- supervisor side

class ForkedProcess:
    """What the supervisor needs of a subprocess.Popen, for a child of the fork server."""

    def __init__(self, server: "ForkServer", pid: int):
        self._server, self.pid = server, pid
        self.returncode: int | None = None
        self._done = threading.Event()

    def _exited(self, code: int) -> None:
        self.returncode = code
        self._done.set()

    def poll(self) -> int | None:
        if self.returncode is None and not self._server.alive() and not _exists(self.pid):
            self._exited(-signal.SIGKILL)   # with the server gone nobody reports its exit
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            if not self._server.alive() and not _exists(self.pid):
                self._exited(-signal.SIGKILL)
                return self.returncode
            raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout)
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


class ForkServer:
    """The supervisor's end: starts the server, forks children through it, follows their exits."""

    def __init__(self, first: dict, env: dict | None = None):
        self._first = first
        self._env = {**(env or os.environ), "OPENBLAS_NUM_THREADS": "1"}
        self._proc: subprocess.Popen | None = None
        self._children: dict[int, ForkedProcess] = {}
        self._pending: list = []
        self._early: dict[int, int] = {}
        self._lock = threading.Lock()
        self._pid_ready = threading.Condition(self._lock)
        self._ready = threading.Event()

    def start(self) -> "ForkServer":
        self._proc = subprocess.Popen([sys.executable, "-m", "gateway.services.forkserver"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=self._env, process_group=0)
        self._proc.stdin.write((json.dumps(self._first) + "\n").encode())
        self._proc.stdin.flush()
        threading.Thread(target=self._read, name="forkserver", daemon=True).start()
        return self

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def ready(self, timeout: float = 0.0) -> bool:
        return self._ready.wait(timeout) and self.alive()

    def _read(self) -> None:
        for line in self._proc.stdout:
            msg = json.loads(line)
            if "ready" in msg:
                self._ready.set()
            elif "pid" in msg:
                with self._lock:
                    self._pending.append(msg["pid"])
                    self._pid_ready.notify_all()
            elif "exit" in msg:
                with self._lock:
                    child = self._children.pop(msg["exit"], None)
                    if child is None:   # gone before spawn() took its pid
                        self._early[msg["exit"]] = msg["code"]
                if child is not None:
                    child._exited(msg["code"])
        with self._lock:   # the server is gone: so are its children (they die with it)
            gone, self._children = list(self._children.values()), {}
            self._pid_ready.notify_all()
        for child in gone:
            child._exited(-signal.SIGKILL)

    def spawn(self, spec: dict, timeout: float = 10.0) -> ForkedProcess:
        """Fork a child that runs ``spec``; OSError when the server cannot."""
        if not self.alive():
            raise OSError("the fork server is not running")
        with self._lock:
            self._proc.stdin.write((json.dumps(spec) + "\n").encode())
            self._proc.stdin.flush()
            deadline = time.monotonic() + timeout
            while not self._pending:
                if not self.alive() or not self._pid_ready.wait(max(0.0, deadline - time.monotonic())):
                    raise OSError("the fork server did not fork")
            child = ForkedProcess(self, self._pending.pop(0))
            if child.pid in self._early:
                child._exited(self._early.pop(child.pid))
            else:
                self._children[child.pid] = child
        return child

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


if __name__ == "__main__":
    os._exit(serve())
