"""Where a frame's time goes in ``tofmap register`` (method 4 by default), per aligner.

    python benchmarks/profile_register.py REC [--aligner small-gicp --aligner open3d] [--method 4]

For each aligner, in this order and in fresh subprocesses (so that each run's times are its own):

* the frame-preparation worker's share, measured alone: every frame read (and decoded) and
  prepared (range/confidence filter, flying pixels, KNN denoising, normals, the voxel cloud,
  ICP's source subsample) one after the other in one process, ms a frame;
* the main process of a whole ``tofmap.register`` + ``Run.write`` (what ``tofmap register``
  runs; ``MapConfig(mesh="none")`` as the registration benchmark), its wall time split by
  timing wrappers: the aligner's fit (``align`` without ``fuse``), the fusion (``fuse``), the
  local map (``add`` and making its ``target``), segment stitching, TSDF integration,
  waiting for the next prepared frame, the navigation, the export (``Run.write``) and the
  rest (the methods' own work, frames.csv rows, progress), ms a frame, with frames/s end to
  end.

The worker runs beside the main process on the second core, so the main process's share
(without the waiting) is what bounds frames/s once the worker keeps up. Times are one run
each on this machine; compare the aligners within one invocation.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path


def _timed(owner, name: str, key: str, totals: dict) -> None:
    """Wrap ``owner.name`` to add its wall time (s) to ``totals[key]``."""
    real = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return real(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - t0

    setattr(owner, name, wrapper)


def worker_share(rec_path: str) -> dict:
    """Reading and preparing every frame in this process: ms a frame each."""
    from tofmap.frames.prepare import prepare_frame
    from tofmap.read.recording import open_recording
    from tofmap.registration.methods import RegistrationConfig

    rec, cfg = open_recording(rec_path), RegistrationConfig().frames
    read = prep = 0.0
    for i in range(len(rec.frames)):
        t0 = time.perf_counter()
        frame = rec.frames[i]
        t1 = time.perf_counter()
        prepare_frame(frame, cfg)
        prep += time.perf_counter() - t1
        read += t1 - t0
    n = len(rec.frames)
    return {"frames": n, "read_ms": 1e3 * read / n, "prepare_ms": 1e3 * prep / n}


def main_share(rec_path: str, aligner: str, method: int) -> dict:
    """One whole register run with timing wrappers: ms a frame of each part (the wall time
    from opening the recording to the files written, as ``summary.json``'s frames/s)."""
    from tofmap.config import RunConfig
    from tofmap.frames import prefetch
    from tofmap.mapping import mesh
    from tofmap.mapping.build import MapConfig
    from tofmap.pipeline import Run, register
    from tofmap.read.recording import open_recording
    from tofmap.registration import gicp, icp, registrar
    from tofmap.registration.methods import RegistrationConfig

    totals: dict[str, float] = defaultdict(float)
    for module in (gicp, icp):
        _timed(module, "fuse", "fusion", totals)
    _timed(gicp.SmallGicp, "align", "aligner", totals)
    _timed(icp.Open3dPointToPlane, "align", "aligner", totals)
    for local_map in (gicp.TreeLocalMap, icp.MergedLocalMap):
        _timed(local_map, "add", "local map", totals)
        _timed(local_map, "target", "local map", totals)
    _timed(registrar, "stitch_correction", "stitching", totals)
    _timed(mesh.TsdfMesher, "integrate", "TSDF integration", totals)
    _timed(prefetch.PreparedFrames, "_receive", "waiting for frames", totals)
    _timed(Run, "write", "export", totals)

    started = time.perf_counter()
    rec = open_recording(rec_path)
    config = RunConfig(registration=RegistrationConfig(method=method, aligner=aligner), map=MapConfig(mesh="none"))
    out = Path(sys.argv[-1])
    run = register(rec, config, nav_folder=out, started=started)
    summary = run.write(out)
    n = summary["frames"]
    totals["aligner"] -= totals["fusion"]  # the fit alone
    wall = time.perf_counter() - started
    totals["navigation"] = summary["timings_s"].get("navigation", 0.0)
    totals["rest"] = wall - sum(totals.values())
    return {"frames": n, "frames_per_second": n / wall, "wall_s": wall,
            **{f"{k}_ms": 1e3 * v / n for k, v in totals.items()}}


def _child(kind: str, rec: str, aligner: str, method: int, out: str) -> dict:
    code = ("import json, sys; sys.path.insert(0, %r); import profile_register as p; "
            "print(json.dumps(p.%s))") % (str(Path(__file__).parent),
                                          f"worker_share({rec!r})" if kind == "worker"
                                          else f"main_share({rec!r}, {aligner!r}, {method})")
    done = subprocess.run([sys.executable, "-c", code, out], capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rec")
    ap.add_argument("--aligner", action="append", choices=("small-gicp", "open3d"), default=None)
    ap.add_argument("--method", type=int, default=4)
    ap.add_argument("--work", type=Path, default=Path("/tmp/tofmap_profile"))
    args = ap.parse_args(argv)
    aligners = args.aligner or ["open3d", "small-gicp"]
    worker = _child("worker", args.rec, "", 0, str(args.work / "worker"))
    print(f"{args.rec}: {worker['frames']} frames; the worker alone: read {worker['read_ms']:.1f} ms, "
          f"prepare {worker['prepare_ms']:.1f} ms a frame")
    rows = {a: _child("main", args.rec, a, args.method, str(args.work / a)) for a in aligners}
    parts = [k for k in next(iter(rows.values())) if k.endswith("_ms")]
    print(f"{'main process, ms a frame':<28}" + "".join(f"{a:>14}" for a in aligners))
    for part in parts:
        print(f"{part[:-3]:<28}" + "".join(f"{rows[a].get(part, 0.0):>14.2f}" for a in aligners))
    print(f"{'frames/s end to end':<28}" + "".join(f"{rows[a]['frames_per_second']:>14.1f}" for a in aligners))
    return 0


if __name__ == "__main__":
    sys.exit(main())
