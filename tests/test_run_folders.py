"""Runs a user can trust: outputs never touch inputs, a run folder holds one whole run
or nothing (interrupted, killed, re-run, run twice at once, on a full disk), derived
files are checked against their run, and the same input gives the same bytes.

Interrupts are deterministic: a subprocess runs the CLI with one library function
wrapped so that the process signals itself when that function is reached."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.runfolder import folder_lock, refuse_inputs, run_folder
from tofmap.sim import simulate

REPO = Path(__file__).resolve().parents[1]

#: run the CLI with ``MODULE.NAME`` (a function, or Class.method) wrapped: after AFTER
#: calls it sends SIGNAL to its own process, or for "WAIT" writes the file READY and
#: waits until the file GO exists
HOOK = r"""
import importlib, os, signal, sys, time
target, action, after = sys.argv[1], sys.argv[2], int(sys.argv[3])
module_name, _, attr = target.partition(":")
owner = importlib.import_module(module_name)
*path, name = attr.split(".")
for part in path:
    owner = getattr(owner, part)
original = getattr(owner, name)
calls = [0]
def hooked(*args, **kwargs):
    calls[0] += 1
    if calls[0] > after:
        if action.startswith("WAIT:"):
            ready, go = action[5:].split(",")
            open(ready, "w").close()
            for _ in range(12000):  # at most 10 minutes
                if os.path.exists(go):
                    break
                time.sleep(0.05)
        else:
            os.kill(os.getpid(), getattr(signal, action))
            time.sleep(0.5)  # SIGKILL ends the process here; SIGINT raises KeyboardInterrupt here
    return original(*args, **kwargs)
setattr(owner, name, hooked)
from tofmap.cli import main
main(sys.argv[4:])
"""

#: where a register run is stopped: navigation, registration (the 4th frame), export (map.ply and .pcd written)
STAGES = {"navigation": ("tofmap.registration.pipeline:estimate_navigation", 0),
          "registration": ("tofmap.registration.registrar:Registrar.add", 3),
          "export": ("tofmap.run_files:write_meshes", 0)}


def tofmap_hooked(target: str, action: str, after: int, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", HOOK, target, action, str(after), *map(str, args)],
                          capture_output=True, text=True, timeout=240, cwd=REPO)


def tofmap(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tofmap.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=240, cwd=REPO)


def exit_code(*args) -> int:
    """The CLI in this process; its exit code."""
    try:
        main([str(a) for a in args])
    except SystemExit as exc:
        return exc.code
    return 0


def run_cli(capsys, *args) -> tuple[int, str, str]:
    """The CLI in this process: exit code, stdout, stderr."""
    code = exit_code(*args)
    out, err = capsys.readouterr()
    return code, out, err


def digest(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative name → SHA-256)."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(out: Path) -> list[str]:
    """Temporary folders of runs into ``out`` beside it."""
    return sorted(p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.tofmap-"))


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    """A short simulated recording (12 frames) with navdata and ground truth."""
    return simulate("workspace", tmp_path_factory.mktemp("rec") / "rec", seed=4, frames=12, still_s=2,
                    config=None)


@pytest.fixture(scope="module")
def finished(rec, tmp_path_factory) -> Path:
    """A whole register run of ``rec``, evaluated."""
    out = tmp_path_factory.mktemp("runs") / "done"
    assert exit_code("register", rec, "-o", out, "--method", "4") == 0
    assert exit_code("evaluate", out) == 0
    return out


@pytest.fixture
def pristine(rec) -> dict[str, str]:
    before = digest(rec)
    yield before
    assert digest(rec) == before, "an input was modified"


# ------------------------------------------------------------------ outputs never touch inputs
@pytest.mark.parametrize("args, said", [
    (["calibrate", "{rec}", "-o", "{rec}/navdata.txt"], "ending in .toml"),
    (["calibrate", "{rec}", "-o", "{rec}/calib.toml"], "inside the input"),
    (["nav", "{rec}", "-o", "{rec}", "--states", "navdata.txt"], "--states"),
    (["nav", "{rec}", "-o", "{rec}"], "the output is an input"),
    (["nav", "{rec}", "-o", "{rec}/nav"], "inside the input"),
    (["register", "{rec}", "-o", "{rec}"], "the output is an input"),
    (["register", "{rec}", "-o", "{rec}/frames"], "inside the input"),
    (["register", "{rec}", "-o", "{rec}/.."], "holds the input"),
    (["register", "{rec}", "-o", "{tmp}/out", "--calibration", "{tmp}/out/calib.toml"], "holds the input"),
    (["report", "{finished}", "-o", "{rec}/navdata.txt"], "an HTML file name"),
    (["report", "{finished}", "-o", "{finished}/summary.json"], "an HTML file name"),
    (["report", "{finished}", "-o", "{tmp}/link.html", "--overwrite"], "the output is an input"),
    (["calibrate", "{rec}", "-o", "{tmp}/link.toml", "--overwrite"], "inside the input"),
    (["simulate", "workspace", "{rec}", "--frames", "2"], "output folder exists"),
])
def test_outputs_onto_inputs_are_refused(capsys, rec, finished, pristine, tmp_path, args, said):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "calib.toml").write_text("")
    os.symlink(finished / "summary.json", tmp_path / "link.html")   # a symlink onto the run's summary
    os.symlink(rec / "navdata.txt", tmp_path / "link.toml")          # and onto the recording's navdata
    run_before = digest(finished)
    code, _, err = run_cli(capsys, *[a.format(rec=rec, finished=finished, tmp=tmp_path) for a in args])
    assert code == 2 and said in err and "Traceback" not in err
    assert digest(finished) == run_before


def test_refuse_inputs_resolves_symlinks(tmp_path):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "navdata.txt").write_text("x")
    os.symlink(tmp_path / "rec", tmp_path / "alias")
    with pytest.raises(TofmapError, match="inside the input"):
        refuse_inputs(tmp_path / "alias" / "out", [tmp_path / "rec"])
    with pytest.raises(TofmapError, match="is an input"):
        refuse_inputs(tmp_path / "alias" / "navdata.txt", [tmp_path / "rec" / "navdata.txt"])
    refuse_inputs(tmp_path / "elsewhere", [tmp_path / "rec"])


# ------------------------------------------------------------------ a run folder is a unit
def test_rerun_is_refused_then_replaces_the_whole_folder(capsys, rec, finished, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = digest(out)
    code, _, err = run_cli(capsys, "register", rec, "-o", out, "--method", "1")
    assert code == 2 and "--overwrite" in err and digest(out) == before
    code, _, err = run_cli(capsys, "register", rec, "-o", out, "--method", "1", "--overwrite")
    assert code == 0, err
    assert not (out / "evaluation.json").exists() and not (out / "trajectory_top.png").exists()
    assert json.loads((out / "summary.json").read_text())["method"] == 1
    assert leftovers(out) == []


def test_overwrite_never_replaces_a_folder_tofmap_did_not_write(capsys, rec, tmp_path):
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "holiday.jpg").write_bytes(b"\xff\xd8")
    code, _, err = run_cli(capsys, "register", rec, "-o", mine, "--overwrite")
    assert code == 2 and "not a tofmap run" in err
    assert [p.name for p in mine.iterdir()] == ["holiday.jpg"]


@pytest.mark.slow
@pytest.mark.parametrize("stage", list(STAGES))
@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_interrupted_run_leaves_nothing(rec, tmp_path, stage, sig):
    out = tmp_path / "run"
    target, after = STAGES[stage]
    r = tofmap_hooked(target, sig, after, "register", rec, "-o", out, "--method", "4")
    if sig == "SIGINT":
        assert r.returncode == 130 and "interrupted" in r.stderr and "Traceback" not in r.stderr
        assert leftovers(out) == []
    else:
        assert r.returncode == -signal.SIGKILL
        assert [n for n in leftovers(out) if "tmp" in n], "the kill should have left a temporary folder"
    assert not out.exists(), "an interrupted first run must leave no run folder"
    with run_folder(out) as tmp:   # the next run into the folder removes the killed run's temporary
        (tmp / "summary.json").write_text("{}")
    assert leftovers(out) == [] and (out / "summary.json").exists()


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_rerun_killed_during_export_keeps_the_earlier_run_whole(rec, finished, tmp_path, sig):
    out = tmp_path / "run"
    shutil.copytree(finished, out)
    before = digest(out)
    target, after = STAGES["export"]
    r = tofmap_hooked(target, sig, after, "register", rec, "-o", out, "--method", "1", "--overwrite")
    assert r.returncode in (130, -signal.SIGKILL)
    assert digest(out) == before   # the earlier run, evaluation included, untouched


@pytest.mark.slow
def test_a_second_run_into_the_same_folder_is_refused(rec, tmp_path):
    out, ready, go = tmp_path / "run", tmp_path / "ready", tmp_path / "go"
    first = subprocess.Popen([sys.executable, "-c", HOOK, STAGES["registration"][0], f"WAIT:{ready},{go}", "2",
                              "register", str(rec), "-o", str(out), "--method", "4"],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(2400):            # until the first run is inside its registration
            if ready.exists() or first.poll() is not None:
                break
            time.sleep(0.05)
        assert ready.exists(), first.communicate()[1]
        second = tofmap("register", rec, "-o", out, "--method", "3")
        assert second.returncode == 2 and f"another tofmap process (pid {first.pid})" in second.stderr
        go.touch()
        _, err = first.communicate(timeout=240)
    finally:
        go.touch()
        if first.poll() is None:
            first.kill()
    assert first.returncode == 0, err
    assert json.loads((out / "summary.json").read_text())["method"] == 4
    assert leftovers(out) == []


def test_lock_is_held_and_released(tmp_path):
    out = tmp_path / "run"
    with folder_lock(out):
        with pytest.raises(TofmapError, match=f"pid {os.getpid()}"):
            with run_folder(out):
                pass
    with run_folder(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert (out / "a.txt").read_text() == "a" and leftovers(out) == []


def test_killed_simulate_leaves_a_temporary_that_the_next_run_removes(tmp_path):
    out = tmp_path / "sim"
    r = tofmap_hooked("tofmap.sim.record:write_npz_frame", "SIGKILL", 2, "simulate", "workspace", out,
                      "--frames", "6", "--still", "1")
    assert r.returncode == -signal.SIGKILL and not out.exists()
    assert len(leftovers(out)) == 1
    simulate("workspace", out, frames=2, still_s=1)
    assert leftovers(out) == [] and (out / "recording.toml").exists()


def test_a_live_runs_temporary_is_kept(tmp_path):
    out = tmp_path / "run"
    alive = tmp_path / f".run.tofmap-tmp-{os.getppid()}-abcdef"   # a running process's
    dead = tmp_path / ".run.tofmap-tmp-999999999-abcdef"
    alive.mkdir()
    dead.mkdir()
    with run_folder(out):
        pass
    assert alive.exists() and not dead.exists()


# ------------------------------------------------------------------ every write is checked
def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


@pytest.mark.slow
def test_full_disk_leaves_nothing_under_final_names(rec, tmp_path):
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "1m"):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount); the injected ENOSPC tests cover it")
    try:
        out = disk / "run"
        r = tofmap("register", rec, "-o", out, "--method", "4")
        assert r.returncode == 2 and "Traceback" not in r.stderr
        line = r.stderr.strip().splitlines()[-1]
        assert "no space left on the device" in line and f"{out}/" in line and ".tmp" not in line
        assert sorted(p.name for p in disk.iterdir()) == [], "nothing may be left on the full disk"
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


class _FullDisk:
    """A file whose writes fail as on a full disk."""

    def __init__(self, path, *args, **kwargs):
        self._f = open(path, *args, **kwargs)

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


def test_injected_enospc_names_the_final_file(tmp_path, monkeypatch):
    import numpy as np
    import open3d as o3d

    import tofmap.export as export

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
    monkeypatch.setattr(export, "open", _FullDisk, raising=False)
    with pytest.raises(TofmapError) as err:
        export.write_point_cloud(tmp_path / "map.ply", cloud)
    assert str(err.value).startswith(f"{tmp_path / 'map.ply'}: could not write: no space left on the device")
    assert list(tmp_path.iterdir()) == []


def test_short_write_is_caught(tmp_path, monkeypatch):
    """A file that ends up shorter than what was written (a device that drops data)."""
    import numpy as np
    import open3d as o3d

    import tofmap.export as export

    class Short(_FullDisk):
        def write(self, data):
            return self._f.write(data[:-8] if len(data) > 100 else data)

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
    monkeypatch.setattr(export, "open", Short, raising=False)
    with pytest.raises(TofmapError, match="bytes were written"):
        export.write_point_cloud(tmp_path / "map.ply", cloud)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------ derived files match their run
def test_evaluation_of_another_run_is_flagged(capsys, rec, finished, tmp_path):
    from tofmap import load_run

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(finished, a)
    assert load_run(a).evaluation is not None and load_run(a).stale == []
    assert run_cli(capsys, "register", rec, "-o", b, "--method", "1")[0] == 0
    shutil.copy(a / "evaluation.json", b / "evaluation.json")       # another run's evaluation
    run = load_run(b)
    assert run.evaluation is None and "evaluation.json" in run.stale[0]
    code, _, err = run_cli(capsys, "report", b)
    page = (b / "report.html").read_text()
    assert code == 0 and "not this run" in page and "not shown: evaluation.json" in page
    assert json.loads((a / "evaluation.json").read_text())["ate_rmse_m"] is not None
    assert str(load_run(a).evaluation.ate_rmse_m) not in page


# ------------------------------------------------------------------ the same input, the same bytes
@pytest.mark.slow
def test_identical_runs_give_identical_files(capsys, rec, finished, tmp_path):
    out = tmp_path / "again"
    assert run_cli(capsys, "register", rec, "-o", out, "--method", "4")[0] == 0
    names = ["trajectory.tum", "map.ply", "map.pcd", "mesh.ply", "mesh.obj", "mesh.glb", "frames.csv",
             "nav_states.csv", "nav_trajectory.tum"]
    for name in names:
        assert (out / name).read_bytes() == (finished / name).read_bytes(), name


# ------------------------------------------------------------------ recordings and other commands' runs
def test_a_recording_is_never_replaced(capsys, rec, finished, tmp_path):
    victim = tmp_path / "victim"
    shutil.copytree(rec, victim)
    (victim / ".tofmap-run").unlink()          # a recording as its owner has it
    before = digest(victim)
    for args in (["register", rec, "-o", victim, "--overwrite"], ["demo", "-o", victim],
                 ["simulate", "workspace", victim, "--frames", "2", "--overwrite"]):
        code, _, err = run_cli(capsys, *args)
        assert code == 2 and ("holds a recording" in err or "output folder exists" in err), (args, err)
    assert digest(victim) == before
    run = tmp_path / "run"                      # another command's run: demo does not replace it
    shutil.copytree(finished, run)
    code, _, err = run_cli(capsys, "demo", "-o", run)
    assert code == 2 and "--overwrite" in err and digest(run) == digest(finished)


def test_simulate_overwrite_replaces_its_own_recording(capsys, tmp_path):
    out = tmp_path / "sim"
    assert exit_code("simulate", "workspace", out, "--frames", "2", "--still", "1") == 0
    assert exit_code("simulate", "workspace", out, "--frames", "3", "--still", "1", "--overwrite") == 0
    assert len((out / "frames" / "frames.txt").read_text().split("\n")) >= 3 and leftovers(out) == []


def test_a_disk_with_no_space_at_all_names_the_output(rec, tmp_path):
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "1m"):
        pytest.skip("cannot mount a small tmpfs here (needs root and mount)")
    try:
        with pytest.raises(OSError):
            with open(disk / "fill", "wb") as fh:
                for _ in range(2000):
                    fh.write(b"\0" * 1024)
        for args in (["register", rec, "-o", disk / "run"], ["nav", rec, "-o", disk / "nav"]):
            r = tofmap(*args)
            assert r.returncode == 2 and "Traceback" not in r.stderr
            assert f"{args[3]}: could not write: no space left on the device" in r.stderr
        assert sorted(p.name for p in disk.iterdir()) == ["fill"], "no lock or temporary left"
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_report_of_another_run_is_flagged(capsys, finished, tmp_path):
    from tofmap import load_run

    run = tmp_path / "run"
    shutil.copytree(finished, run)
    assert run_cli(capsys, "report", run)[0] == 0
    assert load_run(run).stale == []
    lines = (run / "trajectory.tum").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if not ln.startswith("#"))
    fields = lines[k].split()
    fields[1] = "9.9"
    lines[k] = " ".join(fields)
    (run / "trajectory.tum").write_text("\n".join(lines) + "\n")
    assert any(x.startswith("report.html") for x in load_run(run).stale)
    assert run_cli(capsys, "report", run)[0] == 0   # made again: this run's
    assert not any(x.startswith("report.html") for x in load_run(run).stale)


@pytest.mark.parametrize("module, raised", [
    ("tofmap.sim.record", "KeyboardInterrupt"),
    ("open3d", "ImportError('initialization failed') from KeyboardInterrupt()"),  # open3d's own form
])
def test_ctrl_c_while_the_libraries_load(tmp_path, module, raised):
    """An interrupt during the CLI's imports (the first ~2 s of every command)."""
    code = ("import sys\n"
            "class Interrupt:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            f"        if name == {module!r}:\n"
            f"            raise {raised}\n"
            "sys.meta_path.insert(0, Interrupt())\n"
            "from tofmap.cli import main\n"
            "main(['info', '.'])\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 130 and r.stderr.strip() == "interrupted"


def test_an_incomplete_calibration_file_names_what_is_missing(capsys, rec, tmp_path):
    (tmp_path / "calib.toml").write_text("")
    code, _, err = run_cli(capsys, "nav", rec, "-o", tmp_path / "nav", "--calibration", tmp_path / "calib.toml")
    assert code == 2 and "still_start_s, still_end_s, rate_hz missing" in err and "__init__" not in err



def test_the_folder_of_a_recording_given_as_a_file_is_not_written(capsys, tmp_path):
    """An ardrone_autonomy .mat is read with its folder (recording.toml, ground truth):
    outputs inside that folder are refused."""
    flight = tmp_path / "flights" / "flight.mat"
    flight.parent.mkdir()
    flight.write_bytes(b"")    # refused before it is read
    for args in (["nav", flight, "-o", flight.parent / "out"], ["register", flight, "-o", flight.parent / "out"],
                 ["calibrate", flight, "-o", flight.parent / "calib.toml"]):
        code, _, err = run_cli(capsys, *args)
        assert code == 2 and "inside the input" in err, (args, err)
    assert sorted(p.name for p in flight.parent.iterdir()) == ["flight.mat"]


def test_a_navdata_profile_file_is_an_input(capsys, rec, tmp_path):
    """--navdata-profile FILE is never replaced or written: not by --overwrite of the run
    folder that holds it, not as calibrate's output."""
    code, _, err = run_cli(capsys, "nav", rec, "-o", tmp_path / "nav")
    assert code == 0, err
    profile = tmp_path / "nav" / "my_logger.toml"
    profile.write_text("[profile]\nname = 'mine'\n")
    code, _, err = run_cli(capsys, "nav", rec, "-o", tmp_path / "nav", "--overwrite", "--navdata-profile", profile)
    assert code == 2 and "holds the input" in err and profile.exists()
    code, _, err = run_cli(capsys, "calibrate", rec, "-o", profile, "--overwrite", "--navdata-profile", profile)
    assert code == 2 and profile.read_text() == "[profile]\nname = 'mine'\n", err
