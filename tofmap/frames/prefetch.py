"""Frames read and prepared ahead of registration, in a worker process.

open3d holds Python's GIL, so in a worker thread the preparation and the registration
take turns more than they overlap (on the simulated 900-frame hallway a thread hid 6 s
of the 15 s that preparation takes). Long recordings are therefore prepared in a child
process (``python -m tofmap.frames.prefetch``: a plain subprocess, so that a user's
script needs no ``if __name__ == "__main__"`` guard, as multiprocessing's spawn would),
which gets the pickled frame source and configuration, then frame indices on its stdin,
and returns each prepared frame, pickled, on a pipe of its own (open3d prints to stdout).
The worker runs in a session (process group) of its own, so a terminal's Ctrl-C (SIGINT
to the foreground process group) reaches the caller only: its KeyboardInterrupt, at any
point of start-up or use, terminates and reaps the worker and goes on up unchanged.
Short recordings, and frame sources that cannot be pickled or hold their frames in
memory (a memory-mapped stack), use a worker thread.
"""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import numpy as np

try:
    import fcntl
except ImportError:  # not a Unix: the pipes keep their size
    fcntl = None

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame, prepare_frame


#: the largest peak resident memory (MB) of the worker processes this process has closed
_worker_peak_mb = 0.0


def vm_hwm_mb(pid: int | str = "self") -> float:
    """Peak resident memory (MB) of a live process, Linux's VmHWM (fresh at exec); 0 where
    /proc does not tell."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def worker_peak_rss_mb() -> float:
    """The largest peak resident memory (MB) of the frame-preparation worker processes
    this process has closed so far (read from /proc before each exits: a child's
    ``ru_maxrss`` would include its parent's memory at the fork)."""
    return _worker_peak_mb


#: the size asked of the worker's pipes (bytes): Linux's default limit for unprivileged processes
PIPE_BYTES = 2 ** 20


def _widen_pipe(fd: int) -> None:
    """Let the pipe ``fd`` hold up to ``PIPE_BYTES`` (Linux; elsewhere, or past the system's
    limit, it keeps its size): a prepared frame (~0.7 MB at 224 × 171) then passes in one
    write instead of 64 KB at a time, each a switch between the two processes."""
    try:
        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
    except (AttributeError, OSError):
        pass


def _job_for_worker(frames, frame_cfg: FramePrepConfig, max_bytes: int) -> bytes | None:
    """The pickled (frame source, configuration) for a worker process; None where the
    source cannot be pickled or is larger than ``max_bytes`` (its arrays are counted
    before pickling, which would read a memory map whole)."""
    held = frames.held_bytes() if hasattr(frames, "held_bytes") else \
        sum(v.nbytes for v in getattr(frames, "__dict__", {}).values() if isinstance(v, np.ndarray))
    if held > max_bytes:
        return None
    try:
        job = pickle.dumps((frames, frame_cfg))
    except (pickle.PicklingError, TypeError, AttributeError):
        return None
    return job if len(job) <= max_bytes else None


class PreparedFrames:
    """The prepared frames of ``frames`` (a frame source: ``len`` and ``[i]``), in order,
    ``ahead`` frames in advance of the caller, who iterates once. The worker starts on
    construction: make this before other work it can overlap (a worker process takes
    ~2 s to start). Use as a context manager; ``in_process`` tells which worker it is."""

    #: frame sources with at least this many frames go to a worker process
    process_min_frames = 200
    #: ... unless they hold more array data than this (bytes; e.g. a memory-mapped stack,
    #: which pickling would copy whole): those use the thread
    process_max_source_bytes = 8 * 2 ** 20

    def __init__(self, frames, frame_cfg: FramePrepConfig, ahead: int = 3, indices: list[int] | None = None):
        """``indices``: the frames to prepare, in this order (default: all)."""
        self.frames, self.frame_cfg = frames, frame_cfg
        self.order = list(range(len(frames))) if indices is None else [int(i) for i in indices]
        self.n = len(self.order)
        self.proc: subprocess.Popen | None = None
        self.results = None                  # the worker process's result pipe (a file)
        self.pool: ThreadPoolExecutor | None = None
        self.pending: deque = deque()        # frame indices (process) or futures (thread)
        self._job_writer: threading.Thread | None = None
        self._job_error: BaseException | None = None
        try:
            self._start(self.order[:ahead])
        except BaseException:                # an interrupt or error half-way: no worker is left behind
            self.close(terminate=True)
            raise
        self.in_process = self.proc is not None
        self.next = len(self.pending)

    def _start(self, first: list[int]) -> None:
        """Start the worker process (or thread) and ask for the ``first`` frames."""
        if self.n >= self.process_min_frames:
            job = _job_for_worker(self.frames, self.frame_cfg, self.process_max_source_bytes)
            if job is not None:
                self._start_process(job + b"".join(pickle.dumps(i) for i in first))
        if self.proc is None:
            self.pool = ThreadPoolExecutor(max_workers=1)
            for i in first:
                self._request(i)
        else:
            self.pending.extend(first)

    def _start_process(self, job: bytes) -> None:
        read_fd, write_fd = os.pipe()
        self.results = os.fdopen(read_fd, "rb")
        env = dict(os.environ)
        package_root = str(Path(__file__).resolve().parents[2])  # where this tofmap is imported from
        env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
        try:
            _widen_pipe(write_fd)
            # a session of its own: the terminal's SIGINT to the caller's process group passes it by
            self.proc = subprocess.Popen([sys.executable, "-m", "tofmap.frames.prefetch", str(write_fd)],
                                         stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, pass_fds=(write_fd,),
                                         env=env, start_new_session=True)
        except OSError:
            self.results.close()
            self.results = None
            return
        finally:
            os.close(write_fd)
        _widen_pipe(self.proc.stdin.fileno())
        # the job and the first requests, from a thread: one larger than the pipe would
        # otherwise hold the caller until the worker has started (~2 s) and read it
        writer = threading.Thread(target=self._write_job, args=(job,), daemon=True)
        writer.start()
        self._job_writer = writer            # once started: ``close`` joins it

    def _write_job(self, job: bytes) -> None:
        try:
            self.proc.stdin.write(job)
            self.proc.stdin.flush()
        except BrokenPipeError:              # the worker stopped: ``_receive`` reports it
            pass
        except BaseException as exc:         # raised in the caller's thread by ``_wait_for_job``
            self._job_error = exc

    def _wait_for_job(self) -> None:
        if self._job_writer is not None:
            self._job_writer.join()
            self._job_writer = None
            if self._job_error is not None:
                raise self._job_error

    def _request(self, i: int) -> None:
        if self.proc is not None:
            self._wait_for_job()                 # requests follow the job on the worker's stdin
            try:
                pickle.dump(i, self.proc.stdin)
                self.proc.stdin.flush()
            except BrokenPipeError:              # the worker stopped: ``_receive`` reports it
                pass
            self.pending.append(i)
        else:
            self.pending.append(self.pool.submit(prepare_frame, self.frames[i], self.frame_cfg))

    def _receive(self) -> PreparedFrame:
        item = self.pending.popleft()
        if self.proc is None:
            return item.result()
        self._wait_for_job()                     # its error, if any, before waiting on a result
        try:
            status, value = pickle.load(self.results)
        except EOFError:
            raise RuntimeError(f"the frame-preparation worker stopped (exit code {self.proc.wait()}) "
                               f"before frame {item}") from None
        if status == "error":
            raise value
        return value

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[PreparedFrame]:
        while self.pending:
            if self.next < self.n:
                self._request(self.order[self.next])
                self.next += 1
            yield self._receive()

    def __enter__(self) -> "PreparedFrames":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(terminate=exc_type is not None)

    def close(self, terminate: bool = False) -> None:
        """Stop the worker (frames not yet taken are dropped) and reap it. ``terminate``
        (an interrupt or error is on its way up): at once, without waiting for the job to
        be read or the frame in hand to be prepared, and without raising the job's error."""
        global _worker_peak_mb
        if self.proc is not None:
            _worker_peak_mb = max(_worker_peak_mb, vm_hwm_mb(self.proc.pid))
            if terminate:
                self.proc.terminate()     # the job writer, if still writing, gets a broken pipe
                if self._job_writer is not None:
                    self._job_writer.join()
                    self._job_writer = None
            else:
                self._wait_for_job()
            self.results.close()          # a worker blocked writing a result gets a broken pipe
            try:
                self.proc.stdin.close()   # end of requests: the worker exits
            except BrokenPipeError:
                pass
            self.proc.wait()
            self.proc = None
        elif self.results is not None:    # interrupted before the worker process started
            self.results.close()
        elif self.pool is not None:
            for f in self.pending:
                f.cancel()
            self.pool.shutdown(wait=True)
            self.pool = None
        self.pending.clear()


def _serve(result_fd: int) -> None:
    """The worker: the frame source and configuration, then frame indices, from stdin;
    ("ok", PreparedFrame) or ("error", exception) for each, to ``result_fd``."""
    requests, out = sys.stdin.buffer, os.fdopen(result_fd, "wb")
    try:
        frames, frame_cfg = pickle.load(requests)
    except EOFError:          # the caller stopped before it sent the job
        return
    while True:
        try:
            i = pickle.load(requests)
        except EOFError:
            return
        try:
            item = ("ok", prepare_frame(frames[i], frame_cfg))
        except Exception as exc:  # handed to the caller, raised there
            try:
                pickle.dumps(exc)
                item = ("error", exc)
            except Exception:
                item = ("error", RuntimeError(f"frame {i}: {exc!r}"))
        try:
            pickle.dump(item, out)
            out.flush()
        except BrokenPipeError:
            return


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
