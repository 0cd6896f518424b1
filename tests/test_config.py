"""The configuration of ``tofmap register`` (tofmap.config): TOML read and written, a
run's config.toml reproducing its trajectory, options overriding the file, and the
checks made when a configuration is loaded."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from tofmap.cli import main
from tofmap.config import CONFIG_FILE, RunConfig
from tofmap.errors import TofmapError
from tofmap.graph.loops import LoopConfig
from tofmap.graph.optimise import GraphConfig
from tofmap.read.config import ReadConfig
from tofmap.registration.methods import RegistrationConfig
from tofmap.mapping.build import MapConfig

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"


def register(*args) -> None:
    main(["register", str(DEMO), *map(str, args)])


def test_a_runs_config_toml_reproduces_its_trajectory(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    register("-o", first, "--method", "3", "--max-frames", "30", "--knn-k", "2", "--mesh", "none", "--las", "none")
    summary = json.loads((first / "summary.json").read_text())
    assert CONFIG_FILE in summary["files"]
    written = (first / CONFIG_FILE).read_text()
    assert written.startswith("# tofmap ") and "# command: tofmap register" in written
    config = RunConfig.load(first / CONFIG_FILE)
    assert config.registration.method == 3 and config.read.max_frames == 30
    assert config.registration.frames.knn_k == 2 and config.map.mesh == "none"

    register("-o", second, "--config", first / CONFIG_FILE)
    assert (second / "trajectory.tum").read_bytes() == (first / "trajectory.tum").read_bytes()
    assert RunConfig.load(second / CONFIG_FILE) == config


def test_every_field_goes_through_toml_and_back(tmp_path):
    config = RunConfig(global_graph=True, calibration=str(tmp_path / "calib.toml"),
                       read=ReadConfig(topics={"frames": "/points"}, max_frames=12, stride=2),
                       registration=RegistrationConfig(method=4, nav_gate_quantile=None, time_offset_s=-0.25),
                       graph=GraphConfig(loop_chi2=30.5, loops=LoopConfig(icp_distances_m=(0.2, 0.1))),
                       map=MapConfig(map="voxel", voxel_m=0.05))
    config.write(tmp_path / CONFIG_FILE, command="tofmap register REC -o OUT")
    text = (tmp_path / CONFIG_FILE).read_text()
    assert 'nav_gate_quantile = "none"' in text and "loop_chi2 = 30.5" in text
    assert RunConfig.load(tmp_path / CONFIG_FILE) == config
    assert set(RunConfig().to_dict()) == set(RunConfig.load(tmp_path / CONFIG_FILE).to_dict())


def test_relative_paths_in_a_file_are_taken_from_its_folder(tmp_path):
    (tmp_path / "run.toml").write_text('calibration = "calib/calib.toml"\n')
    assert RunConfig.load(tmp_path / "run.toml").calibration == str(tmp_path / "calib" / "calib.toml")


@pytest.mark.parametrize("text, named", [
    ("[map]\nvoxel = 0.05\n", ["unknown key 'voxel'", "[map]", "voxel_m"]),           # unknown key
    ("[registration.icp]\nhuber = 0.1\n", ["unknown key 'huber'", "[registration.icp]", "huber_m"]),
    ('[map]\nmap = "octree"\n', ["[map] map", '"octree"', "tsdf, voxel"]),              # no such choice
    ('[registration]\nbackend = "icp"\n', ["[registration] backend", "open3d, kiss-icp"]),
    ('[registration]\naligner = "gicp"\n', ["[registration] aligner", "small-gicp, open3d"]),
    ('[registration]\naligner = "small-gicp"\n[registration.icp]\nhuber_m = 0.1\n',
     ["[registration.icp] huber_m", 'registration.aligner = "open3d"']),
    ("[registration.icp]\ngicp_neighbours = 20\n", ["[registration.icp] gicp_neighbours",
                                                    'registration.aligner = "small-gicp"']),
    ('[registration]\nmethod = 3\nbackend = "kiss-icp"\naligner = "small-gicp"\n',
     ["[registration] aligner", 'backend = "open3d"']),
    ("[registration.icp]\ngicp_threads = 0\n", ["[registration.icp] gicp_threads", "must be > 0"]),
    ("[map]\nvoxel_m = 0.05\n", ["[map] voxel_m", 'map.map = "voxel"']),                # not applicable
    ("[registration]\nnav_weight = 0.25\n", ["[registration] nav_weight", "registration.method = 2"]),
    ('[registration]\nmethod = 1\nbackend = "kiss-icp"\n', ["[registration] backend", "method = 3 or 4"]),
    ('[registration]\nmethod = 3\ntilt_prior = "keep"\n', ["[registration] tilt_prior", "method = 4"]),
    ("[graph.walls]\nenabled = false\n", ["[graph.walls] enabled", "global_graph = true"]),
    ('[registration]\nsegment = "100"\n', ["[registration] segment", "expected an integer"]),  # wrong type
    ("[registration]\nstitch = 1\n", ["[registration] stitch", "expected true or false"]),
    ("[registration]\nsegment = 1\n", ["[registration] segment", "out of range"]),
    ('[map]\nmap = "voxel"\nvoxel_m = nan\n', ["[map] voxel_m", "nan is out of range"]),      # not finite
    ("[registration]\nmethod = 2\nnav_weight = nan\n", ["[registration] nav_weight", "out of range"]),
    ("[registration.frames]\nknn_radius_m = inf\n", ["[registration.frames] knn_radius_m", "out of range"]),
    ("[navigation]\ngap_s = -1.0\n", ["[navigation] gap_s", "must be > 0"]),              # sizes and counts
    ("[registration.frames]\nmax_pixels = 0\n", ["[registration.frames] max_pixels", "must be > 0"]),
    ("[map]\ntsdf_voxel_m = 0.0\n", ["[map] tsdf_voxel_m", "must be > 0"]),
    ("[registration.icp]\nmax_iterations = -5\n", ["[registration.icp] max_iterations", "must be > 0"]),
    ("[registration.frames]\nmin_range_m = 5.0\n", ["[registration.frames] min_range_m", "below max_range_m"]),
    ("[read]\nrate_hz = -10.0\n", ["[read] rate_hz", "must be > 0"]),
    ("estimate_time_offset = true\n[registration]\ntime_offset_s = 0.1\n",
     ["[registration] time_offset_s", "exclude each other"]),
])
def test_a_file_that_cannot_run_is_refused_naming_the_file_and_key(tmp_path, text, named):
    path = tmp_path / "run.toml"
    path.write_text(text)
    with pytest.raises(TofmapError) as caught:
        RunConfig.load(path)
    assert str(caught.value).startswith(f"{path}: ")
    for part in named:
        assert part in str(caught.value)


def test_the_command_line_says_what_is_wrong_with_a_file_in_one_line(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text('[map]\nmap = "octree"\n')
    with pytest.raises(SystemExit) as caught:
        register("-o", tmp_path / "out", "--config", path)
    err = capsys.readouterr().err
    assert caught.value.code == 2 and err.strip() == f'tofmap: error: {path}: [map] map: no such choice "octree"; ' \
                                                     "known: tsdf, voxel"
    assert not (tmp_path / "out").exists()


def test_options_override_the_file_and_are_checked_with_it(tmp_path, capsys):
    path = tmp_path / "run.toml"
    path.write_text("[registration]\nmethod = 2\nnav_weight = 0.25\n")
    assert RunConfig.load(path).registration.nav_weight == 0.25
    with pytest.raises(SystemExit) as caught:
        register("-o", tmp_path / "out", "--config", path, "--method", "4")
    err = capsys.readouterr().err
    assert caught.value.code == 2 and f"{path}: [registration] nav_weight" in err and "method = 2" in err
    with pytest.raises(SystemExit) as caught:
        register("-o", tmp_path / "out", "--voxel", "0.05")
    assert caught.value.code == 2 and capsys.readouterr().err.strip() == "tofmap: error: --voxel needs --map voxel"


def test_a_configuration_made_in_python_is_checked_when_made():
    with pytest.raises(TofmapError) as caught:
        RunConfig(map=MapConfig(map="voxel", mesh="poisson", tsdf_voxel_m=0.05))
    assert caught.value.field == "map.tsdf_voxel_m"
    assert RunConfig(map=MapConfig(map="voxel", voxel_m=0.05)).map.voxel_m == 0.05


def test_the_public_entry_point_writes_what_the_command_writes(tmp_path):
    import tofmap

    register("-o", tmp_path / "cli", "--method", "3", "--max-frames", "20", "--mesh", "none", "--las", "none")
    config = tofmap.RunConfig(read=ReadConfig(max_frames=20), registration=RegistrationConfig(method=3),
                              map=MapConfig(mesh="none", las="none"))
    assert RunConfig.load(tmp_path / "cli" / CONFIG_FILE) == config
    summary = tofmap.register(config.read.open(DEMO, min_frames=2), config).write(tmp_path / "lib")
    # the navigation's files written during the run into one folder, the run written into another
    early = tofmap.register(config.read.open(DEMO, min_frames=2), config, nav_folder=tmp_path / "early")
    assert early.registration.nav.states is None
    early.write(tmp_path / "later")
    for name in ("trajectory.tum", "frames.csv", "nav_states.csv", "nav_trajectory.tum", "map.ply"):
        expected = (tmp_path / "cli" / name).read_bytes()
        assert (tmp_path / "lib" / name).read_bytes() == expected and (tmp_path / "later" / name).read_bytes() == expected
    assert summary["files"] == json.loads((tmp_path / "cli" / "summary.json").read_text())["files"]


def test_a_wrong_type_made_in_python_is_refused_naming_the_setting():
    with pytest.raises(TofmapError) as caught:
        RunConfig(registration=RegistrationConfig(segment="100"))
    assert caught.value.field == "registration.segment" and "expected an integer" in str(caught.value)


def test_a_configuration_made_in_python_is_checked_whole():
    with pytest.raises(TofmapError, match=r"\[read\] read .*expected a ReadConfig|read.*expected a ReadConfig"):
        RunConfig(read={"max_frames": 20})
    with pytest.raises(TofmapError, match="nav_weight.*out of range"):
        RunConfig(registration=RegistrationConfig(method=2, nav_weight=float("nan")))


def test_register_checks_a_configuration_changed_after_it_was_made():
    import tofmap
    from tofmap.read.recording import open_recording

    config = RunConfig()
    config.registration.nav_weight = 0.3  # method 4: does not apply
    with pytest.raises(TofmapError, match="nav_weight.*needs registration.method = 2"):
        tofmap.register(open_recording(DEMO), config)
    with pytest.raises(TofmapError, match="takes a RunConfig"):
        tofmap.register(open_recording(DEMO), {"read": {}})


def test_register_records_how_the_recording_was_read_and_refuses_another_read(tmp_path):
    import tofmap

    rec = ReadConfig(start=3, max_frames=12).open(DEMO)
    with pytest.raises(TofmapError, match=r"not how the recording was read"):
        tofmap.register(rec, RunConfig(read=ReadConfig(max_frames=5)))
    tofmap.register(rec, RunConfig(map=MapConfig(mesh="none", las="none"))).write(tmp_path / "py")
    config = RunConfig.load(tmp_path / "py" / CONFIG_FILE)
    assert (config.read.start, config.read.max_frames) == (3, 12)
    register("-o", tmp_path / "again", "--config", tmp_path / "py" / CONFIG_FILE)
    assert (tmp_path / "again" / "trajectory.tum").read_bytes() == (tmp_path / "py" / "trajectory.tum").read_bytes()


def test_a_control_character_in_the_command_line_keeps_config_toml_valid(tmp_path):
    RunConfig().write(tmp_path / CONFIG_FILE, command="tofmap register REC -o a\x01b\x7f")
    text = (tmp_path / CONFIG_FILE).read_text()
    assert "a\\x01b\\x7f" in text
    assert RunConfig.load(tmp_path / CONFIG_FILE) == RunConfig()


def test_a_clash_between_the_file_and_an_option_names_both(tmp_path, capsys):
    """A method-2 file run with --method 4: the file's nav_weight no longer applies, and the
    message says that the option made it so; an option that the file's method does not use
    names the file."""
    method_2, method_3 = tmp_path / "m2.toml", tmp_path / "m3.toml"
    method_2.write_text("[registration]\nmethod = 2\nnav_weight = 0.3\n")
    method_3.write_text("[registration]\nmethod = 3\n")
    for config, options, expected in [
            (method_2, ["--method", "4"], f"{method_2}: [registration] nav_weight: 0.3 (default 0.5) does not "
                                          "apply to this run: it needs registration.method = 2; --method on the "
                                          "command line changed that"),
            (method_3, ["--nav-weight", "0.4"], f"{method_3}: --nav-weight does not apply to this run, whose file "
                                                "says otherwise: it needs registration.method = 2")]:
        with pytest.raises(SystemExit) as caught:
            register("-o", tmp_path / "out", "--config", config, *options)
        err = capsys.readouterr().err
        assert caught.value.code == 2 and err.startswith(f"tofmap: error: {expected}"), err


def test_a_switch_the_file_turns_on_the_command_line_turns_off(tmp_path, capsys):
    """Every switch comes in a pair: --no-global over a file's global_graph = true, and an
    error naming the side of the pair given."""
    path = tmp_path / "run.toml"
    path.write_text("global_graph = true\n[registration]\nstitch = false\n")
    register("-o", tmp_path / "out", "--config", path, "--no-global", "--stitch", "--max-frames", "12",
             "--mesh", "none", "--las", "none")
    used = RunConfig.load(tmp_path / "out" / CONFIG_FILE)
    assert not used.global_graph and used.registration.stitch
    assert "loops.json" not in json.loads((tmp_path / "out" / "summary.json").read_text())["files"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as caught:
        register("-o", tmp_path / "bad", "--no-walls")
    assert caught.value.code == 2 and "--no-walls needs --global" in capsys.readouterr().err
