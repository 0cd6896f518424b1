"""Frames prepared ahead in a worker process or thread (tofmap.frames.prefetch)."""
from __future__ import annotations

import pickle
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from tofmap.errors import TofmapError
from tofmap.frames import prefetch
from tofmap.frames.prefetch import PIPE_BYTES, PreparedFrames, vm_hwm_mb, worker_peak_rss_mb
from tofmap.frames.prepare import FramePrepConfig, prepare_frame
from tofmap.read.recording import open_recording
from tofmap.sim import simulate


@pytest.fixture(scope="module")
def rec_path(tmp_path_factory):
    return simulate("workspace", tmp_path_factory.mktemp("prefetch") / "ws", seed=3, frames=12, still_s=1.0)


def _pipe_max_bytes() -> int:
    """Linux's limit on a pipe's size for unprivileged processes (0 where unknown)."""
    try:
        return int(Path("/proc/sys/fs/pipe-max-size").read_text())
    except (OSError, ValueError):
        return 0


def same_frame(a, b) -> None:
    assert (a.index, a.t, a.organised, a.removed) == (b.index, b.t, b.organised, b.removed)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(np.asarray(a.cloud.points), np.asarray(b.cloud.points))
    np.testing.assert_array_equal(np.asarray(a.cloud.normals), np.asarray(b.cloud.normals))
    np.testing.assert_array_equal(np.asarray(a.source.points), np.asarray(b.source.points))


def test_prepared_frame_pickles_with_its_clouds(rec_path):
    frame = prepare_frame(open_recording(rec_path).frames[4], FramePrepConfig())
    same_frame(pickle.loads(pickle.dumps(frame)), frame)


@pytest.mark.parametrize("min_frames, in_process", [(1, True), (10 ** 6, False)])
def test_worker_process_and_thread_give_the_frames_in_order(rec_path, monkeypatch, min_frames, in_process):
    monkeypatch.setattr(PreparedFrames, "process_min_frames", min_frames)
    frames, cfg = open_recording(rec_path).frames, FramePrepConfig()
    with PreparedFrames(frames, cfg, ahead=2) as prepared:
        assert prepared.in_process is in_process
        fcntl = pytest.importorskip("fcntl") if in_process else None
        if in_process and hasattr(fcntl, "F_GETPIPE_SZ") and _pipe_max_bytes() >= PIPE_BYTES:
            # a prepared frame passes in one write (Linux lets a pipe hold up to pipe-max-size)
            assert fcntl.fcntl(prepared.results.fileno(), fcntl.F_GETPIPE_SZ) >= PIPE_BYTES
            assert fcntl.fcntl(prepared.proc.stdin.fileno(), fcntl.F_GETPIPE_SZ) >= PIPE_BYTES
        got = list(prepared)
    assert len(got) == len(frames)
    for i, frame in enumerate(got):
        same_frame(frame, prepare_frame(frames[i], cfg))
    if in_process:  # its own peak, read before it exited: a Python with numpy and open3d, not its parent's
        assert 100 < worker_peak_rss_mb() < vm_hwm_mb()


def test_a_bad_frame_in_the_worker_process_names_its_file(rec_path, tmp_path, monkeypatch):
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    bad = tmp_path / "ws"
    shutil.copytree(rec_path, bad)
    victim = sorted((bad / "frames").glob("*.npz"))[5]
    victim.write_bytes(b"not an npz file")
    frames = open_recording(bad).frames
    with PreparedFrames(frames, FramePrepConfig()) as prepared:
        assert prepared.in_process
        with pytest.raises(TofmapError, match=victim.name):
            list(prepared)


def test_leaving_early_stops_the_worker(rec_path, monkeypatch):
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    prepared = PreparedFrames(open_recording(rec_path).frames, FramePrepConfig(), ahead=4)
    proc = prepared.proc
    assert next(iter(prepared)).index == 0
    prepared.close()
    assert proc.poll() is not None


def test_a_frame_source_holding_its_arrays_stays_in_a_thread(rec_path, tmp_path, monkeypatch):
    from tofmap.read.frames_stack import NpyStackFrames, write_npy_stack

    frames = open_recording(rec_path).frames
    xyz = np.stack([frames[i].xyz for i in range(len(frames))]).astype(np.float32)
    write_npy_stack(tmp_path / "stack", frames.timestamps, xyz)
    stack = NpyStackFrames(tmp_path / "stack")
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    monkeypatch.setattr(PreparedFrames, "process_max_source_bytes", xyz.nbytes // 2)  # the memory map would be copied
    with PreparedFrames(stack, FramePrepConfig()) as prepared:
        assert not prepared.in_process
        assert len(list(prepared)) == len(frames)
    monkeypatch.setattr(PreparedFrames, "process_max_source_bytes", 2 * xyz.nbytes)
    with PreparedFrames(stack, FramePrepConfig()) as prepared:
        assert prepared.in_process
        assert len(list(prepared)) == len(frames)


def test_a_job_larger_than_the_pipe_does_not_hold_the_caller(rec_path, monkeypatch):
    """The job goes to the worker from a thread: construction returns while the worker is
    still starting (it reads its job only after importing numpy and open3d), the frames
    come in order, and closing at once waits for the job, then stops the worker."""
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    frames, cfg = open_recording(rec_path).frames, FramePrepConfig()
    padded = open_recording(rec_path).frames
    padded.padding = b"x" * (3 * PIPE_BYTES)      # pickled with the source's other attributes
    with PreparedFrames(padded, cfg, ahead=2) as prepared:
        assert prepared.in_process and prepared._job_writer.is_alive()
        got = list(prepared)
    for i, frame in enumerate(got):
        same_frame(frame, prepare_frame(frames[i], cfg))
    prepared = PreparedFrames(padded, cfg)
    assert prepared._job_writer.is_alive()
    prepared.close()                      # waits for the job to be read, then stops the worker
    assert prepared.proc is None and prepared._job_writer is None


def test_an_error_writing_the_job_reaches_the_caller(rec_path, monkeypatch):
    """Not a broken pipe (the worker's own failure, which ``_receive`` reports): an error
    in the thread that writes the job is raised in the caller's thread."""
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    monkeypatch.setattr(PreparedFrames, "_write_job",
                        lambda self, job: setattr(self, "_job_error", OSError("disk on fire")))
    prepared = PreparedFrames(open_recording(rec_path).frames, FramePrepConfig())
    with pytest.raises(OSError, match="disk on fire"):
        list(prepared)
    prepared.proc.kill()
    prepared.close()


class _Interrupt:
    """Raise KeyboardInterrupt at the n-th call of ``wrapped`` (calls before pass through)."""

    def __init__(self, wrapped, n: int = 1):
        self.wrapped, self.n = wrapped, n

    def __call__(self, *args, **kwargs):
        self.n -= 1
        if self.n == 0:
            raise KeyboardInterrupt
        return self.wrapped(*args, **kwargs)


def _started_workers(monkeypatch) -> list:
    """The worker processes PreparedFrames starts from now on (their Popen objects)."""
    import subprocess

    started = []

    class Recorded(subprocess.Popen):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            started.append(self)

    monkeypatch.setattr(prefetch.subprocess, "Popen", Recorded)
    return started


@pytest.mark.parametrize("step", ["pickling the job", "widening the worker's stdin", "starting the job writer",
                                  "in the first frame's wait", "in the caller's loop"])
def test_an_interrupt_during_start_up_or_use_stops_and_reaps_the_worker(rec_path, monkeypatch, step):
    """KeyboardInterrupt injected at each step (no timing): it reaches the caller as it
    is, the worker process is terminated and reaped, and no helper thread is left or
    raised (the job is padded beyond the pipe, so its writer is still writing)."""
    monkeypatch.setattr(PreparedFrames, "process_min_frames", 1)
    thread_errors = []
    monkeypatch.setattr(threading, "excepthook", thread_errors.append)
    started = _started_workers(monkeypatch)
    frames = open_recording(rec_path).frames
    frames.padding = b"x" * (3 * PIPE_BYTES)
    if step == "pickling the job":
        monkeypatch.setattr(prefetch, "_job_for_worker", _Interrupt(prefetch._job_for_worker))
    elif step == "widening the worker's stdin":  # the first call widens the result pipe, the second stdin
        monkeypatch.setattr(prefetch, "_widen_pipe", _Interrupt(prefetch._widen_pipe, n=2))
    elif step == "starting the job writer":
        monkeypatch.setattr(prefetch.threading.Thread, "start", _Interrupt(threading.Thread.start, n=1))
    elif step == "in the first frame's wait":
        monkeypatch.setattr(prefetch.pickle, "load", _Interrupt(pickle.load))
    writers_before = threading.active_count()
    with pytest.raises(KeyboardInterrupt):
        with PreparedFrames(frames, FramePrepConfig()) as prepared:
            for _ in prepared:
                raise KeyboardInterrupt
    assert threading.active_count() == writers_before
    assert thread_errors == []
    assert len(started) == (0 if step == "pickling the job" else 1)
    for proc in started:
        assert proc.returncode is not None           # reaped
        assert proc.returncode != 0 or step == "in the caller's loop"


INTERRUPTED_CLI = """
import sys, time
from tofmap.frames import prefetch
from tofmap.cli import main

prefetch.PreparedFrames.process_min_frames = 1
where = sys.argv[1]
original = getattr(prefetch.PreparedFrames, where)

def reached(self, *args):
    result = original(self, *args)
    print(f"worker {self.proc.pid}", flush=True)   # the test interrupts now
    time.sleep(120)
    return result

setattr(prefetch.PreparedFrames, where, reached)
main(["register", sys.argv[2], "-o", sys.argv[3], "--method", "3", "--mesh", "none"])
"""


def _catches_sigint(pid: int) -> bool:
    """Whether process ``pid`` has a SIGINT handler (Python installs its
    KeyboardInterrupt handler early in start-up; before, SIGINT ends it silently)."""
    import signal

    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("SigCgt:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGINT - 1) & 1)
    return False


@pytest.mark.slow
@pytest.mark.parametrize("where", ["_start_process", "_receive"])
def test_ctrl_c_to_the_process_group_ends_tofmap_register_cleanly(rec_path, tmp_path, where):
    """SIGINT to the whole process group (as a terminal's Ctrl-C), sent once the worker
    process has started (``_start_process``) or given its first frame (``_receive``):
    exit code 130, no traceback from the CLI, a helper thread or the worker, and the
    worker gone."""
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-c", INTERRUPTED_CLI, where, str(rec_path), str(tmp_path / "out")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        marker = proc.stdout.readline()
        assert marker.startswith("worker "), proc.communicate(timeout=60)[1]
        worker = int(marker.split()[1])
        while not _catches_sigint(worker):     # its Python is up: a SIGINT now would raise in it
            assert proc.poll() is None and Path(f"/proc/{worker}").exists()
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    deadline = time.monotonic() + 5
    while Path(f"/proc/{worker}").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not Path(f"/proc/{worker}").exists()
