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

    @classmethod
    def of(cls, recording) -> "ReadConfig":
        """How ``recording`` (a ``Recording``) was read: its ``read_options`` and ``selection``."""
        options, kept = recording.read_options, recording.selection or {}
        return cls(format=options.get("format"), topics=dict(options.get("topics") or {}),
                   lenient=bool(options.get("lenient", False)), navdata_profile=options.get("navdata_profile"),
                   rate_hz=options.get("rate_hz"), start=kept.get("start", 0), max_frames=kept.get("max_frames"),
                   stride=kept.get("stride", 1))

    def same_as(self, other: "ReadConfig") -> bool:
        """Whether both read a recording alike (a profile file compared by its absolute path)."""
        from tofmap.read.recording import read_options

        def key(c: ReadConfig):
            return (read_options(c.format, c.lenient, c.rate_hz, c.navdata_profile, c.topics),
                    c.start, c.max_frames, c.stride)
        return key(self) == key(other)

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
