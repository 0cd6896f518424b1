"""A registration run's output folder as one typed object (``tofmap.load_run``).

A run folder (``tofmap register``/``tofmap demo``, ``write_run``) holds
``summary.json``, ``trajectory.tum`` (world ← camera, camera clock) and ``frames.csv``
— required — and, where they were written, ``nav_states.csv`` (the fused navigation
states, navdata clock, SI), ``evaluation.json``, ``loops.json`` (the pose graph's loop
closures, ``tofmap register --global``), ``map.ply``, ``mesh.ply``,
``groundtruth_map.ply`` and ``info.json``. Tables are pandas DataFrames in SI units;
the map and mesh are read on first use. Plots are PNG files (``tofmap.inspect.plots``),
written into ``OUT/plots/`` unless a path is given, returned as ``PlotFile`` (shown
inline in Jupyter).
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.evaluation.run import ALIGNMENT_NAMES, body_to_camera
from tofmap.evaluation.trajectory import align_trajectory, associate, ate_alignment
from tofmap.text import read_text
from tofmap.runfolder import run_fingerprint
from tofmap.trajectory import Trajectory, read_tum

REQUIRED = ("summary.json", "trajectory.tum", "frames.csv")
#: frames.csv columns the plots and the report read (``tofmap.registration.methods.frame_row``)
FRAME_COLUMNS = ("frame", "t", "source", "fitness", "rmse_m", "icp_accepted", "degenerate_directions", "nav_covered")
#: frames.csv columns every row fills, and those holding numbers (where filled)
FRAME_FILLED = ("frame", "t", "source", "nav_covered", "degenerate_directions")
FRAME_NUMERIC = ("frame", "t", "fitness", "rmse_m", "degenerate_directions")
#: nav_states.csv columns the attitude plot reads (``tofmap.nav.outputs.write_states``), all numbers
NAV_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
#: evaluation.json ``map`` fields the report shows (``tofmap.evaluation.map_accuracy``)
MAP_FIELDS = ("accuracy_mean_m", "accuracy_median_m", "accuracy_p90_m", "completeness_2cm", "completeness_5cm",
              "surface_samples_visible", "alignment", "scene")
#: loops.json fields of each loop candidate the report reads (``tofmap.graph.optimise``)
LOOP_FIELDS = ("frames", "kind", "fitness", "rmse_m", "verified", "verification", "kept_by_optimiser",
               "mahalanobis_residual", "accepted", "correction_m", "correction_deg")
PLOTS_DIR = "plots"


@dataclass(frozen=True)
class PlotFile:
    """A PNG written to ``path``; Jupyter shows it inline, ``os.fspath`` gives the path."""

    path: Path

    def __fspath__(self) -> str:
        return str(self.path)

    def _repr_png_(self) -> bytes:
        return self.path.read_bytes()


@dataclass
class Summary:
    """``summary.json`` of a run: the common fields typed, everything in ``raw``."""

    method: int | str
    frames: int
    frames_per_second: float | None
    peak_rss_mb: float | None
    wall_time_s: float | None
    map_points: int | None
    path_length_m: float | None
    icp_rejected: int | None
    segments: int | None
    sources: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    recording: Path | None = None
    raw: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict, path: Path) -> "Summary":
        try:
            return cls(method=d["method"], frames=int(d["frames"]), frames_per_second=d.get("frames_per_second"),
                       peak_rss_mb=d.get("peak_rss_mb"), wall_time_s=d.get("wall_time_s"),
                       map_points=d.get("map_points"), path_length_m=d.get("path_length_m"),
                       icp_rejected=d.get("icp_rejected"), segments=d.get("segments"),
                       sources=d.get("sources") or {}, notes=d.get("notes") or [],
                       recording=Path(d["recording"]) if d.get("recording") else None, raw=d)
        except (KeyError, TypeError, ValueError) as exc:
            raise TofmapError(f"not a tofmap run summary (field {exc} missing or wrong)", path=path) from None


@dataclass
class Evaluation:
    """``evaluation.json``: trajectory accuracy (m, deg, %) and, with ``--scene``, the
    map's accuracy (``map``, see ``tofmap.evaluation.map_accuracy``)."""

    ate_rmse_m: float
    rpe_trans_rmse_m: float
    rpe_rot_rmse_deg: float
    drift_percent: float | None
    frames_evaluated: int
    map: dict | None
    raw: dict

    @classmethod
    def from_dict(cls, d: dict, path: Path) -> "Evaluation":
        if not isinstance(d, dict):
            raise TofmapError(f"not a tofmap evaluation (a JSON {type(d).__name__}, expected an object)", path=path)
        try:
            drift = d.get("drift_percent")
            ev = cls(ate_rmse_m=float(d["ate_rmse_m"]), rpe_trans_rmse_m=float(d["rpe_trans_rmse_m"]),
                     rpe_rot_rmse_deg=float(d["rpe_rot_rmse_deg"]),
                     drift_percent=None if drift is None else float(drift),
                     frames_evaluated=int(d["frames_evaluated"]), map=d.get("map"), raw=d)
        except KeyError as exc:
            raise TofmapError(f"not a tofmap evaluation (field {exc} missing)", path=path) from None
        except (TypeError, ValueError) as exc:
            raise TofmapError(f"not a tofmap evaluation (a field is not a number: {exc})", path=path) from None
        if ev.map is not None:
            if not isinstance(ev.map, dict):
                raise TofmapError("not a tofmap evaluation: field 'map' is not an object", path=path)
            missing = [k for k in MAP_FIELDS if k not in ev.map]
            if missing:
                raise TofmapError(f"not a tofmap evaluation: 'map' lacks {', '.join(missing)} (write it again with "
                                  "`tofmap evaluate OUT --scene scene.ply`)", path=path)
        return ev


def _read_json(path: Path) -> dict:
    """The JSON document at ``path``; TofmapError naming the line where it is not JSON
    (cut short, garbage) or that it is not text (``tofmap.text.read_text``)."""
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise TofmapError(f"not valid JSON: {exc.msg} (column {exc.colno}; cut short?)", path=path,
                          line=exc.lineno) from None


def _read_csv(path: Path, columns: tuple[str, ...] = (), filled: tuple[str, ...] = (),
              numeric: tuple[str, ...] = ()) -> pd.DataFrame:
    """The table at ``path``; TofmapError unless it parses, has ``columns`` and ≥ 1 row,
    every row fills the ``filled`` columns and the ``numeric`` ones hold numbers where
    filled (naming the first line and column that does not: a line cut short, garbage)."""
    try:
        table = pd.read_csv(path)
    except (ValueError, pd.errors.ParserError) as exc:  # EmptyDataError is a ValueError
        raise TofmapError(f"not a readable CSV table: {exc}", path=path) from None
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise TofmapError(f"column(s) {', '.join(missing)} missing (a tofmap table has {', '.join(columns)})",
                          path=path)
    if table.empty:
        raise TofmapError("the table has a header but no rows", path=path)
    for c in columns:
        empty = table[c].isna().to_numpy()
        if c in filled and empty.any():
            row = int(np.argmax(empty))
            raise TofmapError("empty, where every row has a value (a line cut short?)", path=path, line=row + 2,
                              field=c)
        if c in numeric:
            bad = pd.to_numeric(table[c], errors="coerce").isna().to_numpy() & ~empty
            if bad.any():
                row = int(np.argmax(bad))
                raise TofmapError(f"not a number: {table[c].iloc[row]!r}", path=path, line=row + 2, field=c)
    return table


def trajectory_table(traj: Trajectory) -> pd.DataFrame:
    """A trajectory as a table: t (s), x, y, z (m), qx, qy, qz, qw."""
    q = traj.rotations.as_quat()
    return pd.DataFrame({"t": traj.t, "x": traj.positions[:, 0], "y": traj.positions[:, 1],
                         "z": traj.positions[:, 2], "qx": q[:, 0], "qy": q[:, 1], "qz": q[:, 2], "qw": q[:, 3]})


@dataclass
class Run:
    """One run folder: summary, per-frame registration table, trajectory, navigation
    states and evaluation; map, mesh and the recording are loaded on first use."""

    path: Path
    summary: Summary
    frames: pd.DataFrame
    trajectory: pd.DataFrame
    nav_states: pd.DataFrame | None
    evaluation: Evaluation | None
    info: dict | None
    loops: dict | None = None           # loops.json: keyframes, loops (one dict per candidate), notes …
    stale: list[str] = field(default_factory=list)  # files in the folder computed from another run, and why
    fingerprint: str = ""               # the run's (tofmap.runfolder.run_fingerprint), as loaded

    @property
    def name(self) -> str:
        return f"{self.path.name} (method {self.summary.method})"

    # -- lazily loaded parts ------------------------------------------------------------
    def _optional(self, name: str) -> Path | None:
        p = self.path / name
        return p if p.exists() else None

    @cached_property
    def map(self):
        """``map.ply`` as an open3d PointCloud (world frame, m), or None."""
        import open3d as o3d

        p = self._optional("map.ply")
        return None if p is None else o3d.io.read_point_cloud(str(p))

    @cached_property
    def groundtruth_map(self):
        """``groundtruth_map.ply`` (the frames placed by the true poses; demo), or None."""
        import open3d as o3d

        p = self._optional("groundtruth_map.ply")
        return None if p is None else o3d.io.read_point_cloud(str(p))

    @cached_property
    def mesh(self):
        """``mesh.ply`` as a trimesh.Trimesh (world frame, m), or None."""
        import trimesh

        p = self._optional("mesh.ply")
        return None if p is None else trimesh.load(p, force="mesh")

    @cached_property
    def recording(self):
        """The recording the run was made from (``summary.recording``), or None where
        it is no longer there."""
        from tofmap.read.recording import open_recording

        rec = self.summary.recording
        options = self.summary.raw.get("read_options") or {}
        return open_recording(rec, **options) if rec is not None and rec.exists() else None

    @property
    def time_offset_s(self) -> float:
        """Camera clock − navdata clock (s) the run used."""
        used = (self.summary.raw.get("config") or {}).get("time_offset_s")
        if used is not None:
            return float(used)
        return self.recording.camera_offset_s if self.recording is not None else 0.0

    @property
    def T_body_camera(self) -> np.ndarray:
        from tofmap.read.recording import DEFAULT_T_BODY_CAMERA

        return np.asarray(self.recording.camera.T_body_camera if self.recording is not None
                          else DEFAULT_T_BODY_CAMERA, float)

    def camera_trajectory(self) -> Trajectory:
        """The estimated camera poses T_WC (camera clock)."""
        tr = self.trajectory
        return Trajectory(tr["t"].to_numpy(), tr[["x", "y", "z"]].to_numpy(),
                          Rotation.from_quat(tr[["qx", "qy", "qz", "qw"]].to_numpy()))

    @cached_property
    def _matched(self) -> tuple[Trajectory, Trajectory] | None:
        """(estimate, ground truth) camera poses T_WC at the same instants (as
        ``tofmap evaluate`` pairs them), or None without a ground truth."""
        from tofmap.evaluation.run import ground_truth_file, ground_truth_frame

        rec = self.recording
        if rec is None or rec.ground_truth is None:
            return None
        gt = rec.ground_truth
        gt_file = ground_truth_file(rec)
        if gt_file is not None and ground_truth_frame(gt_file) == "body":
            gt = body_to_camera(gt, self.T_body_camera)
        est_m, gt_m = associate(self.camera_trajectory(), gt, offset=-self.time_offset_s)
        return (est_m, gt_m) if len(est_m) >= 2 else None

    @cached_property
    def _aligned(self) -> tuple[Trajectory, Trajectory, str, dict] | None:
        if self._matched is None:
            return None
        est_m, gt_m = self._matched
        how = ate_alignment(est_m, gt_m)
        aligned, transform = align_trajectory(est_m, gt_m, how)
        return aligned, gt_m, ALIGNMENT_NAMES[how] + "-aligned", transform

    def aligned_trajectory(self) -> tuple[Trajectory, Trajectory, str] | None:
        """(estimate aligned onto the ground truth, ground truth, alignment name) with
        the evaluation's alignment (``tofmap.evaluation.trajectory.ate_alignment``)."""
        return None if self._aligned is None else self._aligned[:3]

    def loop_links(self) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """Every loop candidate of loops.json as (camera position of its earlier frame,
        of its later frame, accepted), m, in the frame ``plot_trajectory`` draws: aligned
        onto the ground truth as the evaluation aligns, where there is one; [] without
        loops.json."""
        if not self.loops:
            return []
        p = self.camera_trajectory().positions
        if self._aligned is not None:
            tr = self._aligned[3]
            p = tr["scale"] * p @ np.asarray(tr["rotation"]).T + np.asarray(tr["translation_m"])
        return [(p[lp["frames"][0]], p[lp["frames"][1]], bool(lp["accepted"])) for lp in self.loops["loops"]]

    # -- plots --------------------------------------------------------------------------
    def _plot_path(self, path, name: str) -> Path:
        return Path(path) if path is not None else self.path / PLOTS_DIR / name

    def plot_trajectory(self, path=None) -> PlotFile:
        """Top (x–y) and side (x–z) views of the camera path against the ground truth
        (aligned as the evaluation does), or alone without one; loop closures of
        loops.json drawn between their frames (``loop_links``)."""
        from tofmap.inspect.plots import plot_trajectory_views

        aligned = self.aligned_trajectory()
        if aligned is None:
            est, truth, how = self.camera_trajectory().positions, None, "no ground truth"
        else:
            est, truth, how = aligned[0].positions, aligned[1].positions, aligned[2]
        return PlotFile(plot_trajectory_views({f"estimate ({how})": est}, truth,
                                              self._plot_path(path, "trajectory.png"),
                                              f"{self.name}: camera path", loops=self.loop_links()))

    def plot_attitude(self, path=None) -> PlotFile | None:
        """Body roll, pitch and yaw of the registration (and of the navigation, where
        nav_states.csv is there and covers every frame; the title says when it does not)
        against the ground truth at the frame times; None without a ground truth."""
        from tofmap.evaluation.attitude import align
        from tofmap.nav.plots import plot_attitude_vs_truth
        from tofmap.sync import nav_poses_at

        if self._matched is None:
            return None
        est_m, gt_m = self._matched
        r_cb = Rotation.from_matrix(self.T_body_camera[:3, :3]).inv()
        truth = gt_m.rotations * r_cb
        sources = {"registration": est_m.rotations * r_cb}
        title = f"{self.name}: body attitude vs ground truth (aligned)"
        if self.nav_states is not None:
            T_wb, covered = nav_poses_at(self.nav_states, est_m.t, self.time_offset_s)
            if covered.all():
                sources["navigation"] = Rotation.from_matrix(T_wb[:, :3, :3])
            else:
                title += f"\nnavigation not drawn: nav_states.csv covers {int(covered.sum())} of {len(covered)} frames"
        a, b = align(sources["registration"], truth, with_body_offset=False)
        return PlotFile(plot_attitude_vs_truth(est_m.t, sources, truth, self._plot_path(path, "attitude.png"),
                                               align=(a, b), title=title))

    def plot_filter(self, path=None) -> PlotFile | None:
        """The recording's firmware roll before and after the navigation's filters
        (6 s in the middle); None without a recording or a firmware attitude."""
        from tofmap.nav_run import plot_firmware_filter

        rec = self.recording
        if rec is None or rec.navdata is None or "roll" not in rec.navdata.table:
            return None
        return PlotFile(plot_firmware_filter(rec.navdata.t, rec.navdata.table["roll"].to_numpy(float),
                                             rec.navdata.rate_hz(), self._plot_path(path, "filter.png")))

    def plot_registration(self, path=None) -> PlotFile:
        """Per-frame ICP fitness, inlier RMSE and fallback flags, and the path coloured by fitness."""
        from tofmap.inspect.plots import plot_registration_frames

        return PlotFile(plot_registration_frames(self.frames, self.camera_trajectory().positions,
                                                 self._plot_path(path, "registration.png"),
                                                 f"{self.name}: per-frame registration"))

    def plot_map(self, path=None, max_points: int = 150_000) -> PlotFile | None:
        """Top and side views of map.ply coloured by height; None without a map."""
        from tofmap.inspect.plots import plot_cloud_views

        if self.map is None or not len(self.map.points):
            return None
        return PlotFile(plot_cloud_views(np.asarray(self.map.points), self._plot_path(path, "map_views.png"),
                                         f"{self.name}: map.ply ({len(self.map.points)} points)", max_points))

    def render_map(self, path=None) -> tuple[PlotFile | None, str]:
        """A perspective render of map.ply (open3d's offscreen renderer, in a child
        process); (None, reason) where it cannot render here. Without ``path``, a render
        already in ``OUT/plots/`` that is newer than map.ply is reused."""
        from tofmap.inspect.render import render_perspective

        p = self._optional("map.ply")
        if p is None:
            return None, "no map.ply"
        png_path = self._plot_path(path, "map_render.png")
        if path is None and png_path.exists() and png_path.stat().st_mtime >= p.stat().st_mtime:
            return PlotFile(png_path), ""
        png, reason = render_perspective(p, png_path)
        return (PlotFile(png) if png else None), reason


def load_run(out: str | Path) -> Run:
    """Read the run folder ``out``; TofmapError naming the folder and the missing
    file(s) if it is not one, or the file and what is wrong with it (frames.csv without
    rows or the columns of ``FRAME_COLUMNS``, an evaluation.json that is not a tofmap
    evaluation, …)."""
    out = Path(out)
    if not out.is_dir():
        raise TofmapError("not a folder (expected a run's output folder from `tofmap register`)", path=out)
    missing = [n for n in REQUIRED if not (out / n).exists()]
    if missing:
        raise TofmapError(f"not a tofmap run folder: {', '.join(missing)} missing (a run from `tofmap register` "
                          f"holds {', '.join(REQUIRED)})", path=out)
    summary = Summary.from_dict(_read_json(out / "summary.json"), out / "summary.json")
    frames = _read_csv(out / "frames.csv", FRAME_COLUMNS, FRAME_FILLED, FRAME_NUMERIC)
    nav = _read_csv(out / "nav_states.csv", NAV_COLUMNS, NAV_COLUMNS, NAV_COLUMNS) \
        if (out / "nav_states.csv").exists() else None
    ev_path = out / "evaluation.json"
    evaluation = Evaluation.from_dict(_read_json(ev_path), ev_path) if ev_path.exists() else None
    fingerprint = run_fingerprint(out)
    stale = []
    if evaluation is not None and not matches_run(evaluation.raw, out, fingerprint):
        stale.append("evaluation.json (and its trajectory_top.png) was computed from another trajectory or "
                     "configuration than this run's: run `tofmap evaluate` again")
        evaluation = None
    if (out / "report.html").is_file() and not report_matches_run(out / "report.html", fingerprint):
        stale.append("report.html was made from another trajectory or configuration than this run's: run "
                     "`tofmap report` again")
    info = _read_json(out / "info.json") if (out / "info.json").exists() else None
    trajectory = trajectory_table(read_tum(out / "trajectory.tum"))
    loops = _read_loops(out / "loops.json", len(trajectory)) if (out / "loops.json").exists() else None
    return Run(out, summary, frames, trajectory, nav, evaluation, info, loops, stale, fingerprint)


def matches_run(derived: dict, out: Path, fingerprint: str) -> bool:
    """Whether a file derived from the run folder ``out`` (its JSON ``derived``) records
    the run it was computed from (``computed_from``) and that is ``out``'s run as it is now
    (``fingerprint``: ``run_fingerprint(out)``, of its trajectory.tum)."""
    made = derived.get("computed_from") if isinstance(derived, dict) else None
    if not isinstance(made, dict) or not isinstance(made.get("trajectory"), str):
        return False
    name = made["trajectory"]
    if Path(name).name != name or not (out / name).is_file():
        return False
    now = fingerprint if name == "trajectory.tum" else run_fingerprint(out, name)
    return made.get("run_fingerprint") == now


def report_matches_run(page: Path, fingerprint: str) -> bool:
    """Whether the HTML report ``page`` records the run ``fingerprint``."""
    with open(page, "rb") as fh:
        head = fh.read(4096).decode("utf-8", errors="replace")
    found = re.search(r"<meta name=tofmap-run-fingerprint content=([0-9a-f]{64})>", head)
    return found is not None and found.group(1) == fingerprint


def _read_loops(path: Path, n_frames: int) -> dict:
    """loops.json, checked: an object whose ``loops`` entries have ``LOOP_FIELDS`` and
    two frame indices within the trajectory's ``n_frames``."""
    doc = _read_json(path)
    loops = doc.get("loops") if isinstance(doc, dict) else None
    if not isinstance(loops, list):
        raise TofmapError("not a tofmap loops file (expected an object with a list 'loops')", path=path)
    for k, lp in enumerate(loops):
        missing = [f for f in LOOP_FIELDS if not isinstance(lp, dict) or f not in lp]
        if missing:
            raise TofmapError(f"loop {k} lacks {', '.join(missing)}", path=path)
        fr = lp["frames"]
        if not (isinstance(fr, list) and len(fr) == 2 and all(isinstance(i, int) and 0 <= i < n_frames for i in fr)):
            raise TofmapError(f"loop {k}: frames {fr!r} are not two frame indices of the {n_frames}-frame "
                              "trajectory", path=path)
    return doc


@dataclass
class Comparison:
    """Several runs side by side: ``table`` (one row a run) and their paths overlaid."""

    runs: list[Run]
    table: pd.DataFrame

    def plot_trajectories(self, path) -> PlotFile:
        """Top and side views of every run's camera path (each aligned onto the ground
        truth as its evaluation does, where there is one) and the first run's ground truth."""
        from tofmap.inspect.plots import plot_trajectory_views

        series, truth = {}, None
        for run in self.runs:
            aligned = run.aligned_trajectory()
            if aligned is None:
                series[run.name] = run.camera_trajectory().positions
            else:
                series[f"{run.name}, {aligned[2]}"] = aligned[0].positions
                truth = aligned[1].positions if truth is None else truth
        return PlotFile(plot_trajectory_views(series, truth, Path(path), f"{len(self.runs)} runs compared"))


def compare_runs(runs) -> Comparison:
    """Runs (``Run`` objects or folders) compared: method, frames, speed, memory,
    trajectory accuracy and (where evaluated against the scene) map accuracy."""
    runs = [r if isinstance(r, Run) else load_run(r) for r in runs]
    rows = []
    for r in runs:
        s, ev = r.summary, r.evaluation
        m = (ev.map if ev is not None else None) or {}
        rows.append({
            "run": r.path.name, "method": s.method, "frames": s.frames, "frames/s": s.frames_per_second,
            "peak MB": s.peak_rss_mb, "path m": s.path_length_m, "ICP rejected": s.icp_rejected,
            "ATE RMSE m": ev.ate_rmse_m if ev else None, "drift %": ev.drift_percent if ev else None,
            "RPE trans m": ev.rpe_trans_rmse_m if ev else None,
            "map acc. mean m": m.get("accuracy_mean_m"), "map acc. p90 m": m.get("accuracy_p90_m"),
            "complete 2 cm": m.get("completeness_2cm"), "complete 5 cm": m.get("completeness_5cm"),
        })
    return Comparison(runs, pd.DataFrame(rows))
