"""``tofmap report OUT``: one self-contained HTML page of a run — summary, evaluation,
map accuracy, every plot (PNG embedded as base64) and the per-frame table — readable
offline in any browser. The plots are also left in ``OUT/plots/``."""
from __future__ import annotations

import base64
import html
from pathlib import Path

import pandas as pd

from tofmap.atomic import atomic_write_text
from tofmap.runfolder import refuse_inputs, resolved
from tofmap.inspect.run import Run, load_run

REPORT_FILE = "report.html"
STYLE = """body{font-family:sans-serif;max-width:1320px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f0f0f0}td.k{text-align:left}img{max-width:100%;border:1px solid #ddd}
.note{color:#a50}figure{margin:1em 0 2em}figcaption{color:#555}"""


def _table(rows: list[tuple[str, object]]) -> str:
    cells = "".join(f"<tr><td class=k>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td></tr>" for k, v in rows)
    return f"<table>{cells}</table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items())
    return "–" if v is None else str(v)


def _figure(png: Path, caption: str) -> str:
    data = base64.b64encode(png.read_bytes()).decode("ascii")
    return (f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _frames_overview(frames: pd.DataFrame) -> pd.DataFrame:
    """Per frame source: count, fitness and RMSE (mean), rejected and degenerate frames."""
    f = frames.assign(rejected=frames["icp_accepted"].astype(str) == "False",
                      degenerate=pd.to_numeric(frames["degenerate_directions"], errors="coerce").fillna(0) > 0)
    return f.groupby("source").agg(frames=("frame", "size"), fitness_mean=("fitness", "mean"),
                                   rmse_mean_m=("rmse_m", "mean"), icp_rejected=("rejected", "sum"),
                                   degenerate=("degenerate", "sum")).reset_index()


def loops_table(loops: list[dict]) -> pd.DataFrame:
    """One row per loop candidate of loops.json: its frames, how it was found, ICP's
    fitness and RMSE (m), the verification's verdict, the optimiser's, the Mahalanobis
    residual at the optimised poses, accepted (both), and the correction it asked for
    (m, deg)."""
    return pd.DataFrame({
        "frames": [f"{a} ↔ {b}" for a, b in (lp["frames"] for lp in loops)],
        "kind": [lp["kind"] for lp in loops], "fitness": [lp["fitness"] for lp in loops],
        "rmse_m": [lp["rmse_m"] for lp in loops],
        "verification": [("passed" if lp["verified"] else "failed: ") + ("" if lp["verified"] else lp["verification"])
                         for lp in loops],
        "kept_by_optimiser": [lp["kept_by_optimiser"] if lp["verified"] else None for lp in loops],
        "mahalanobis_residual": [lp["mahalanobis_residual"] for lp in loops],
        "accepted": [lp["accepted"] for lp in loops],
        "correction_m": [lp["correction_m"] for lp in loops], "correction_deg": [lp["correction_deg"] for lp in loops],
    }, columns=["frames", "kind", "fitness", "rmse_m", "verification", "kept_by_optimiser", "mahalanobis_residual",
                "accepted", "correction_m", "correction_deg"])


def _loops_section(run: Run) -> list[str]:
    loops = run.loops["loops"]
    accepted = sum(bool(lp["accepted"]) for lp in loops)
    by_icp = sum(not lp["verified"] for lp in loops)
    parts = [f"<p>{len(run.loops.get('keyframes') or [])} keyframes; {accepted} of {len(loops)} loop candidates "
             f"accepted, {by_icp} rejected by ICP verification, {len(loops) - accepted - by_icp} by the optimiser. "
             "On the camera-path plot accepted closures are green lines, rejected ones red dotted lines between "
             "their frames; frames.csv's <code>keyframe</code>, <code>loop_with</code> and "
             "<code>graph_correction_*</code> columns are in the per-frame table.</p>"]
    if run.loops.get("notes"):
        parts.append("<ul>" + "".join(f"<li class=note>{html.escape(str(n))}</li>" for n in run.loops["notes"])
                     + "</ul>")
    if loops:
        parts.append(loops_table(loops).to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="–"))
    return parts


def figures(run: Run) -> tuple[list[tuple[Path, str]], list[str]]:
    """Every plot of ``run`` as (PNG, caption), and what could not be drawn and why."""
    made, skipped = [], []
    plots = [
        (run.plot_trajectory, "Camera path, top (x–y) and side (x–z) views, against the ground truth where "
                              "there is one (aligned as the evaluation does), metres; loop closures (pose "
                              "graph) as lines between their frames, accepted green, rejected red dotted."),
        (run.plot_attitude, "Body roll, pitch and yaw of the registration (and the navigation) against the "
                            "ground truth at the frame times, degrees; bottom: total angle error."),
        (run.plot_filter, "The recording's firmware roll before and after the navigation's filters (6 s)."),
        (run.plot_registration, "Per frame: ICP fitness and inlier RMSE; rejected (fallback), degenerate and "
                                "uncovered frames marked; the camera path coloured by fitness."),
        (run.plot_map, "map.ply from above and from the side, coloured by height (run's world frame, metres)."),
    ]
    why = {"plot_attitude": "no ground truth (the recording is not there or has none)",
           "plot_filter": "no recording with a firmware attitude (navdata roll) to filter",
           "plot_map": "no map.ply"}
    for fn, caption in plots:
        result = fn()
        if result is None:
            skipped.append(f"{fn.__name__}: {why[fn.__name__]}")
        else:
            made.append((result.path, caption))
    render, reason = run.render_map()
    if render is None:
        skipped.append(f"perspective render: {reason}")
    else:
        made.append((render.path, "Perspective view of map.ply (open3d offscreen renderer), coloured by height."))
    return made, skipped


def write_report(out: str | Path, path: str | Path | None = None, title: str | Path | None = None) -> Path:
    """Write the HTML report of the run folder ``out`` (default ``out/report.html``; a
    ``path`` elsewhere must not be one of the run's files or lie inside its recording).
    ``title``: the folder the page names (default ``out``). The page records the run's
    fingerprint (``tofmap.runfolder.run_fingerprint``) and lists files of the folder
    computed from another run instead of showing them."""
    run = load_run(out)
    path = Path(path) if path is not None else run.path / REPORT_FILE
    if resolved(path) != resolved(run.path / REPORT_FILE):
        run_files = [p for p in run.path.iterdir() if p.name != REPORT_FILE]
        refuse_inputs(path, [run.summary.recording, *run_files])
    s, ev = run.summary, run.evaluation
    made, skipped = figures(run)
    shown = Path(title) if title is not None else run.path
    parts = [f"<!doctype html><html><head><meta charset=utf-8><title>tofmap run {html.escape(shown.name)}"
             f"</title><meta name=tofmap-run-fingerprint content={run.fingerprint}>"
             f"<style>{STYLE}</style></head><body>",
             f"<h1>tofmap run: {html.escape(str(shown.resolve()))}</h1>"]
    stale = [x for x in run.stale if not x.startswith(REPORT_FILE)]  # this page replaces the old one
    if stale:
        parts.append("<ul>" + "".join(f"<li class=note>not shown: {html.escape(x)}</li>" for x in stale)
                     + "</ul>")
    parts += ["<h2>Summary</h2>",
             _table([("recording", s.recording), ("method", s.method), ("frames", s.frames),
                     ("frames/s (end to end)", s.frames_per_second), ("peak memory MB", s.peak_rss_mb),
                     ("wall time s", s.wall_time_s), ("camera path m", s.path_length_m),
                     ("map points", s.map_points), ("frame sources", s.sources), ("ICP rejected", s.icp_rejected),
                     ("segments", s.segments), ("files", ", ".join(s.raw.get("files", [])))])]
    if s.notes:
        parts.append("<ul>" + "".join(f"<li class=note>{html.escape(str(n))}</li>" for n in s.notes) + "</ul>")
    parts.append("<h2>Accuracy against ground truth</h2>")
    if ev is None and stale:
        parts.append("<p>The evaluation.json here is not this run's: run <code>tofmap evaluate OUT</code> again.</p>")
    elif ev is None:
        parts.append("<p>No evaluation.json: run <code>tofmap evaluate OUT --ground-truth GT.tum</code>.</p>")
    else:
        parts.append(_table([("frames evaluated", ev.frames_evaluated), ("ATE RMSE m", ev.ate_rmse_m),
                             ("ATE alignment", ev.raw.get("ate", {}).get("alignment", {}).get("method")),
                             ("RPE translation RMSE m (1 frame)", ev.rpe_trans_rmse_m),
                             ("RPE rotation RMSE deg (1 frame)", ev.rpe_rot_rmse_deg),
                             ("drift % of path (first-pose aligned)", ev.drift_percent)]))
        m = ev.map
        if m:
            parts.append("<h3>Map against the scene</h3>")
            parts.append(_table([("accuracy mean m", m["accuracy_mean_m"]),
                                 ("accuracy median m", m["accuracy_median_m"]),
                                 ("accuracy 90th percentile m", m["accuracy_p90_m"]),
                                 ("completeness within 2 cm", m["completeness_2cm"]),
                                 ("completeness within 5 cm", m["completeness_5cm"]),
                                 ("visible surface samples", m["surface_samples_visible"]),
                                 ("map alignment", m["alignment"]), ("scene", m["scene"])]))
        else:
            parts.append("<p>No map accuracy: <code>tofmap evaluate OUT --scene scene.ply</code> adds it.</p>")
    parts.append("<h2>Plots</h2>")
    parts += [_figure(png, caption) for png, caption in made]
    if skipped:
        parts.append("<p>Not drawn:</p><ul>" + "".join(f"<li class=note>{html.escape(x)}</li>" for x in skipped)
                     + "</ul>")
    parts.append("<h2>Frames by pose source</h2>")
    parts.append(_frames_overview(run.frames).to_html(index=False, float_format=lambda v: f"{v:.4g}"))
    if s.raw.get("stitches"):
        parts.append("<h2>Segment stitches</h2>")
        parts.append(pd.DataFrame(s.raw["stitches"]).to_html(index=False, float_format=lambda v: f"{v:.4g}"))
    if run.loops is not None:
        parts.append("<h2>Loop closures (pose graph: loops.json)</h2>")
        parts += _loops_section(run)
    parts.append("<h2>Per-frame table (frames.csv; t from the first frame)</h2>")
    frames = run.frames.assign(t=run.frames["t"] - run.frames["t"].iloc[0]).rename(columns={"t": "t s"})
    parts.append(frames.to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep="–"))
    parts.append("</body></html>")
    atomic_write_text(path, "\n".join(parts) + "\n")
    return path
