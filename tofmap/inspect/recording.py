"""What a recording holds, as a dict (for ``--json``) and as text for people. Cheap: the
frame files are only looked up (stat), and one frame is read."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from tofmap.nav.outliers import outlier_mask
from tofmap.read.recording import Recording
from tofmap.read.report import Finding
from tofmap.read.selection import describe_selection
from tofmap.sync import Coverage, describe_coverage

#: missing frame files named in the summary (the rest are counted)
MISSING_NAMED = 5


def missing_frame_files(rec: Recording) -> dict:
    """The frame files the recording's frame index lists that are not on disk (stat
    only): how many files, how many frames they hold, the first ``MISSING_NAMED`` names
    (relative to the recording) and the missing frames' indices."""
    exists: dict[str, bool] = {}        # file → on disk
    missing = []
    for i in range(len(rec.frames)):
        f = rec.frames.describe(i)
        if f not in exists:
            exists[f] = os.path.exists(f)
        if not exists[f]:
            missing.append(i)
    files = [f for f, there in exists.items() if not there]
    root = Path(rec.path)
    return {"files": len(files), "frames": len(missing), "indices": missing,
            "first": [os.path.relpath(f, root) if Path(f).is_relative_to(root) else f for f in files[:MISSING_NAMED]]}


def summarise(rec: Recording) -> dict:
    """Streams, columns and units, rates, duration, frames, findings, ground truth."""
    out: dict = {"path": str(rec.path), "format": rec.format,
                 "camera": {"model": rec.camera.model, "fov_deg": list(rec.camera.fov_deg),
                            "range_m": list(rec.camera.range_m)}}
    nav = rec.navdata
    if nav is not None:
        t = nav.t
        out["navdata"] = {
            "file": str(nav.path) if nav.path else None,
            "profile": nav.profile,
            "samples": int(len(nav.table)),
            "rate_hz": round(nav.rate_hz(), 3),
            "start_s": float(t[0]),
            "duration_s": round(nav.duration_s(), 3),
            "columns": {c: {"unit_in_file": nav.file_units.get(c, ""), "unit": nav.units.get(c, "")}
                        for c in nav.table.columns},
            "axes": nav.axes,
            # the operating ranges are for body axes (z up); camera-axis data is not checked
            "outliers": ({c: int(m.sum()) for c, m in outlier_mask(nav.table).items()}
                         if nav.axes == "body" else None),
        }
    else:
        out["navdata"] = None
    frames = rec.frames
    if frames is not None and len(frames):
        ts = frames.timestamps
        missing = missing_frame_files(rec)
        out["frames"] = {
            "count": len(frames),
            "format": frames.format_name,
            "rate_hz": round(float(1 / np.median(np.diff(ts))), 3) if len(ts) > 1 else None,
            "start_s": float(ts[0]),
            "duration_s": round(float(ts[-1] - ts[0]), 3),
            "times_from": frames.times_from,
            "missing_files": {k: v for k, v in missing.items() if k != "indices"},
        }
        if not missing["indices"] or missing["indices"][0] != 0:  # the first frame (the reader checks against it)
            first = frames[0]
            h, w = first.shape
            out["frames"].update({
                "resolution": [w, h] if first.organised else None,
                "organised": first.organised,
                "points_first_frame": int(first.valid.sum()),
                "valid_fraction_first_frame": round(float(first.valid.mean()), 4),
                "has_confidence": first.confidence is not None,
                "has_amplitude": first.amplitude is not None,
            })
        if nav is not None and len(nav.t):
            out["navdata"]["coverage"] = Coverage.of(nav.t, ts, rec.camera_offset_s).to_dict()
    else:
        out["frames"] = None
    gt = rec.ground_truth
    out["ground_truth"] = None if gt is None else {
        "poses": len(gt), "duration_s": round(float(gt.t[-1] - gt.t[0]), 3),
        "path_length_m": round(gt.path_length(), 3)}
    out["selection"] = rec.selection
    out["findings"] = rec.report.to_dict()
    return out


def format_summary(s: dict) -> str:
    """The summary as a few lines of text."""
    lines = [f"recording  {s['path']}  (layout: {s['format']})"]
    if s.get("selection"):
        lines.append(f"selection  {describe_selection(s['selection'])}")
    nav = s["navdata"]
    if nav:
        lines.append(f"navdata    {nav['samples']} samples at {nav['rate_hz']:.1f} Hz over {nav['duration_s']:.1f} s"
                     f"  ({nav['file']}"
                     + (f", profile {nav['profile']})" if nav.get("profile", "tofmap") != "tofmap" else ")"))
        cols = ", ".join(f"{c}[{u['unit_in_file']}]" if u["unit_in_file"] else c for c, u in nav["columns"].items())
        lines.append(f"  columns  {cols}")
        if nav["outliers"] is None:
            lines.append(f"  outliers not checked: vectors are in {nav['axes']} axes, the operating ranges in body axes")
        else:
            outl = {c: n for c, n in nav["outliers"].items() if n}
            lines.append("  outliers " + (", ".join(f"{c}: {n}" for c, n in outl.items()) if outl else "none")
                         + "  (beyond 1.25× the operating ranges; repaired by the navigation stage)")
    else:
        lines.append("navdata    none")
    fr = s["frames"]
    if fr:
        rate = f" at {fr['rate_hz']:.2f} Hz" if fr["rate_hz"] else ""
        line = f"frames     {fr['count']} frames{rate} over {fr['duration_s']:.1f} s ({fr['format']})"
        if "resolution" in fr:
            res = f"{fr['resolution'][0]}×{fr['resolution'][1]}" if fr["resolution"] else "unorganised"
            line += (f", {res}, first frame {fr['points_first_frame']} valid points "
                     f"({100 * fr['valid_fraction_first_frame']:.1f} %)")
        lines.append(line)
        if fr.get("times_from"):
            lines.append(f"  times    from the {fr['times_from']}")
        gone = fr["missing_files"]
        if gone["files"]:
            lines.append(f"  missing  {gone['files']} frame files listed in the frame index are not on disk "
                         f"({gone['frames']} of {fr['count']} frames): " + ", ".join(gone["first"])
                         + (", …" if gone["files"] > len(gone["first"]) else ""))
        if nav and "coverage" in nav:
            lines.append("  coverage " + describe_coverage(nav["coverage"]))
    else:
        lines.append("frames     none")
    gt = s["ground_truth"]
    lines.append("ground truth " + (f"{gt['poses']} poses over {gt['duration_s']:.1f} s, path {gt['path_length_m']:.2f} m"
                                    if gt else "none"))
    if s["findings"]:
        lines.append("findings")
        lines.extend("  " + Finding(**f).describe() for f in s["findings"])
    else:
        lines.append("findings   none")
    return "\n".join(lines)
