"""Planar scan matching benchmark: PSM, lines and ICP, all measured in one run.

    python benchmarks/scan2d.py [LOG ...] [--markdown] [--seeds N] [--prior SIGMA_XY_M,SIGMA_YAW_DEG]

1. The PSM study's three test poses (x, y, ψ) = (45 cm, 60 cm, 45°), (−60 cm, −25 cm, −90°),
   (−65 cm, 60 cm, 0°) in the simulated lab room (``tofmap.sim.scan2d``, Hokuyo-like:
   270°, 0.25°, σ = 1 cm), the reference scan at the room's origin, ``--seeds`` noise
   draws per pose (default 5). Each matcher from the zero initial guess, without and
   with the coarse initial search. Reported: the worst translation (cm) and rotation
   (deg) error over the draws, mean iterations, median wall and CPU time per pair (ms),
   and the median over draws of the least of 5 repeated runs (ms).
   Targets: < 1 cm, < 0.3°, < 5 ms.
2. The simulated closed triangle (3 m sides, 0.5 m/s, 60 °/s turns, 40 Hz, 961 scans):
   key-scan odometry (``tofmap.scan2d.pipeline``, constant-position guess, no coarse
   search, no loop closure), the return error (dx, dy, dψ) per noise seed (0, 1, 2).
   Target: < 3 cm and < 1°.
3. CARMEN logs (default: ``../shared/data/carmen`` Intel and ACES, skipped with a
   reason if absent; or the logs given): each scan matched against its predecessor;
   RPE of the consecutive-scan motion against the logged (corrected) poses: RMSE and
   median translation (cm), RMSE rotation (deg), the share of pairs off by more than
   20 cm or 5° ("fail"), median wall time per pair (ms). Without a prior (coarse
   search on), with the noisy odometry prior (``--prior``, default σ = 10 cm per
   axis and 5° per step, seed 0; coarse search off) and, for logs with odometry
   messages, with the log's own ODOM motion as the prior (coarse search off).

Times: wall clock per pair (``Match.time_s``) and the process's CPU time per pair
(``time.process_time``, less disturbed when other jobs share the cores), both from
this run; docs/scan2d.md says which machine and load.
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tofmap.scan2d.evaluate import consecutive_errors, end_error  # noqa: E402
from tofmap.scan2d.pipeline import (MATCHERS, OdometryConfig, matcher_function, noisy_priors,  # noqa: E402
                                    odometry_priors, run_odometry)
from tofmap.scan2d.read import read_scans  # noqa: E402
from tofmap.scan2d.read.log import ScanLog  # noqa: E402
from tofmap.scan2d.scan import compose, relative  # noqa: E402
from tofmap.sim.scan2d import simulate_scan, simulate_sequence, triangle_path  # noqa: E402

STUDY_POSES = [(0.45, 0.60, math.radians(45.0)), (-0.60, -0.25, math.radians(-90.0)), (-0.65, 0.60, 0.0)]
CARMEN = ROOT.parent.parent / "shared" / "data" / "carmen"
if not CARMEN.exists():
    CARMEN = ROOT.parent / "shared" / "data" / "carmen"
DEFAULT_LOGS = [CARMEN / "intel-corrected.log.gz", CARMEN / "aces-corrected.log.gz"]


def table(header: list[str], rows: list[list], markdown: bool) -> str:
    cells = [[str(c) for c in r] for r in rows]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
        return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in cells])
    widths = [max(len(h), *(len(r[k]) for r in cells)) for k, h in enumerate(header)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*header)] + [fmt.format(*r) for r in cells])


def study_poses(seeds: int, markdown: bool) -> str:
    rows = []
    for k, rel in enumerate(STUDY_POSES):
        pairs = []
        for seed in range(seeds):
            rng = np.random.default_rng([k, seed])
            pairs.append((simulate_scan((0.0, 0.0, 0.0), rng=rng), simulate_scan(compose((0, 0, 0), rel), rng=rng)))
        for name in MATCHERS:
            for coarse in (False, True):
                match = matcher_function(name, coarse)
                dt, dr, it, ms, cpu, best = [], [], [], [], [], []
                for ref, cur in pairs:
                    c0 = time.process_time()
                    m = match(ref, cur, np.zeros(3))
                    cpu.append((time.process_time() - c0) * 1e3)
                    # the least of 5 repeats: the figure least disturbed by other jobs (as timeit)
                    best.append(min([m.time_s] + [match(ref, cur, np.zeros(3)).time_s for _ in range(4)]) * 1e3)
                    e = relative(rel, m.pose)
                    dt.append(math.hypot(e[0], e[1]))
                    dr.append(abs(math.degrees(e[2])))
                    it.append(m.iterations)
                    ms.append(m.time_s * 1e3)
                ok = max(dt) < 0.01 and max(dr) < 0.3
                rows.append([f"({rel[0] * 100:.0f} cm, {rel[1] * 100:.0f} cm, {math.degrees(rel[2]):.0f}°)", name,
                             "on" if coarse else "off", f"{max(dt) * 100:.2f}", f"{max(dr):.3f}", f"{np.mean(it):.1f}",
                             f"{np.median(ms):.1f}", f"{np.median(cpu):.1f}", f"{np.median(best):.1f}",
                             "yes" if ok else "no"])
    return table(["pose (x, y, ψ)", "matcher", "coarse", "worst err cm", "worst err °", "iterations", "ms/pair",
                  "CPU ms/pair", "best-of-5 ms", "< 1 cm & < 0.3°"], rows, markdown)


def triangle(markdown: bool) -> str:
    t, p = triangle_path()
    rows = []
    logs = {seed: ScanLog(Path("triangle"), "sim", simulate_sequence(t, p, seed=seed), pose_source="ground truth")
            for seed in (0, 1, 2)}
    for name in MATCHERS:
        for seed, log in logs.items():
            r = run_odometry(log, OdometryConfig(matcher=name, coarse="off"))
            e = end_error(r.poses, p)
            ms = np.median([m.time_s for m in r.matches[1:]]) * 1e3
            ok = math.hypot(e[0], e[1]) < 0.03 and abs(math.degrees(e[2])) < 1.0
            rows.append([name, seed, f"{e[0] * 100:.2f}", f"{e[1] * 100:.2f}", f"{math.degrees(e[2]):.2f}",
                         int(r.is_key.sum()), f"{ms:.1f}", "yes" if ok else "no"])
    return table(["matcher", "seed", "dx cm", "dy cm", "dψ °", "key scans", "ms/pair", "< 3 cm & < 1°"], rows,
                 markdown)


def carmen(logs: list[Path], prior: tuple[float, float], markdown: bool) -> str:
    rows = []
    for path in logs:
        if not path.exists():
            rows.append([path.name, "–", "–", "skipped: not present", "", "", "", "", "", ""])
            continue
        log = read_scans(path)
        ref = np.array([s.pose for s in log.scans])
        labels = {"none": "none (coarse)", "noise": f"σ {prior[0] * 100:g} cm, {math.degrees(prior[1]):g}°",
                  "odom": "the log's ODOM"}
        for name in MATCHERS:
            for kind in ("none", "noise", "odom") if log.odometry is not None else ("none", "noise"):
                cfg = OdometryConfig(matcher=name, keyscan=False, odom_noise=prior if kind == "noise" else None,
                                     odom_prior=kind == "odom", coarse="auto", seed=0)
                started, c0 = time.perf_counter(), time.process_time()
                r = run_odometry(log, cfg)
                wall, cpu = time.perf_counter() - started, time.process_time() - c0
                et, er = consecutive_errors(r.poses, ref)
                fail = np.mean((et > 0.2) | (er > math.radians(5.0)))
                ms = np.median([m.time_s for m in r.matches[1:]]) * 1e3
                rows.append([path.name.split("-")[0], name, labels[kind], f"{np.sqrt(np.mean(et ** 2)) * 100:.1f}",
                             f"{np.median(et) * 100:.1f}", f"{math.degrees(np.sqrt(np.mean(er ** 2))):.2f}",
                             f"{fail * 100:.1f} %", f"{ms:.1f}", f"{cpu / (len(log) - 1) * 1e3:.1f}", f"{wall:.0f}"])
        steps = np.array([relative(ref[k - 1], ref[k]) for k in range(1, len(ref))])
        alone = {"noise": noisy_priors(log, prior, 0)}
        if log.odometry is not None:
            alone["odom"] = odometry_priors(log)[0]
        for kind, priors in alone.items():
            noise = np.array([relative(s, q) for s, q in zip(steps, priors[1:])])
            e_prior = np.hypot(noise[:, 0], noise[:, 1])
            rows.append([path.name.split("-")[0], "(the prior alone)", labels[kind],
                         f"{np.sqrt(np.mean(e_prior ** 2)) * 100:.1f}", f"{np.median(e_prior) * 100:.1f}",
                         f"{math.degrees(np.sqrt(np.mean(noise[:, 2] ** 2))):.2f}",
                         f"{np.mean((e_prior > 0.2) | (np.abs(noise[:, 2]) > math.radians(5.0))) * 100:.1f} %",
                         "", "", ""])
    return table(["log", "matcher", "prior", "RPE RMSE cm", "RPE median cm", "RPE RMSE °", "fail", "ms/pair",
                  "CPU ms/pair", "run s"], rows, markdown)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("logs", nargs="*", type=Path, help="CARMEN (or text) logs with poses instead of Intel and ACES")
    ap.add_argument("--markdown", action="store_true", help="print the tables as Markdown")
    ap.add_argument("--seeds", type=int, default=5, help="noise draws per study pose (default 5)")
    ap.add_argument("--prior", default="0.1,5", help="odometry prior σ: metres per axis, degrees (default 0.1,5)")
    ap.add_argument("--skip", default="", help="comma-separated sections to skip: poses,triangle,carmen")
    args = ap.parse_args()
    sxy, syaw = (float(v) for v in args.prior.split(","))
    skip = set(filter(None, args.skip.split(",")))
    started = time.perf_counter()
    if "poses" not in skip:
        print("## Study test poses (simulated lab room, reference at the origin, zero initial guess)\n")
        print(study_poses(args.seeds, args.markdown) + "\n")
    if "triangle" not in skip:
        print("## Closed triangle (simulated, 40 Hz, key-scan odometry, no loop closure): return error\n")
        print(triangle(args.markdown) + "\n")
    if "carmen" not in skip:
        print("## CARMEN logs: consecutive-scan RPE against the corrected poses\n")
        print(carmen(args.logs or DEFAULT_LOGS, (sxy, math.radians(syaw)), args.markdown) + "\n")
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
