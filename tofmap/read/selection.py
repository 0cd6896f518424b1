"""Part of a recording: its frames ``start``, ``start + stride``, … (at most
``max_frames``; KISS-ICP's ``-j``/``-n``), with the navdata and ground truth those frames
need. The navdata is kept from its first sample (the navigation calibrates on the
recording's still start and converges from there) to ``NAVDATA_MARGIN_S`` after the
last selected frame; the ground truth within ``GROUND_TRUTH_MARGIN_S`` of the selected
frames. Both margins are on the camera clock, widened by the known clock offset."""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.read.frames import SelectedFrames
from tofmap.read.recording import Recording
from tofmap.trajectory import Trajectory

#: navdata kept after the last selected frame, s: more than `tofmap sync`'s default search
#: (± 0.5 s) plus its 1 s window
NAVDATA_MARGIN_S = 2.0
#: ground truth kept either side of the selected frames, s
GROUND_TRUTH_MARGIN_S = 1.0
#: the file a run writes its selection to
SELECTION_FILE = "selection.json"


@dataclass(frozen=True)
class FrameSelection:
    """Which frames to use: from ``start`` (0-based), every ``stride``-th, at most
    ``max_frames`` (None: to the end)."""

    start: int = 0
    max_frames: int | None = None
    stride: int = 1

    @property
    def everything(self) -> bool:
        return self.start == 0 and self.max_frames is None and self.stride == 1


def select_recording(rec: Recording, selection: FrameSelection, min_frames: int = 1) -> Recording:
    """``rec`` cut to ``selection`` (module docstring), with ``selection`` set to what was
    kept (``Recording.selection``); ``rec`` itself when the selection is everything. A
    selection of a recording without frames, or leaving fewer than ``min_frames``, is refused."""
    if selection.everything:
        return rec
    if rec.frames is None or len(rec.frames) == 0:
        raise TofmapError("--start, --max-frames and --stride select ToF frames, and the recording has none",
                          path=rec.path)
    frames = SelectedFrames(rec.frames, selection.start, selection.max_frames, selection.stride)
    if len(frames) < min_frames:
        raise TofmapError(f"the selection leaves {len(frames)} frame (frame {int(frames.source_indices[0])} of "
                          f"{len(rec.frames)}); this needs at least {min_frames}", path=rec.path)
    t0, t1 = float(frames.timestamps[0]), float(frames.timestamps[-1])
    offset = rec.camera_offset_s
    kept = {"start": selection.start, "max_frames": selection.max_frames, "stride": selection.stride,
            "frames": len(frames), "of_frames": len(rec.frames),
            "first_frame": int(frames.source_indices[0]), "last_frame": int(frames.source_indices[-1]),
            "first_frame_t_s": t0, "last_frame_t_s": t1}
    navdata = rec.navdata
    if navdata is not None:
        end = t1 - offset + NAVDATA_MARGIN_S                 # navdata clock
        k = int(np.searchsorted(navdata.t, end, side="right"))
        kept["navdata"] = {"samples": k, "of_samples": len(navdata.table), "end_s": end,
                           "margin_s": NAVDATA_MARGIN_S}
        navdata = replace(navdata, table=navdata.table.iloc[:k].reset_index(drop=True),
                          lines=None if navdata.lines is None else navdata.lines[:k])
    truth = rec.ground_truth
    if truth is not None:
        wide = GROUND_TRUTH_MARGIN_S + abs(offset)
        inside = (truth.t >= t0 - wide) & (truth.t <= t1 + wide)
        kept["ground_truth"] = {"poses": int(inside.sum()), "of_poses": len(truth), "margin_s": wide}
        truth = Trajectory(truth.t[inside], truth.positions[inside], truth.rotations[inside])
    return Recording(path=rec.path, format=rec.format, navdata=navdata, frames=frames, camera=rec.camera,
                     ground_truth=truth, meta=rec.meta, report=rec.report, ground_truth_file=rec.ground_truth_file,
                     navdata_file=rec.navdata_file, navdata_lenient=rec.navdata_lenient,
                     navdata_profile=rec.navdata_profile, selection=kept, read_options=rec.read_options)


def describe_selection(kept: dict) -> str:
    """One line for people: which frames, and how much navdata and ground truth."""
    stride = kept["stride"]
    step = "every frame" if stride == 1 else f"every {stride}{_ordinal_suffix(stride)}"
    text = (f"frames {kept['first_frame']}–{kept['last_frame']}, {step}: {kept['frames']} of {kept['of_frames']} "
            f"(--start {kept['start']}" + (f" --max-frames {kept['max_frames']}" if kept["max_frames"] else "")
            + f" --stride {kept['stride']})")
    nav = kept.get("navdata")
    if nav:
        text += (f"; navdata from its start to {nav['margin_s']:g} s after the last frame "
                 f"({nav['samples']} of {nav['of_samples']} samples)")
    gt = kept.get("ground_truth")
    if gt:
        text += f"; ground truth within {gt['margin_s']:g} s ({gt['poses']} of {gt['of_poses']} poses)"
    return text


def _ordinal_suffix(n: int) -> str:
    return "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")


def write_selection(path: str | Path, rec: Recording) -> None:
    """``rec.selection`` with the source frame of every selected frame (``source_frames``:
    frame i of the run is frame source_frames[i] of the recording), as JSON, atomically."""
    if rec.selection is None:
        raise ValueError("the recording is not a selection")
    doc = {"recording": str(Path(rec.path).resolve()), **rec.selection,
           "source_frames": rec.frames.source_indices.tolist()}
    atomic_write_text(Path(path), json.dumps(doc, indent=2) + "\n")
