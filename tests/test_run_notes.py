"""A run's notes say what happened: what each frame's pose came from (as frames.csv's
``source`` says), which frames the navigation does not cover (``tofmap register`` and
``tofmap info``), and one clear line for a run folder whose files are cut or garbage
(``tofmap report``)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest

from tofmap.cli import main
from tofmap.inspect.recording import format_summary, summarise
from tofmap.read.recording import open_recording
from tofmap.registration.methods import RegistrationConfig
from tofmap.registration.kiss import kiss_source
from tofmap.mapping.build import MapConfig
from tofmap.registration.pipeline import register_recording
from tofmap.run_files import write_run
from tofmap.sim import simulate

FRAMES = 24


def navdata_cut(rec_path, out, keep_until_s: float):
    """A copy of recording ``rec_path`` in ``out`` whose navdata.txt ends at
    ``keep_until_s`` (navdata clock, s); the original is left as it is."""
    shutil.copytree(rec_path, out)
    lines = (rec_path / "navdata.txt").read_text().splitlines()
    kept = [lines[0]] + [ln for ln in lines[1:] if float(ln.split(":")[0]) <= keep_until_s]
    (out / "navdata.txt").write_text("\n".join(kept) + "\n")
    return out


@pytest.fixture(scope="module")
def half_nav(tmp_path_factory):
    """A short simulated hallway whose navdata covers the first half of its frames only."""
    root = tmp_path_factory.mktemp("notes")
    full = simulate("hallway", root / "full", seed=3, frames=FRAMES, still_s=1.0)
    t = open_recording(full).frames.timestamps
    return navdata_cut(full, root / "half", float(t[FRAMES // 2 - 1] + t[FRAMES // 2]) / 2)


def test_method_1_refuses_frames_the_navigation_does_not_cover(half_nav, tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["register", str(half_nav), "-o", str(tmp_path / "out"), "--method", "1"])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert str(half_nav) in err and "method 1 (navigation only)" in err
    assert f"covers {FRAMES // 2} of {FRAMES} frames" in err
    assert f"{FRAMES // 2} after its end (frames {FRAMES // 2}–{FRAMES - 1}," in err
    assert "--method 4" in err
    assert not (tmp_path / "out" / "frames.csv").exists()


def _source_counts(note: str) -> dict[str, int]:
    """{source: count} of the "frame poses" note: "frame poses (...): a 3 (frames 0–2); b 1 (frame 3)"."""
    counts = {}
    for part in note.split(": ", 1)[1].split("; "):
        head = part[:part.rindex(" (frame")]
        source, count = head.rsplit(" ", 1)
        counts[source] = int(count)
    return counts


@pytest.mark.parametrize("method", [2, 3, 4])
def test_notes_state_each_frames_pose_source_as_frames_csv_does(half_nav, tmp_path, method):
    """Methods 2–4 register the frames after the navigation's end by ICP; the notes count
    each pose source exactly as frames.csv's ``source`` column, name the uncovered
    frames, and claim nothing else."""
    rec = open_recording(half_nav)
    cfg, map_cfg = RegistrationConfig(method=method), MapConfig(map="voxel", mesh="none")
    summary = write_run(tmp_path, register_recording(rec, cfg, map_cfg, progress=False), rec, cfg, map_cfg, 0.0)
    frames = pd.read_csv(tmp_path / "frames.csv")
    notes = json.loads((tmp_path / "summary.json").read_text())["notes"]
    assert notes == summary["notes"]
    (poses,) = [n for n in notes if n.startswith("frame poses")]
    assert _source_counts(poses) == frames["source"].value_counts().to_dict()
    (coverage,) = [n for n in notes if "the navigation covers" in n]
    half = FRAMES // 2
    assert f"covers {half} of {FRAMES} frames" in coverage and f"after its end (frames {half}–{FRAMES - 1}," in coverage
    assert set(frames["source"][half:]) == {"icp" if method == 3 else "icp (no navigation)"}


def test_kiss_icp_frames_without_the_navigation_prior_say_so():
    covered = np.array([False, True, True, False, True])
    priors = np.zeros((5, 4, 4))
    assert [kiss_source(priors, covered, k) for k in range(5)] == \
        ["kiss-icp (no navigation)", "kiss-icp (no navigation motion)", "kiss-icp (navigation prior)",
         "kiss-icp (no navigation)", "kiss-icp (no navigation motion)"]
    assert kiss_source(None, covered, 2) == "kiss-icp"


# -- tofmap info: missing frame files, navdata over part of the frames --------------------

def test_info_names_missing_frame_files_and_the_frames_outside_the_navdata(half_nav, tmp_path, capsys):
    """Frame files listed but not on disk (found by stat: no frame is decoded but the
    first) and the frames after the navdata's end, counted with the recording's known
    camera clock offset, in the text and in --json."""
    rec_path = tmp_path / "rec"
    shutil.copytree(half_nav, rec_path)
    toml = rec_path / "recording.toml"
    toml.write_text(toml.read_text().replace("camera_offset_s = 0.0\n", "camera_offset_s = 0.5\n", 1))
    for name in ("000003.npz", "000009.npz"):
        (rec_path / "frames" / name).unlink()
    rec = open_recording(rec_path)
    s = summarise(rec)
    assert s["frames"]["missing_files"] == {"files": 2, "frames": 2,
                                            "first": ["frames/000003.npz", "frames/000009.npz"]}
    cov = s["navdata"]["coverage"]
    t = rec.frames.timestamps
    nav_start, nav_end = float(rec.navdata.t[0]) + 0.5, float(rec.navdata.t[-1]) + 0.5   # on the camera clock
    before, after = int((t < nav_start).sum()), int((t > nav_end).sum())
    assert before == 2 and 0 < after < FRAMES // 2      # the offset moved the navdata later
    assert cov["time_offset_s"] == 0.5 and cov["navigation_end_s"] == pytest.approx(nav_end)
    assert cov["covered"] == FRAMES - before - after
    assert cov["uncovered"]["before"]["frame_runs"] == [[0, 1]]
    assert cov["uncovered"]["after"]["frame_runs"] == [[FRAMES - after, FRAMES - 1]]
    text = format_summary(s)
    assert "2 frame files listed in the frame index are not on disk (2 of 24 frames): frames/000003.npz, " \
           "frames/000009.npz" in text
    assert f"covers {FRAMES - before - after} of {FRAMES} frames" in text and "time offset +0.500 s" in text
    assert "2 before its start (frames 0–1, 0.00–0.20 s)" in text
    assert f"{after} after its end (frames {FRAMES - after}–{FRAMES - 1}, " in text
    main(["info", str(rec_path), "--json"])
    assert json.loads(capsys.readouterr().out)["navdata"]["coverage"] == cov


# -- tofmap report: a run folder whose files are cut short or garbage -----------------------

@pytest.fixture(scope="module")
def run_folder(half_nav, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    rec = open_recording(half_nav)
    cfg, map_cfg = RegistrationConfig(method=4), MapConfig(map="voxel", mesh="none")
    write_run(out, register_recording(rec, cfg, map_cfg, progress=False), rec, cfg, map_cfg, 0.0)
    (out / "evaluation.json").write_text(json.dumps({"ate_rmse_m": 0.01, "rpe_trans_rmse_m": 0.01,
                                                     "rpe_rot_rmse_deg": 0.1, "frames_evaluated": FRAMES}))
    return out


def _cut_mid_line(b: bytes) -> bytes:
    return b[:b.rindex(b"\n", 0, len(b) - 1) + 12]


@pytest.mark.parametrize("name, corrupt, said", [
    ("frames.csv", _cut_mid_line, f"frames.csv, line {FRAMES + 1}, field "),
    ("frames.csv", lambda b: b[:b.index(b"\n") + 1], "frames.csv: the table has a header but no rows"),
    ("frames.csv", lambda b: b.replace(b"\n1,", b"\nx,", 1), "frames.csv, line 3, field 'frame': not a number: 'x'"),
    ("frames.csv", lambda b: bytes(range(256)) * 4, "frames.csv: not a readable CSV table"),
    ("nav_states.csv", _cut_mid_line, "nav_states.csv, line "),
    ("summary.json", lambda b: b[:len(b) // 2], "summary.json, line "),
    ("summary.json", lambda b: bytes(range(256)), "summary.json: not a text file"),
    ("trajectory.tum", lambda b: b[:len(b) // 2], "trajectory.tum, line "),
    ("trajectory.tum", lambda b: b[:b.index(b"\n") + 1], "trajectory.tum: no poses"),
    ("evaluation.json", lambda b: b[:len(b) // 2], "evaluation.json, line 1: not valid JSON"),
])
def test_report_on_a_damaged_run_says_which_file_in_one_line(run_folder, tmp_path, capsys, name, corrupt, said):
    out = tmp_path / "run"
    shutil.copytree(run_folder, out)
    (out / name).write_bytes(corrupt((out / name).read_bytes()))
    with pytest.raises(SystemExit) as stop:
        main(["report", str(out)])
    err = capsys.readouterr().err.strip()
    assert stop.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"tofmap: error: {out / name}") and said in err, err
