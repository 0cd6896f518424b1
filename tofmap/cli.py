"""The ``tofmap`` command line: a thin layer over the library."""
from __future__ import annotations

import functools
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tofmap.read.config import ReadConfig


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` was caused by a KeyboardInterrupt (its cause or context chain)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


try:
    import click

    from tofmap import __version__
    from tofmap.errors import TofmapError
    from tofmap.read.recording import FORMATS
    from tofmap.scan2d.read import FORMATS as SCAN_FORMATS
    from tofmap.config import CHOICES
    from tofmap.sim.record import SCENARIOS
except (KeyboardInterrupt, ImportError) as exc:  # Ctrl-C while the libraries load (~2 s); open3d
    if not _interrupted(exc):                      # turns it into an ImportError of its own
        raise
    sys.stderr.write("interrupted\n")
    sys.exit(130)

REC = click.Path(path_type=Path)


def _overwrite_option(f):
    return click.option("--overwrite", is_flag=True,
                        help="Replace an existing output (a run folder is replaced whole).")(f)


def _parse_topics(_ctx, _param, value):
    from tofmap.read.rosbag import parse_topics

    try:
        return parse_topics(value)
    except TofmapError as exc:
        raise click.BadParameter(exc.message) from None


def _recording_options(select: bool):
    """The options that say how to read REC: --format, --topics, --lenient,
    --navdata-profile and, with ``select``, --start, --max-frames, --stride and --rate.
    The command gets them as one ``reading`` (a ``ReadConfig``)."""
    def decorate(f):
        @functools.wraps(f)
        def command(*args, fmt, topics, lenient, navdata_profile, start=0, max_frames=None, stride=1,
                    rate_hz=None, **kwargs):
            from tofmap.read.config import ReadConfig

            reading = ReadConfig(format=fmt, topics=topics, lenient=lenient, navdata_profile=navdata_profile,
                                 rate_hz=rate_hz, start=start, max_frames=max_frames, stride=stride)
            return f(*args, reading=reading, **kwargs)

        options = [
            click.option("--format", "fmt", type=click.Choice(FORMATS), default=None,
                         help="Recording layout (default: detected from the files)."),
            click.option("--topics", default=None, callback=_parse_topics, metavar="ROLE=TOPIC,…",
                         help="ROS bag topics by role: frames, camera_info, navdata, imu, ground_truth (default: "
                              "found by message type; docs/recording.md)."),
            click.option("--lenient/--strict", default=False, show_default=True,
                         help="Skip and count malformed navdata lines, or stop at the first."),
            click.option("--navdata-profile", "navdata_profile", default=None, metavar="NAME|FILE",
                         help="Column profile of the navdata log: psdrone, ardrone-rostopic, tofmap, or a TOML "
                              "profile file (default: detected from its header; docs/recording.md)."),
        ]
        if select:
            options += [
                click.option("--start", type=int, default=0, show_default=True,
                             help="First frame to use (0-based); the navdata and ground truth are cut to the "
                                  "frames used."),
                click.option("--max-frames", type=int, default=None, help="Use at most N frames."),
                click.option("--stride", type=int, default=1, show_default=True,
                             help="Use every K-th frame from --start."),
                click.option("--rate", "rate_hz", type=float, default=None, metavar="HZ",
                             help="Frame rate of a folder of .ply/.pcd files named by index (000123.ply), Hz."),
            ]
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="tofmap")
def cli():
    """Registered 3D models of GPS-denied interiors from a ToF camera and drone navdata."""


@cli.command()
@click.argument("rec", type=REC)
@_recording_options(select=True)
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def info(rec: Path, reading: ReadConfig, as_json: bool):
    """Print what recording REC holds: streams, units, rates, frames, problems found."""
    from tofmap.inspect.recording import format_summary, summarise

    summary = summarise(reading.open(rec))
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


def _calibration_option(f):
    return click.option("--calibration", "calibration_path", type=REC, default=None,
                        help="calib.toml from `tofmap calibrate` (default: calibrate on the still start).")(f)


@cli.command()
@click.argument("rec", type=REC)
@click.option("-o", "--out", type=REC, required=True, help="Output folder.")
@click.option("--method", type=click.Choice(["complementary", "ekf"]), default="complementary", show_default=True)
@_calibration_option
@click.option("--states", "states_name", default="nav_states.csv", show_default=True,
              help="File name of the states table in OUT (.csv, or .parquet with pyarrow installed).")
@_recording_options(select=True)
@_overwrite_option
def nav(rec: Path, out: Path, method: str, calibration_path: Path | None, states_name: str, reading: ReadConfig,
        overwrite: bool):
    """Fuse REC's navdata into attitude, velocity and position; write them to OUT."""
    from tofmap.nav.calibration import Calibration
    from tofmap.nav.config import NavConfig
    from tofmap.nav.estimate import estimate_navigation
    from tofmap.nav_run import format_navigation_summary, write_navigation
    from tofmap.read.recording import recording_folder
    from tofmap.read.selection import SELECTION_FILE, write_selection
    from tofmap.runfolder import refuse_inputs, run_folder

    if Path(states_name).name != states_name or Path(states_name).suffix not in (".csv", ".parquet"):
        raise click.BadParameter(f"'{states_name}': a file name ending in .csv or .parquet (it is written in OUT)",
                                 param_hint="--states")
    inputs = [rec, recording_folder(rec), calibration_path, *reading.input_files()]
    refuse_inputs(out, inputs, replaces_folder=True)
    recording = reading.open(rec)
    if recording.navdata is None:
        raise TofmapError("the recording has no navdata", path=rec)
    calibration = Calibration.load(calibration_path) if calibration_path else None
    cfg = NavConfig(method=method)
    if calibration is not None:
        cfg = calibration.apply_to(cfg)
    with run_folder(out, inputs=inputs, overwrite=overwrite, command=_command_line()) as tmp:
        result = estimate_navigation(recording.navdata, cfg, calibration)
        summary = write_navigation(tmp, result, recording, cfg, states_name)
        if recording.selection is not None:
            write_selection(tmp / SELECTION_FILE, recording)
    for line in format_navigation_summary(summary):
        click.echo(line)
    selected = [SELECTION_FILE] if recording.selection is not None else []
    click.echo(f"wrote {out}/: " + ", ".join([states_name, "nav_trajectory.tum", "nav_summary.json", *summary["plots"],
                                              *selected]))


def _knn_options(f):
    f = click.option("--knn-radius", type=click.FloatRange(min=0, min_open=True), default=0.1, show_default=True,
                     help="KNN denoising radius T, m.")(f)
    return click.option("--knn-k", type=click.IntRange(min=0), default=3, show_default=True,
                        help="KNN denoising: neighbours needed within --knn-radius to keep a point (0: off).")(f)


def _frames_config(cfg, knn_k: int, knn_radius: float):
    """``cfg`` (a RegistrationConfig) with the KNN denoising of --knn-k/--knn-radius."""
    from dataclasses import replace

    return replace(cfg, frames=replace(cfg.frames, knn_k=knn_k, knn_radius_m=knn_radius))


@cli.command()
@click.argument("rec", type=REC)
@click.option("-o", "--out", type=REC, required=True, help="Output folder for the model.")
@click.option("--method", type=click.IntRange(1, 4), default=4, show_default=True,
              help="1 navigation only, 2 weighted navigation + ICP, 3 ICP only, 4 navigation then ICP.")
@click.option("--backend", type=click.Choice(CHOICES["registration.backend"]), default="open3d", show_default=True,
              help="ICP engine for methods 3 and 4: tofmap's registration with degeneracy handling "
                   "(open3d; its aligner --aligner), or KISS-ICP's odometry (fed the navigation's motion as its "
                   "prediction in method 4).")
@click.option("--aligner", type=click.Choice(CHOICES["registration.aligner"]), default="open3d",
              show_default=True,
              help="What registers frames to the local map and segments to each other: open3d's "
                   "point-to-plane ICP, or small_gicp's GICP (17-39 % faster for method 4; docs/registration.md, "
                   "\"The aligner\").")
@click.option("--nav-weight", type=click.FloatRange(0, 1), default=0.5, show_default=True,
              help="Method 2: weight W_n of the navigation (W_ICP = 1 − W_n).")
@click.option("--segment", type=click.IntRange(min=2), default=100, show_default=True,
              help="Frames per segment; consecutive segments are aligned by ICP.")
@click.option("--stitch/--no-stitch", default=True, show_default=True,
              help="Align consecutive segments to each other.")
@click.option("--time-offset", type=float, default=None,
              help="Camera clock − navdata clock, s (default: the recording's known offset).")
@click.option("--estimate-time-offset/--known-time-offset", default=False, show_default=True,
              help="Estimate the camera − navdata clock offset first (as `tofmap sync`) and register with it; "
                   "when it is not observable the known offset is used.")
@click.option("--global/--no-global", "global_graph", default=False, show_default=True,
              help="After registration, optimise a pose graph of keyframes with navigation, ICP, loop-closure "
                   "and wall-direction edges, and map at the corrected poses (docs/posegraph.md); also writes "
                   "loops.json. Off by default: it makes TUM's hand-held desk sequence worse, and costs 13-50 % "
                   "more time.")
@click.option("--walls/--no-walls", default=True, show_default=True,
              help="With --global: wall-direction edges (walls seen again, or parallel or perpendicular to "
                   "one seen before, fix the heading). For buildings whose walls are neither.")
@_knn_options
@click.option("--map", "map_kind", type=click.Choice(CHOICES["map.map"]), default="tsdf", show_default=True,
              help="Point map: the surface of a TSDF fused from the organised frames, or voxel means "
                   "(unorganised frames always give voxel means).")
@click.option("--voxel", type=click.FloatRange(min=0.001), default=0.02, show_default=True,
              help="Voxel size of a voxel map, m.")
@click.option("--tilt-prior", type=click.Choice(CHOICES["registration.tilt_prior"]), default="fuse", show_default=True,
              help="Method 4 with only an accelerometer: fuse its tilt with ICP by information, keep it "
                   "exactly, or use it for ICP's initial guess only.")
@click.option("--mesh", type=click.Choice(CHOICES["map.mesh"]), default="tsdf", show_default=True,
              help="tsdf: fused from the organised frames; poisson: from the map's points.")
@click.option("--las", "las_format", type=click.Choice(CHOICES["map.las"]), default="laz", show_default=True,
              help="The map also for surveying tools, the ToF amplitude as intensity: map.laz (compressed), "
                   "map.las, or neither.")
@click.option("--nav-method", type=click.Choice(CHOICES["navigation.method"]), default="complementary",
              show_default=True, help="Navigation fusion for methods 1, 2 and 4.")
@click.option("--config", "config_path", type=REC, default=None, metavar="FILE",
              help="A configuration file (TOML; a run's own config.toml reproduces it); options given here "
                   "override it (docs/runs.md).")
@_calibration_option
@_recording_options(select=True)
@_overwrite_option
def register(rec: Path, out: Path, config_path: Path | None, overwrite: bool, **_options):
    """Register REC's frames into a model: map, mesh and camera trajectory in OUT."""
    import time

    from tofmap import pipeline
    from tofmap.config import RunConfig
    from tofmap.read.recording import recording_folder
    from tofmap.run_files import format_run_summary
    from tofmap.runfolder import refuse_inputs, run_folder

    started = time.perf_counter()
    ctx = click.get_current_context()  # the options, read with their sources: those given override the file
    given = {name: REGISTER_OPTIONS[name] for name in _given(ctx, REGISTER_OPTIONS)}
    overrides = {key: _config_value(name, ctx.params[name]) for name, key in given.items()}
    names = {key: _option_flag(ctx, name) for name, key in given.items()}
    config = RunConfig.load(config_path, overrides, names) if config_path is not None else \
        RunConfig.from_dict({}, overrides, option_names=names)
    reading = config.read
    inputs = [rec, recording_folder(rec), config.calibration, config_path, *reading.input_files()]
    refuse_inputs(out, inputs, replaces_folder=True)
    recording = reading.open(rec, min_frames=2)
    with run_folder(out, inputs=inputs, overwrite=overwrite, command=_command_line()) as tmp:
        run = pipeline.register(recording, config, progress=True, nav_folder=tmp, started=started)
        summary = run.write(tmp, command=_command_line())
    if run.time_offset is not None:
        from tofmap.sync_offset import format_time_offset

        for line in format_time_offset(run.time_offset):
            click.echo(line)
    for line in format_run_summary(summary, out):
        click.echo(line)


#: register's options → the configuration's dotted keys (docs/runs.md, "The configuration of a run")
REGISTER_OPTIONS = {
    "method": "registration.method", "backend": "registration.backend", "aligner": "registration.aligner",
    "nav_weight": "registration.nav_weight",
    "segment": "registration.segment", "stitch": "registration.stitch", "time_offset": "registration.time_offset_s",
    "estimate_time_offset": "estimate_time_offset", "global_graph": "global_graph",
    "walls": "graph.walls.enabled", "knn_k": "registration.frames.knn_k",
    "knn_radius": "registration.frames.knn_radius_m", "map_kind": "map.map", "voxel": "map.voxel_m",
    "tilt_prior": "registration.tilt_prior", "mesh": "map.mesh", "las_format": "map.las",
    "nav_method": "navigation.method", "calibration_path": "calibration",
    "fmt": "read.format", "topics": "read.topics", "lenient": "read.lenient",
    "navdata_profile": "read.navdata_profile", "start": "read.start", "max_frames": "read.max_frames",
    "stride": "read.stride", "rate_hz": "read.rate_hz",
}


def _given(ctx: click.Context, names) -> list[str]:
    """Those of the parameters ``names`` the user gave (not left at their defaults)."""
    return [name for name in names
            if ctx.get_parameter_source(name) not in (None, click.core.ParameterSource.DEFAULT)]


def _option_flag(ctx: click.Context, name: str) -> str:
    """The flag the user gave for the parameter ``name`` (of a pair, the side given)."""
    param = next(p for p in ctx.command.params if p.name == name)
    flags = param.secondary_opts if param.secondary_opts and ctx.params[name] is False else param.opts
    return max(flags, key=len)


def _config_value(name: str, value):
    """An option's value as the configuration holds it (paths as strings)."""
    return str(value) if isinstance(value, Path) else value


@cli.command()
@click.argument("rec", type=REC)
@click.option("--max-lag", type=click.FloatRange(min=0, min_open=True), default=0.5, show_default=True,
              help="Search the known offset ± this, s.")
@click.option("--window", type=click.FloatRange(min=0, min_open=True), default=1.0, show_default=True,
              help="Rotations are compared over windows this long, s.")
@_knn_options
@_calibration_option
@_recording_options(select=True)
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def sync(rec: Path, max_lag: float, window: float, knn_k: int, knn_radius: float, calibration_path: Path | None,
         reading: ReadConfig, as_json: bool):
    """Estimate REC's camera − navdata clock offset (gyro against ICP odometry); report only."""
    from tofmap.nav.calibration import Calibration
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.sync_offset import TimeOffsetConfig, estimate_time_offset, format_time_offset

    recording = reading.open(rec, min_frames=2)
    calibration = Calibration.load(calibration_path) if calibration_path else None
    est = estimate_time_offset(recording, config=TimeOffsetConfig(window_s=window, max_lag_s=max_lag),
                               registration=_frames_config(RegistrationConfig(), knn_k, knn_radius),
                               calibration=calibration, progress=True)
    click.echo(json.dumps(est.to_dict(), indent=2) if as_json else "\n".join(format_time_offset(est)))


@cli.command()
@click.argument("out", type=REC)
@click.option("--ground-truth", "gt_path", type=REC, default=None,
              help="Ground-truth trajectory (TUM; default: the recording's, from OUT/summary.json).")
@click.option("--gt-frame", type=click.Choice(["auto", "body", "camera"]), default="auto", show_default=True,
              help="What the ground truth tracks; auto: 'world <- body' in its header means body.")
@click.option("--time-offset", type=float, default=None,
              help="Camera clock − ground-truth clock, s (default: the recording's known offset).")
@click.option("--no-plot", is_flag=True, help="Do not write trajectory_top.png.")
@click.option("--scene", type=REC, default=None,
              help="Mesh of the true surface (a simulated recording's scene.ply): adds the map's accuracy and "
                   "completeness.")
def evaluate(out: Path, gt_path: Path | None, gt_frame: str, time_offset: float | None, no_plot: bool,
             scene: Path | None):
    """Compare the trajectory in OUT (from `tofmap register`) with a ground truth: ATE, RPE, drift
    (and, with --scene, the map against the true surface)."""
    from tofmap.evaluation.run import evaluate_against_recording, format_evaluation
    from tofmap.runfolder import folder_lock

    with folder_lock(out):
        result = evaluate_against_recording(out, ground_truth=gt_path, gt_frame=gt_frame, time_offset=time_offset,
                                            scene=scene, plot=not no_plot)
    for line in format_evaluation(result):
        click.echo(line)
    click.echo(f"wrote {out}/evaluation.json" + ("" if no_plot else f", {out}/trajectory_top.png"))


@cli.command()
@click.argument("out", type=REC)
@click.option("-o", "--output", "html_path", type=REC, default=None, help="HTML file (default: OUT/report.html).")
@_overwrite_option
def report(out: Path, html_path: Path | None, overwrite: bool):
    """Write a self-contained HTML page of run OUT: summary, accuracy, plots, tables."""
    from tofmap.inspect.report import write_report
    from tofmap.runfolder import folder_lock, refuse_existing_file

    if html_path is not None and Path(html_path).resolve() != (Path(out) / "report.html").resolve():
        if Path(html_path).suffix.lower() not in (".html", ".htm"):
            raise click.BadParameter(f"'{html_path}': an HTML file name (.html)", param_hint="-o/--output")
        refuse_existing_file(html_path, overwrite, "report")
    with folder_lock(out):
        click.echo(f"wrote {write_report(out, html_path)}")


@cli.command()
@click.argument("rec", type=REC)
@click.option("-o", "--out", type=REC, required=True, help="Calibration file to write (calib.toml).")
@click.option("--still", "still", default=None, metavar="START:END",
              help="The still period, seconds from the first sample (default: detected).")
@click.option("--hold", "holds", multiple=True, metavar="START:END:YAW | START:END:ROLL:PITCH:YAW",
              help="A stretch of known attitude (s, degrees; yaw may be relative); repeat for each. "
                   "With holds, the weights x, w_tilt, w_yaw and the hard-iron offset are fitted.")
@_recording_options(select=False)
@_overwrite_option
def calibrate(rec: Path, out: Path, still: str | None, holds: tuple[str, ...], reading: ReadConfig, overwrite: bool):
    """Compute sensor biases, noise and Allan statistics from still recording REC."""
    from tofmap.nav.calibration import calibrate_still, fit_gyro_scale, format_calibration
    from tofmap.nav.fit import Hold, fit_to_holds
    from tofmap.read.recording import recording_folder
    from tofmap.runfolder import refuse_existing_file, refuse_inputs

    if Path(out).suffix.lower() != ".toml":
        raise click.BadParameter(f"'{out}': a calibration file name ending in .toml", param_hint="-o/--out")
    refuse_inputs(out, [rec, recording_folder(rec), *reading.input_files()])
    refuse_existing_file(out, overwrite, "calibration file")

    recording = reading.open(rec)
    nav_data = recording.navdata
    if nav_data is None:
        raise TofmapError("the recording has no navdata", path=rec)
    span = None
    if still:
        try:
            a, b = (float(v) for v in still.split(":"))
        except ValueError:
            raise TofmapError(f"--still '{still}': expected START:END in seconds") from None
        span = (nav_data.t[0] + a, nav_data.t[0] + b)
    cal = calibrate_still(nav_data.table, nav_data.rate_hz(), span)
    cal.gyro_scale = fit_gyro_scale(nav_data, cal) or None
    if holds:
        cal = fit_to_holds(nav_data, [Hold.parse(h) for h in holds], cal)
    cal.save(out)
    for line in format_calibration(cal, nav_data.t[0]):
        click.echo(line)
    click.echo(f"wrote {out}")


@cli.command()
@click.argument("scenario", type=click.Choice((*SCENARIOS, "replay")), metavar="SCENARIO|replay")
@click.argument("out", type=REC, metavar="OUT|SOURCE")
@click.argument("replay_out", type=REC, required=False, metavar="[OUT]")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same recording).")
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="Stop after this many camera frames (default: the whole scenario or flight).")
@click.option("--still", "still_s", type=click.FloatRange(min=0), default=None,
              help="Length of the still period at the start, seconds (scenarios; default 30).")
@click.option("--no-amplitude", is_flag=True, help="Leave the amplitude images out (smaller recordings).")
@click.option("--navdata-layout", type=click.Choice(["tofmap", "psdrone"]), default="tofmap", show_default=True,
              help="navdata.txt as tofmap's name[unit] layout, or as the study's ps_drone logger writes it "
                   "(raw counts and its quirks, 197 Hz; scenarios).")
@click.option("--scene", type=click.Choice(["room"]), default="room", show_default=True,
              help="replay: the scene the flight is ray-cast in: the furnished room, centred on the flight, "
                   "scaled up where the flight does not fit (docs/simulation.md).")
@_overwrite_option
def simulate(scenario: str, out: Path, replay_out: Path | None, seed: int, frames: int | None,
             still_s: float | None, no_amplitude: bool, navdata_layout: str, scene: str, overwrite: bool):
    """Write a synthetic recording of SCENARIO to OUT, with exact ground truth; or, as
    `simulate replay SOURCE OUT`, a hybrid of the real recording SOURCE (navdata and
    ground truth): its navdata unchanged, ToF frames ray-cast at its ground-truth poses."""
    from dataclasses import replace

    from tofmap.sim import SimConfig, simulate as run

    config = SimConfig()
    if no_amplitude:
        config = replace(config, camera=replace(config.camera, write_amplitude=False))
    given = set(_given(click.get_current_context(), ("still_s", "navdata_layout", "scene")))
    if scenario == "replay":
        from tofmap.sim.replay import replay

        if replay_out is None:
            raise click.UsageError("replay takes SOURCE and OUT: tofmap simulate replay SOURCE OUT")
        if given & {"still_s", "navdata_layout"}:
            raise click.UsageError("--still and --navdata-layout are for scenarios: a replay keeps the source's "
                                   "navdata as they are")
        path = replay(out, replay_out, seed=seed, config=config, frames=frames, progress=True, overwrite=overwrite)
        click.echo(f"wrote {path}  (recording.toml, navdata.txt, frames/, groundtruth.tum, scene.ply)")
        return
    if replay_out is not None:
        raise click.UsageError(f"got an extra argument {str(replay_out)!r}: a scenario takes OUT only")
    if "scene" in given:
        raise click.UsageError("--scene is for replay: each scenario has its own scene")
    path = run(scenario, out, seed=seed, frames=frames, still_s=30.0 if still_s is None else still_s, progress=True,
               config=config, overwrite=overwrite, navdata_layout=navdata_layout)
    click.echo(f"wrote {path}  (recording.toml, navdata.txt, frames/, groundtruth.tum, scene.ply)")


@cli.command()
@click.argument("log", type=REC)
@click.option("-o", "--out", type=REC, required=True, help="Output folder.")
@click.option("--matcher", type=click.Choice(["psm", "lines", "icp"]), default="psm", show_default=True,
              help="Polar scan matching, line segments + ICP, or point-to-point ICP.")
@click.option("--format", "fmt", type=click.Choice(SCAN_FORMATS), default=None,
              help="Scan log format (default: a folder is a ToF recording; CARMEN if the first message is one).")
@click.option("--odom-noise", default=None, metavar="SIGMA_XY_M,SIGMA_YAW_DEG",
              help="Use the logged poses' motion plus Gaussian noise of this σ per scan as the odometry prior.")
@click.option("--prior", type=click.Choice(["none", "odom"]), default="none", show_default=True,
              help="odom: the log's own odometry messages (CARMEN ODOM) as the prior, instead of --odom-noise.")
@click.option("--coarse", type=click.Choice(["auto", "on", "off"]), default="auto", show_default=True,
              help="Coarse initial search (direction histograms, then a correlative translation search); "
                   "auto: when there is no odometry prior.")
@click.option("--no-keyscan", is_flag=True, help="Match every scan against its predecessor, not the key scan.")
@click.option("--key-translation", type=click.FloatRange(min=0), default=0.3, show_default=True,
              help="New key scan after this much translation, m.")
@click.option("--key-rotation", type=click.FloatRange(min=0), default=15.0, show_default=True,
              help="New key scan after this much rotation, degrees.")
@click.option("--grid-resolution", type=click.FloatRange(min=0.005), default=0.05, show_default=True,
              help="Occupancy grid cell size, m.")
@click.option("--max-range", type=click.FloatRange(min=0, min_open=True), default=None,
              help="CARMEN: readings at or beyond this are no return, m (default: the log's out-of-range code).")
@click.option("--band", type=click.FloatRange(min=0, min_open=True), default=0.05, show_default=True,
              help="ToF: half-height of the horizontal band cut from each frame, m.")
@click.option("--bearing-step", type=click.FloatRange(min=0, min_open=True), default=0.5, show_default=True,
              help="ToF: bearing bin of the cut scan, degrees.")
@click.option("--ekf", is_flag=True, help="Fuse the matches with the log's IMU yaw rate and acceleration "
              "(ToF recordings: their navdata).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the odometry-prior noise.")
@click.option("--lenient", is_flag=True, help="Skip and count malformed lines instead of stopping at the first.")
@_overwrite_option
def scan2d(log: Path, out: Path, matcher: str, fmt: str | None, odom_noise: str | None, prior: str, coarse: str,
           no_keyscan: bool, key_translation: float, key_rotation: float, grid_resolution: float,
           max_range: float | None, band: float, bearing_step: float, ekf: bool, seed: int, lenient: bool,
           overwrite: bool):
    """Planar odometry and map from the 2D laser scans in LOG (or scans cut from a ToF recording)."""
    import math

    from tofmap.scan2d.output import format_summary, write_run
    from tofmap.scan2d.pipeline import OdometryConfig, run_odometry
    from tofmap.runfolder import refuse_inputs, run_folder
    from tofmap.scan2d.read import SCAN_LAYOUTS, read_scans

    refuse_inputs(out, [log], replaces_folder=True)
    noise = None
    if odom_noise is not None:
        try:
            sxy, syaw = (float(v) for v in odom_noise.split(","))
        except ValueError:
            raise TofmapError(f"--odom-noise '{odom_noise}': expected SIGMA_XY_M,SIGMA_YAW_DEG") from None
        if not (sxy >= 0 and syaw >= 0):
            raise TofmapError(f"--odom-noise '{odom_noise}': σ must be ≥ 0")
        noise = (sxy, math.radians(syaw))
    layout = SCAN_LAYOUTS.layout(fmt) if fmt else (SCAN_LAYOUTS.detect(log) if log.exists() else None)
    values = {"max_range_m": max_range, "band_m": band, "angle_step_rad": math.radians(bearing_step),
              "progress": True}
    given = _given(click.get_current_context(), ("max_range", "band", "bearing_step"))
    for name, option in (("max_range", "max_range_m"), ("band", "band_m"), ("bearing_step", "angle_step_rad")):
        if name in given and layout is not None and option not in layout.accepts:
            raise TofmapError(f"--{name.replace('_', '-')} applies to {SCAN_LAYOUTS.accepting(option).description} "
                              f"only, not to {layout.description}", path=log)
    options = {"lenient": lenient, **{k: v for k, v in values.items() if layout is not None and k in layout.accepts}}
    scans = read_scans(log, layout and layout.name, **options)
    cfg = OdometryConfig(matcher=matcher, keyscan=not no_keyscan, key_translation_m=key_translation,
                         key_rotation_rad=math.radians(key_rotation), odom_noise=noise, odom_prior=prior == "odom",
                         coarse=coarse, seed=seed, ekf=ekf)
    with run_folder(out, inputs=[log], overwrite=overwrite, command=_command_line()) as tmp:
        result = run_odometry(scans, cfg, progress=True)
        summary = write_run(tmp, scans, result, grid_resolution_m=grid_resolution)
    for line in format_summary(summary):
        click.echo(line)
    click.echo(f"wrote {out}/: " + ", ".join(summary["files"]))


@cli.command()
@click.option("--rec", type=REC, default=None, help="Recording to use (default: the bundled data/demo).")
@click.option("-o", "--out", type=REC, default=Path("out/demo"), show_default=True, help="Output folder.")
def demo(rec: Path | None, out: Path):
    """Run the whole pipeline on the bundled recording (or --rec); an earlier demo run in
    OUT is replaced whole (any other folder there is refused)."""
    from tofmap.demo import BUNDLED, run_demo
    from tofmap.runfolder import marker_command, run_folder

    earlier_demo = (marker_command(out) or "").startswith("tofmap demo")
    with run_folder(out, inputs=[rec or BUNDLED], overwrite=earlier_demo, command=_command_line()) as tmp:
        for line in run_demo(rec, tmp, shown_as=out, command=_command_line()):
            click.echo(line)


def _command_line() -> str:
    """The command being run, as typed (recorded in the run folder's marker): the
    arguments ``main`` was given, else the process's."""
    given = click.get_current_context().obj
    return " ".join(["tofmap", *(given if given is not None else sys.argv[1:])])


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors print one line on stderr and exit 2, never a traceback."""
    try:
        cli.main(args=argv, prog_name="tofmap", standalone_mode=False, obj=argv)
    except click.exceptions.Abort:  # click's form of a KeyboardInterrupt (Ctrl-C)
        click.echo("interrupted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except TofmapError as exc:
        click.echo(f"tofmap: error: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:  # an output path that is a file, a folder, or not writable
        where = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"tofmap: error: {where}{exc.strerror or exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
    except ImportError as exc:
        if not _interrupted(exc):
            raise
        click.echo("interrupted", err=True)  # a Ctrl-C while open3d loads (imported lazily)
        sys.exit(130)


if __name__ == "__main__":  # python -m tofmap.cli
    main()
