"""CLI builds in their own sessions, watched through events instead of timed: a test waits for a build's output
line, its pause at a fault point (``LYFTPREP_FAULT=pause:...``, see ``lyftprep.pipeline.faults``) or its exit,
whichever comes first, and every process group it started is killed when it leaves, failed or not."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

LYFTPREP = [sys.executable, "-m", "lyftprep"]
WAIT_S = 240.0  # how long any one event may take to come: a hung build fails, it never blocks CI


def build_command(catalog: Path, cache: Path | str, workers: int = 0) -> list[str]:
    return [*LYFTPREP, "build", "--catalog", str(catalog), "--cache", str(cache), "--workers", str(workers),
            "--no-progress"]  # fmt: skip


def build_env(fault: str | None = None, **extra: str) -> dict[str, str]:
    """The test's environment for a CLI build: unbuffered output (each line arrives as it is printed)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "PYTHONUNBUFFERED": "1", **extra}
    env.pop("LYFTPREP_FAULT", None)
    if fault:
        env["LYFTPREP_FAULT"] = fault
    return env


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the build's whole session (its Dask workers too); a group already gone is fine."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


@dataclass
class Event:
    build: Build
    kind: str  # "line", "paused" or "exit"
    text: str = ""  # the line; for "paused" the point ("static.mid-write:1"); for "exit" the return code
    conn: socket.socket | None = None  # "paused": answer on it to let the build go on


@dataclass
class Build:
    name: str
    proc: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    rc: int | None = None  # set when its exit event has been taken off the queue

    @property
    def output(self) -> str:
        return "".join(self.lines)


class Builds:
    """Builds started by one test, their events on one queue, and a loopback address their pauses report to."""

    def __init__(self) -> None:
        self.events: queue.Queue[Event] = queue.Queue()
        self.started: list[Build] = []
        self.paused: list[socket.socket] = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self.address = "{}:{}".format(*self._server.getsockname())
        self._lock = threading.Lock()
        self._by_sid: dict[int, Build] = {}  # a build runs in its own session: its id is the CLI's pid
        threading.Thread(target=self._accept, name="pause-listener", daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:  # closed at the end of the test
                return
            words = conn.makefile("r").readline().split()  # "paused <point>:<n> pid <pid> sid <session>"
            with self._lock:  # a build is registered under the same lock it is started under
                owner = self._by_sid.get(int(words[5])) if len(words) == 6 and words[5].isdigit() else None
            if owner is None:  # killed before it said where it stood, or not one of these builds: no event
                conn.close()
                continue
            self.paused.append(conn)
            self.events.put(Event(owner, "paused", words[1], conn))

    def start(self, name: str, catalog: Path, cache: Path | str, workers: int = 0, fault: str | None = None) -> Build:
        env = build_env(fault, LYFTPREP_FAULT_SIGNAL=self.address)
        with self._lock:
            proc = subprocess.Popen(
                build_command(catalog, cache, workers), env=env, start_new_session=True, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True,
            )  # fmt: skip
            build = Build(name, proc)
            self.started.append(build)
            self._by_sid[proc.pid] = build

        def read() -> None:
            for line in proc.stdout:
                build.lines.append(line)
                self.events.put(Event(build, "line", line))
            self.events.put(Event(build, "exit", str(proc.wait())))

        threading.Thread(target=read, name=f"build-{name}", daemon=True).start()
        return build

    def wait_for(self, what: str, of: Build, match: Callable[[Event], bool]) -> Event:
        """The first event of ``of`` that ``match`` accepts (other builds' events pass by); an AssertionError with
        every build's output when ``of`` exits first or no such event comes within ``WAIT_S``."""
        while True:
            try:
                event = self.events.get(timeout=WAIT_S)
            except queue.Empty:
                raise AssertionError(f"no {what} of {of.name} within {WAIT_S:.0f} s:\n{self._outputs()}") from None
            if event.kind == "exit":
                event.build.rc = int(event.text)
            if event.build is of and match(event):
                return event
            if event.build is of and event.kind == "exit":
                raise AssertionError(f"{of.name} exited ({event.text}) before {what}:\n{self._outputs()}")

    def line_of(self, build: Build, text: str) -> str:
        return self.wait_for(f"a line {text!r}", build, lambda e: e.kind == "line" and text in e.text).text

    def pause_of(self, build: Build) -> Event:
        return self.wait_for("a pause", build, lambda e: e.kind == "paused")

    def exit_of(self, build: Build) -> int:
        """Wait for ``build`` to exit; its return code."""
        if build.rc is None:
            self.wait_for("the exit", build, lambda e: e.kind == "exit")
        return build.rc

    def _outputs(self) -> str:
        return "\n".join(f"--- {b.name} (rc {b.proc.poll()}):\n{b.output[-4000:]}" for b in self.started)

    def close(self) -> None:
        for b in self.started:
            kill_group(b.proc)
        for b in self.started:
            with contextlib.suppress(subprocess.TimeoutExpired):
                b.proc.wait(30)
        for conn in self.paused:
            conn.close()
        self._server.close()


@contextlib.contextmanager
def watched_builds() -> Iterator[Builds]:
    builds = Builds()
    try:
        yield builds
    finally:
        builds.close()


def kill_at(builds: Builds, name: str, catalog: Path, cache: Path | str, point: str, workers: int = 0) -> str:
    """Start a build that pauses at ``point`` (``stage.where[:n]``), SIGKILL its session there; the point it
    stopped at. Fails when the build exits without reaching it or survives the kill."""
    build = builds.start(name, catalog, cache, workers=workers, fault=f"pause:{point}")
    paused = builds.pause_of(build)
    kill_group(build.proc)
    rc = builds.exit_of(build)
    assert rc == -signal.SIGKILL, f"{name} was not killed (rc {rc}):\n{build.output}"
    return paused.text
