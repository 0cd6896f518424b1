"""Registration runs of the bundled recording, made once per test session and shared by
the inspection tests (test_inspect, test_report, test_map_accuracy, test_notebook): each
takes ~5 s."""
from __future__ import annotations

import atexit
import shutil
import tempfile
import time
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "data" / "demo"
_WORK = Path(tempfile.mkdtemp(prefix="tofmap-test-runs-"))
atexit.register(shutil.rmtree, _WORK, ignore_errors=True)


@cache
def demo_run(method: int = 4) -> Path:
    """A run folder of data/demo by ``method`` (``tofmap.register``; the TSDF mesh for method 4 only,
    as examples/inspect.ipynb makes them), evaluated against the ground truth and scene.ply
    (evaluation.json with ``map``). Treat it as read-only: tests that change a run copy it first."""
    from tofmap.evaluation.run import evaluate_against_recording
    from tofmap.read.recording import open_recording
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.config import RunConfig
    from tofmap.pipeline import register
    from tofmap.mapping.build import MapConfig

    started = time.perf_counter()
    out = _WORK / f"method{method}"
    rec = open_recording(DEMO)
    config = RunConfig(registration=RegistrationConfig(method=method),
                       map=MapConfig(mesh="tsdf" if method == 4 else "none"))
    register(rec, config, started=started).write(out)
    evaluate_against_recording(out, rec, plot=False)  # scene.ply found in the recording
    return out


def copy_run(src: Path, dst: Path) -> Path:
    """A writable copy of a run folder."""
    shutil.copytree(src, dst)
    return dst
