"""Worker subprocesses that speak JSON lines, and the one queue their messages arrive on.

The pool behind `tail-demos generate` (a process per task), `tail-sim run` (long-lived
episode workers) and `tail-train continual`'s simulation evaluations (long-lived
evaluation workers). No pickle crosses the process boundary: the parent writes one JSON
object per line to a worker's stdin; the worker writes one per line to its stdout. With a
`prefix`, only stdout lines that start with it are messages and the rest is library
chatter; without one, every line that parses as JSON is a message.

Each worker's stdout is read by its own thread into the pool's queue, so the parent waits
on one queue for whichever worker speaks next:
    (worker, "message", dict)   a message
    (worker, "chatter", str)    a line that is not one (prefix set)
    (worker, "exit", None)      its stdout closed: it exited or is exiting
What a worker runs next (a fixed share, the task it already has an env for, a process per
job) is the caller's; the pool only starts, talks to and stops processes.
"""
from __future__ import annotations

import json
import queue
import subprocess
import threading
from typing import Any

Event = tuple["Worker", str, Any]


class Worker:
    """One worker process. `job` is the caller's note of what it is running (None: idle)."""

    def __init__(self, index: int, proc: subprocess.Popen, prefix: str):
        self.index, self.proc, self.prefix = index, proc, prefix
        self.alive = True
        self.job: Any = None

    def send(self, msg: dict) -> None:
        """One message to the worker's stdin; a worker that has gone is not an error here
        (its exit event says so)."""
        try:
            self.proc.stdin.write(json.dumps(msg) + "\n")
            self.proc.stdin.flush()
        except (BrokenPipeError, ValueError, OSError):
            pass

    def close_stdin(self) -> None:
        """EOF on stdin: the worker's signal to finish and exit."""
        try:
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    def _read(self, events: queue.Queue) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            if self.prefix and not line.startswith(self.prefix):
                events.put((self, "chatter", line))
                continue
            try:
                msg = json.loads(line[len(self.prefix):])
            except json.JSONDecodeError:
                if self.prefix:
                    events.put((self, "chatter", line))
                continue
            events.put((self, "message", msg))
        events.put((self, "exit", None))


class WorkerPool:
    def __init__(self):
        self.events: queue.Queue = queue.Queue()
        self.workers: list[Worker] = []

    def start(self, cmd: list[str], *, prefix: str = "", env: dict | None = None, stderr=None,
              cwd: str | None = None, stdin: bool = True) -> Worker:
        """Start `cmd`; stderr: a file, subprocess.DEVNULL or None (inherited); stdin=False:
        the worker reads nothing (its job is on its command line)."""
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=stderr, text=True, bufsize=1, env=env, cwd=cwd)
        worker = Worker(len(self.workers), proc, prefix)
        self.workers.append(worker)
        threading.Thread(target=worker._read, args=(self.events,), daemon=True).start()
        return worker

    def next_event(self, timeout: float | None = None) -> Event | None:
        """The next event from any worker, or None after `timeout` seconds of silence. An
        exit event marks the worker not alive and reaps its process first."""
        try:
            event = self.events.get(timeout=timeout)
        except queue.Empty:
            return None
        worker, kind, _ = event
        if kind == "exit":
            worker.alive = False
            worker.proc.wait()
        return event

    def alive(self) -> list[Worker]:
        return [w for w in self.workers if w.alive]

    def stop(self, timeout: float = 30.0) -> None:
        """EOF to every live worker, a wait of up to `timeout` s each, then kill."""
        for w in self.workers:
            if w.proc.poll() is None:
                try:
                    w.close_stdin()
                    w.proc.wait(timeout=timeout)
                except (OSError, subprocess.TimeoutExpired):
                    w.proc.kill()
                    w.proc.wait()

    def terminate(self) -> None:
        for w in self.workers:
            if w.proc.poll() is None:
                w.proc.terminate()
