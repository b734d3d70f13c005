"""Background jobs in a worker *process* (multiprocessing, spawn context; never threads).

    job = start("map", {"vertices": V, "triangles": T, "options": {...}})
    stage, fraction, done, payload = job.poll()    # non-blocking; call from a modal timer
    job.cancel()                                   # terminates the worker

`payload` is None while running, the result (core objects rebuilt in this process) when done,
or a `JobError` when the worker failed. Plain Python: no bpy, testable without a window.

The child runs `worker.py` through `runpy.run_path` (a stdlib function, so the spawn pickler
can name it) and loads the core from its folder by file location. This works the same for the
repository checkout, the test package and an installed extension (`bl_ext.<repo>.domain_mapper`),
whose package cannot be imported by a fresh interpreter.
"""
import multiprocessing as mp
import os
import queue as _queue
import runpy
import time

from . import worker

_HERE = os.path.dirname(os.path.abspath(__file__))
WORKER_FILE = os.path.join(_HERE, "worker.py")
CORE_DIR = os.path.join(os.path.dirname(_HERE), "core")


class JobError(Exception):
    """The worker raised `kind` with `message`; `trace` is its traceback text."""

    def __init__(self, kind, message, trace=""):
        super().__init__(message)
        self.kind, self.message, self.trace = kind, message, trace

    def __str__(self):
        return self.message


class Job:
    def __init__(self, fn_name, args, core_module=None):
        self.fn_name = fn_name
        self.stage, self.fraction = "starting", 0.0
        self.done, self.result, self.error = False, None, None
        self.cancelled = False
        self.started = time.perf_counter()
        self._core = core_module
        ctx = mp.get_context("spawn")
        self._queue = ctx.Queue()
        job = {"fn_name": fn_name, "args": args, "queue": self._queue, "core_dir": CORE_DIR}
        self._proc = ctx.Process(target=runpy.run_path, args=(WORKER_FILE,),
                                 kwargs={"init_globals": {"_DM_JOB": job}, "run_name": "__dm_worker__"},
                                 daemon=True, name=f"domain_mapper:{fn_name}")
        self._proc.start()

    @property
    def elapsed(self):
        return time.perf_counter() - self.started

    def poll(self):
        """Drain the worker's messages. Returns (stage, fraction, done, payload)."""
        if self.done:
            return self.stage, self.fraction, True, self.error or self.result
        while True:
            try:
                msg = self._queue.get_nowait()
            except _queue.Empty:
                break
            except (EOFError, OSError):
                break
            if msg[0] == "progress":
                self.stage = msg[1] or self.stage
                if msg[2] is not None:
                    self.fraction = max(0.0, min(1.0, float(msg[2])))
            elif msg[0] == "done":
                self._finish(result=self._unpack(msg[1]))
                break
            elif msg[0] == "error":
                self._finish(error=JobError(msg[1], msg[2], msg[3]))
                break
        if not self.done and not self._proc.is_alive():
            # the child may have put its last message just before exiting
            try:
                msg = self._queue.get(timeout=0.5)
                if msg[0] == "done":
                    self._finish(result=self._unpack(msg[1]))
                elif msg[0] == "error":
                    self._finish(error=JobError(msg[1], msg[2], msg[3]))
            except _queue.Empty:
                pass
            if not self.done:
                self._finish(error=JobError(
                    "WorkerDied", f"the worker process ended unexpectedly (exit code {self._proc.exitcode})"))
        return self.stage, self.fraction, self.done, self.error or self.result

    def _unpack(self, data):
        if self._core is None:
            return data
        return worker.unpack(data, self._core)

    def _finish(self, result=None, error=None):
        self.done, self.result, self.error = True, result, error
        if error is None:
            self.stage, self.fraction = "done", 1.0
        self._proc.join(timeout=2.0)
        if self._proc.is_alive():
            self._proc.terminate()
        self._close()

    def _close(self):
        try:
            self._queue.close()
            self._queue.join_thread()
        except Exception:
            pass

    def wait(self, timeout=None, interval=0.05):
        """Poll until done (or timeout seconds); returns poll()'s tuple."""
        t0 = time.perf_counter()
        while True:
            st = self.poll()
            if st[2] or (timeout is not None and time.perf_counter() - t0 > timeout):
                return st
            time.sleep(interval)

    def cancel(self):
        """End the worker now. Nothing it computed is used."""
        if self.done:
            return
        self.cancelled = True
        if self._proc.is_alive():
            self._proc.terminate()
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5.0)
        self.done, self.error = True, JobError("Cancelled", "cancelled by the user")
        self.stage = "cancelled"
        self._close()

    @property
    def alive(self):
        return self._proc.is_alive()

    @property
    def pid(self):
        return self._proc.pid


def start(fn_name, args, core_module=None):
    """Start job `fn_name` (see worker.compute) in a spawned process; returns a Job.
    With `core_module`, results are rebuilt as that module's classes."""
    return Job(fn_name, args, core_module)
