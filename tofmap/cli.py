"""The ``tofmap`` command line: a thin layer over the library."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from tofmap import __version__
from tofmap.errors import TofmapError
from tofmap.read.recording import FORMATS

REC = click.Path(path_type=Path)


def _format_option(f):
    return click.option("--format", "fmt", type=click.Choice(FORMATS), default=None,
                        help="Recording layout (default: detected from the files).")(f)


def _lenient_option(f):
    return click.option("--lenient", is_flag=True,
                        help="Skip and count malformed navdata lines instead of stopping at the first.")(f)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="tofmap")
def cli():
    """Registered 3D models of GPS-denied interiors from a ToF camera and drone navdata."""


@cli.command()
@click.argument("rec", type=REC)
@_format_option
@_lenient_option
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def info(rec: Path, fmt: str | None, lenient: bool, as_json: bool):
    """Print what recording REC holds: streams, units, rates, frames, problems found."""
    from tofmap.read.info import format_summary, summarise
    from tofmap.read.recording import open_recording

    summary = summarise(open_recording(rec, format=fmt, lenient=lenient))
    click.echo(json.dumps(summary, indent=2) if as_json else format_summary(summary))


@cli.command()
@click.argument("scenario", type=click.Choice(["workspace", "hallway", "flight", "yaw-holds"]))
@click.argument("out", type=REC)
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed (same seed, same recording).")
@click.option("--frames", type=click.IntRange(min=1), default=None,
              help="Stop after this many camera frames (default: the whole scenario).")
@click.option("--still", "still_s", type=click.FloatRange(min=0), default=30.0, show_default=True,
              help="Length of the still period at the start, seconds.")
@click.option("--no-amplitude", is_flag=True, help="Leave the amplitude images out (smaller recordings).")
def simulate(scenario: str, out: Path, seed: int, frames: int | None, still_s: float, no_amplitude: bool):
    """Write a synthetic recording of SCENARIO to OUT, with exact ground truth."""
    from dataclasses import replace

    from tofmap.sim import SimConfig, simulate as run

    config = SimConfig()
    if no_amplitude:
        config = replace(config, camera=replace(config.camera, write_amplitude=False))
    path = run(scenario, out, seed=seed, frames=frames, still_s=still_s, progress=True, config=config)
    click.echo(f"wrote {path}  (recording.toml, navdata.txt, frames/, groundtruth.tum, scene.ply)")


@cli.command()
@click.option("--rec", type=REC, default=None, help="Recording to use (default: the bundled data/demo).")
@click.option("-o", "--out", type=REC, default=Path("out/demo"), show_default=True, help="Output folder.")
def demo(rec: Path | None, out: Path):
    """Run the pipeline, as far as it exists, on the bundled recording."""
    from tofmap.demo import run_demo

    for line in run_demo(rec, out):
        click.echo(line)


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors print one line on stderr and exit 2, never a traceback."""
    try:
        cli.main(args=argv, prog_name="tofmap", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:
        exc.show()
        sys.exit(exc.exit_code)
    except TofmapError as exc:
        click.echo(f"tofmap: error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
