"""How a recording is read: its layout's options and the frames used."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class ReadConfig:
    """``open_recording``'s options and the frame selection (``FrameSelection``):
    ``format`` one of FORMATS (None: detected), ``topics`` a ROS bag's topics by role,
    ``navdata_profile`` a profile name or TOML file, ``rate_hz`` the frame rate (Hz) of a
    folder of cloud files named by index; frames from ``start`` (0-based), every
    ``stride``-th, at most ``max_frames`` (None: to the end)."""

    format: str | None = None
    topics: dict[str, str] = field(default_factory=dict)
    lenient: bool = False
    navdata_profile: str | None = None
    rate_hz: float | None = None
    start: int = 0
    max_frames: int | None = None
    stride: int = 1

    def open(self, path: str | Path, min_frames: int = 0):
        """The recording at ``path`` read with these options, cut to the selection (which
        must leave ``min_frames``)."""
        from tofmap.read.recording import open_recording
        from tofmap.read.selection import FrameSelection, select_recording

        opened = open_recording(path, format=self.format, lenient=self.lenient, rate_hz=self.rate_hz,
                                navdata_profile=self.navdata_profile, topics=self.topics or None)
        return select_recording(opened, FrameSelection(self.start, self.max_frames, self.stride), min_frames)

    def input_files(self) -> list[Path]:
        """The files besides the recording that reading it takes: a navdata profile file."""
        profile = self.navdata_profile
        return [Path(profile)] if profile is not None and Path(profile).is_file() else []
