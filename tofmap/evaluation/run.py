"""Evaluate a registration output folder against ground truth (``tofmap evaluate``).

Compares camera poses T_WC: the estimate ``OUT/trajectory.tum`` (world ← camera, camera
clock) against a ground-truth TUM file of camera poses, or of body poses T_WB
(simulated recordings' ``groundtruth.tum``, navdata clock) turned into camera poses
T_WC = T_WB · T_BC. Writes ``OUT/evaluation.json`` and ``OUT/trajectory_top.png``.

``evaluate_against_recording`` takes everything from the run's recording (its ground
truth file, what that tracks, the mounting, the clock offset, scene.ply); ``evaluate_run``
takes each explicitly.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_write_text
from tofmap.runfolder import refuse_inputs, run_fingerprint
from tofmap.errors import TofmapError
from tofmap.evaluation.map_accuracy import evaluate_map, first_pose_alignment
from tofmap.evaluation.plots import plot_trajectory_top
from tofmap.evaluation.trajectory import (align_trajectory, associate, ate, ate_alignment, drift_percent,
                                          end_point_error, end_yaw_error_deg, rpe)
from tofmap.read.recording import DEFAULT_T_BODY_CAMERA, Recording, open_recording, recording_folder
from tofmap.trajectory import Trajectory, read_tum

EVALUATION_FILE = "evaluation.json"
PLOT_FILE = "trajectory_top.png"
ALIGNMENT_NAMES = {"se3": "SE(3)", "translation": "translation-only", "first": "first-pose"}


def body_to_camera(gt: Trajectory, T_body_camera) -> Trajectory:
    """``gt`` (world ← body) as world ← camera, through the mounting T_body_camera (camera → body)."""
    T = np.asarray(T_body_camera, float)
    if T.shape != (4, 4) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) \
            or not np.allclose(T[3], [0, 0, 0, 1]) or np.linalg.det(T[:3, :3]) < 0:
        raise TofmapError("T_body_camera must be a 4×4 rigid transform (camera → body)")
    return Trajectory.from_matrices(gt.t, gt.matrices() @ T)


def evaluate_run(out: str | Path, ground_truth: str | Path | Trajectory, est_name: str = "trajectory.tum",
                 gt_frame: str = "camera", T_body_camera=None, time_offset: float = 0.0, plot: bool = True,
                 mode: str = "interpolate", max_dt: float = 0.02, scene: str | Path | None = None,
                 fov_deg: tuple[float, float] = (62.0, 45.0), range_m: tuple[float, float] = (0.1, 4.0),
                 notes: list[str] | None = None, ground_truth_label: str | None = None) -> dict:
    """ATE (SE(3)-aligned), RPE (1 frame) and drift (first-pose aligned) of
    ``out/est_name`` against ``ground_truth``; writes ``out/evaluation.json`` (and
    ``out/trajectory_top.png`` if ``plot``) and returns the same dict.

    ``gt_frame``: "camera" (ground truth is world ← camera) or "body" (world ← body,
    converted with ``T_body_camera``, 4×4 camera → body; default: the conventions'
    default mounting). ``time_offset`` (s) is subtracted from the estimate's times to put
    them on the ground truth's clock (the camera clock offset, camera − navdata).
    ``mode``, ``max_dt`` (s): the association, see ``associate``. ``drift``: the
    first-pose-aligned end-point error, its % of the path, the alignment ``T_gt_est``
    (4 × 4, estimate's world → ground truth's) and, for body ground truth, the end yaw
    error (deg, ``end_yaw_error_deg``; None for camera ground truth). ``scene``: a mesh of
    the true surface (simulated recordings' scene.ply): adds ``map``, the accuracy and
    completeness of ``out/map.ply`` (``tofmap.evaluation.map_accuracy``; the camera's
    field of view ``fov_deg`` and range ``range_m`` decide what it could see). ``notes``:
    lines stored with the result (``notes``) and printed by ``format_evaluation``.
    ``ground_truth_label``: what a ground truth given as a Trajectory is, for the result."""
    out = Path(out)
    est_path = out / est_name
    est = read_tum(est_path)
    if isinstance(ground_truth, Trajectory):
        gt, gt_source = ground_truth, ground_truth_label or "(trajectory given in memory)"
    else:
        gt, gt_source = read_tum(ground_truth), str(ground_truth)
    if gt_frame not in ("camera", "body"):
        raise TofmapError(f"gt_frame must be 'camera' or 'body', got {gt_frame!r}")
    if gt_frame == "body":
        T_body_camera = DEFAULT_T_BODY_CAMERA if T_body_camera is None else T_body_camera
        gt = body_to_camera(gt, T_body_camera)

    est_m, gt_m = associate(est, gt, max_dt=max_dt, offset=-time_offset, mode=mode)
    span = (f"estimate {est.t[0]:.3f}–{est.t[-1]:.3f} s minus time offset {time_offset:g} s, "
            f"ground truth {gt_source} {gt.t[0]:.3f}–{gt.t[-1]:.3f} s")
    if len(est_m) == 0:
        raise TofmapError(f"no estimated pose matches the ground truth in time ({span}, max_dt {max_dt:g} s)",
                          path=est_path)
    if len(est_m) < 2:
        raise TofmapError(f"only {len(est_m)} estimated pose matches the ground truth in time, need 2 ({span})",
                          path=est_path)
    alignment = ate_alignment(est_m, gt_m)
    ate_d = ate(est_m, gt_m, align=alignment)
    rpe_d = rpe(est_m, gt_m, delta=1, unit="frames")
    drift = drift_percent(est_m, gt_m, align="first")
    path_length = gt_m.path_length()

    d = {
        "ate_rmse_m": ate_d["rmse"],
        "rpe_trans_rmse_m": rpe_d["translation"]["rmse"],
        "rpe_rot_rmse_deg": rpe_d["rotation"]["rmse"],
        "drift_percent": drift,
        "frames_evaluated": len(est_m),
        "frames_estimated": len(est),
        "compared": {
            "estimate": est_name, "ground_truth": gt_source,
            "poses": "world <- camera (T_WC)",
            "ground_truth_frame": gt_frame,
            "T_body_camera": None if gt_frame == "camera" else np.asarray(T_body_camera, float).tolist(),
            "time_offset_s": time_offset,
            "association": {"mode": mode, "max_dt_s": max_dt},
            "time_span_s": [float(gt_m.t[0]), float(gt_m.t[-1])],
        },
        "ate": ate_d,
        "rpe": rpe_d,
        "drift": {"alignment": "first", "end_error_m": end_point_error(est_m, gt_m, align="first"),
                  "path_length_m": path_length, "drift_percent": drift,
                  "T_gt_est": first_pose_alignment(est_m.matrices()[0], gt_m.matrices()[0]).tolist(),
                  "end_yaw_error_deg": None if gt_frame == "camera"
                  else end_yaw_error_deg(est_m, gt_m, T_body_camera)},
        "plot": None,
        "notes": list(notes or []),
        "computed_from": {"trajectory": est_name, "run_fingerprint": run_fingerprint(out, est_name)},
    }
    if scene is not None:
        d["map"] = evaluate_map(out / "map.ply", scene, est_m, gt_m, fov_deg, range_m)
    if plot:
        aligned, _ = align_trajectory(est_m, gt_m, alignment)
        how = ALIGNMENT_NAMES[alignment] + "-aligned"
        plot_trajectory_top(aligned.positions, gt_m.positions, out / PLOT_FILE,
                            f"{est_name}: ATE RMSE {ate_d['rmse']:.3f} m ({how}), {len(est_m)} poses",
                            est_label=f"estimate ({how})")
        d["plot"] = PLOT_FILE
    atomic_write_text(out / EVALUATION_FILE, json.dumps(d, indent=2) + "\n")
    return d


def ground_truth_file(rec: Recording) -> Path | None:
    """The recording's ground-truth file: ``recording.toml``'s ``[ground_truth] file``, else
    ``groundtruth.tum`` or ``groundtruth.txt`` beside it (as ``open_recording`` reads it); None
    without one."""
    folder = recording_folder(rec.path)
    name = rec.meta.get("ground_truth", {}).get("file")
    return next((folder / n for n in ([name] if name else ["groundtruth.tum", "groundtruth.txt"])
                 if (folder / n).is_file()), None)


def ground_truth_frame(gt_path: str | Path) -> str:
    """What a TUM ground truth tracks: "body" where its header (the first 5 lines' comments)
    says ``world <- body`` (tofmap's simulations), else "camera" (TUM RGB-D)."""
    try:
        with open(gt_path, encoding="utf-8", errors="replace") as f:
            head = "".join(line for _, line in zip(range(5), f) if line.startswith("#"))
    except OSError as exc:
        raise TofmapError(f"cannot read the ground truth: {exc.strerror}", path=gt_path) from None
    return "body" if "world <- body" in head else "camera"


def declared_ground_truth_frame(rec: Recording) -> str | None:
    """What ``recording.toml`` ``[ground_truth] frame`` says the ground truth tracks: "body"
    or "camera" (the word after ``world <-``, as ``"world <- body"``); None where it says
    nothing. Other text is refused, naming the file."""
    text = str(rec.meta.get("ground_truth", {}).get("frame", "")).strip()
    if not text:
        return None
    word = text.split("<-")[-1].strip().lower()
    if word not in ("body", "camera"):
        raise TofmapError(f"[ground_truth] frame {text!r}: expected \"world <- body\" or \"world <- camera\"",
                          path=recording_folder(rec.path) / "recording.toml")
    return word


def _run_summary(out: Path) -> dict | None:
    path = out / "summary.json"
    if not path.exists():
        return None
    try:
        s = json.loads(path.read_text())
        return {"recording": Path(s["recording"]), "read_options": s.get("read_options") or {},
                "time_offset_s": (s.get("config") or {}).get("time_offset_s")}
    except (ValueError, KeyError, TypeError) as exc:
        raise TofmapError(f"not a tofmap register summary ({exc})", path=path) from None


def evaluate_against_recording(out: str | Path, rec: Recording | str | Path | None = None,
                               ground_truth: str | Path | None = None, gt_frame: str = "auto",
                               time_offset: float | None = None, scene: str | Path | None = "auto",
                               plot: bool = True) -> dict:
    """``evaluate_run`` of the run folder ``out`` against its recording ``rec`` (default: the
    one ``out/summary.json`` names), everything taken from the recording unless given:

    - ``ground_truth``: ``ground_truth_file(rec)``, else the poses read with the recording (a
      bag's pose topic, an ardrone_autonomy export's OptiTrack); ``gt_frame`` "auto":
      ``declared_ground_truth_frame(rec)``, else ``ground_truth_frame`` of a file, "body" for
      poses read with the recording;
    - the mounting T_body_camera and the camera's field of view and range: ``rec.camera``;
    - ``time_offset`` (camera − ground-truth clock, s): the offset the registration used
      (``summary.json`` ``config.time_offset_s``), else the recording's known offset;
    - ``scene`` "auto": the recording's ``scene.ply`` where there is one (simulations); None: no
      map accuracy; a path: that mesh.

    Where the recording is gone, the default mounting and offset 0 s are used and said in
    the result's ``notes`` (also in evaluation.json)."""
    out = Path(out)
    if not out.is_dir():
        raise TofmapError("not a folder (expected a run's output folder from `tofmap register`)", path=out)
    if not (out / "trajectory.tum").exists():
        raise TofmapError("no trajectory.tum here: run `tofmap register` first", path=out)
    summary = _run_summary(out)
    notes = []
    if rec is None and summary is not None:
        if summary["recording"].exists():
            rec = open_recording(summary["recording"], **summary["read_options"])
        else:
            notes.append(f"the recording {summary['recording']} is not there: default camera mounting, "
                         "clock offset 0 s")
    elif rec is not None and not isinstance(rec, Recording):
        rec = open_recording(rec)
    if ground_truth is None:
        if rec is None:
            raise TofmapError("cannot tell the run's recording (no summary.json, or its recording is gone): give "
                              "the ground truth", path=out)
        ground_truth = ground_truth_file(rec) or rec.ground_truth
        if ground_truth is None:
            raise TofmapError("the run's recording has no ground truth (recording.toml [ground_truth] file, "
                              "groundtruth.tum or groundtruth.txt, a bag's pose topic, an export's OptiTrack): "
                              "give it", path=rec.path)
    if gt_frame == "auto":
        # recording.toml's word first; ground truth read from inside a recording (a bag's poses,
        # OptiTrack) tracks the body; a file says so in its header
        gt_frame = (rec is not None and declared_ground_truth_frame(rec)) or (
            "body" if isinstance(ground_truth, Trajectory) else ground_truth_frame(ground_truth))
    if time_offset is None:
        used = summary["time_offset_s"] if summary is not None else None
        time_offset = used if used is not None else (rec.camera_offset_s if rec is not None else 0.0)
    if isinstance(scene, str) and scene == "auto":
        folder = None if rec is None else recording_folder(rec.path)
        scene = folder / "scene.ply" if folder is not None and (folder / "scene.ply").exists() else None
    gt_input = None if isinstance(ground_truth, Trajectory) else ground_truth
    inputs = [None, gt_input, scene] if rec is None else [recording_folder(rec.path), gt_input, scene]
    for name in (EVALUATION_FILE, PLOT_FILE):
        refuse_inputs(out / name, inputs)
    view = {} if rec is None else {"T_body_camera": rec.camera.T_body_camera, "fov_deg": tuple(rec.camera.fov_deg),
                                   "range_m": tuple(rec.camera.range_m)}
    label = f"the poses in the recording {rec.path} ({rec.format})" if isinstance(ground_truth, Trajectory) else None
    return evaluate_run(out, ground_truth, gt_frame=gt_frame, time_offset=time_offset, plot=plot, scene=scene,
                        notes=notes, ground_truth_label=label, **view)


def format_evaluation(d: dict) -> list[str]:
    """Human-readable summary lines of an ``evaluate_run`` result."""
    a, r, dr = d["ate"], d["rpe"], d["drift"]
    assoc = d["compared"]["association"]
    how = ("ground truth interpolated at the estimate's times" if assoc["mode"] == "interpolate"
           else "nearest-timestamp association")
    drift = ("n/a (path too short)" if dr["drift_percent"] is None
             else f"{dr['drift_percent']:.2f} % of {dr['path_length_m']:.2f} m path")
    delta_unit = r["delta_unit"].rstrip("s") if r["delta"] == 1 else r["delta_unit"]
    yaw = dr.get("end_yaw_error_deg")
    lines = [
        f"frames evaluated: {d['frames_evaluated']} of {d['frames_estimated']} ({how}, max_dt {assoc['max_dt_s']:g} s)",
        f"ATE ({ALIGNMENT_NAMES[a['alignment']['method']]}-aligned): RMSE {a['rmse']:.4f} m, mean {a['mean']:.4f} m, median {a['median']:.4f} m, "
        f"max {a['max']:.4f} m",
        f"RPE (delta {r['delta']} {delta_unit}): translation RMSE {r['translation']['rmse']:.4f} m, "
        f"rotation RMSE {r['rotation']['rmse']:.3f} deg",
        f"drift (first-pose aligned): {drift}, end-point error {dr['end_error_m']:.4f} m"
        + ("" if yaw is None else f", end yaw error {yaw:.2f}°"),
    ]
    m = d.get("map")
    if m:
        pct = lambda v: "n/a" if v is None else f"{v * 100:.1f} %"  # noqa: E731 (None: nothing visible)
        lines.append(f"map against the scene (first-pose aligned): accuracy mean {m['accuracy_mean_m'] * 100:.2f} cm, "
                     f"90th percentile {m['accuracy_p90_m'] * 100:.2f} cm; completeness "
                     f"{pct(m['completeness_2cm'])} within 2 cm, {pct(m['completeness_5cm'])} within "
                     f"5 cm of the visible surface")
    lines += [f"note: {n}" for n in d.get("notes", [])]
    lines += [
        f"wrote {EVALUATION_FILE}" + (f", {d['plot']}" if d["plot"] else ""),
    ]
    return lines
