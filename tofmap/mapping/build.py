"""Building the map as ``MapConfig`` says: the point map (``VoxelMap``, or the TSDF's
surface) and the TSDF mesher for a recording (``map_model``, ``tsdf_for``), and the map
of every frame re-prepared and integrated at given poses (``rebuild_map``, its
frame-preparation worker ``remap_worker``), as the pose graph re-maps at its corrected
poses."""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from tqdm import tqdm

from tofmap.errors import TofmapError
from tofmap.frames.prefetch import PreparedFrames
from tofmap.frames.prepare import FramePrepConfig, PreparedFrame, pixel_stride, prepare_frame
from tofmap.mapping.mesh import TsdfMesher
from tofmap.mapping.voxel_map import VoxelMap
from tofmap.read.recording import Recording


@dataclass
class MapConfig:
    """The model: the point map ("tsdf": the surface points of a TSDF fused from the
    organised frames; "voxel": voxel means; unorganised frames always give a voxel map)
    and the mesh ("tsdf" from the same TSDF, "poisson" from the point map, or "none").

    The TSDF averages each surface's range noise along the rays over every frame that
    sees it, where a voxel map keeps the noise's spread (with the true poses the
    simulated workspace's walls are 0.3–0.9 cm RMS from a plane in the TSDF map, 1.9–3.2 cm
    in 2 cm voxel means). 3 cm voxels: a Pico Flexx pixel spans 1.5–2 cm at 3–4 m and its
    range noise reaches σ ≈ 2 cm there, so finer voxels add cost (2 cm: 3–6× the
    integration time) and little detail; the 9 cm truncation (3 voxels) exceeds the
    noise's ±2σ, so one surface's samples fall into one zero crossing.

    ``las``: the point map also for surveying tools, with the frames' mean amplitude as
    intensity: "laz" (map.laz, ~6 bytes a point), "las" (map.las, 30 bytes a point) or
    "none"."""

    map: str = "tsdf"
    voxel_m: float = 0.02
    min_voxel_count: int = 1
    mesh: str = "tsdf"
    tsdf_voxel_m: float = 0.03
    tsdf_trunc_m: float = 0.09
    las: str = "laz"


def tsdf_for(rec: Recording, frame_cfg: FramePrepConfig, map_cfg: MapConfig) -> TsdfMesher | None:
    """The TSDF that takes ``rec``'s prepared frames (thinned as ``frame_cfg`` thins
    them), with the layout's own intrinsics or the recording's camera, fusing the
    amplitude where it is the point map and the first frame has one; None for
    unorganised frames."""
    first = rec.frames[0]
    if not first.organised:
        return None
    kw = dict(voxel_length=map_cfg.tsdf_voxel_m, sdf_trunc=map_cfg.tsdf_trunc_m, depth_max=frame_cfg.max_range_m,
              stride=pixel_stride(first.shape, frame_cfg.max_pixels), amplitude=map_cfg.map == "tsdf" and first.amplitude is not None)
    if hasattr(rec.frames, "intrinsics"):  # depth-image layouts know their own
        intr = rec.frames.intrinsics()
        h, w = first.shape
        return TsdfMesher(intr["fx"], intr["fy"], intr["cx"], intr["cy"], w, h, **kw)
    return TsdfMesher.for_camera(rec.camera, **kw)


def map_model(rec: Recording, frame_cfg: FramePrepConfig, map_cfg: MapConfig, notes: list[str]):
    """An empty point map (voxel map, or None when the map is the TSDF's surface) and
    TSDF mesher (or None) for ``rec``, and ``integrate(frames, poses)`` that adds prepared
    frames at their poses T_WC (with their amplitude) to both."""
    if map_cfg.map not in ("tsdf", "voxel"):
        raise TofmapError(f"unknown map '{map_cfg.map}'; known: tsdf, voxel")
    if map_cfg.las not in ("laz", "las", "none"):
        raise TofmapError(f"unknown LAS output '{map_cfg.las}'; known: laz, las, none")
    mesher = None
    if map_cfg.mesh == "tsdf" or map_cfg.map == "tsdf":
        mesher = tsdf_for(rec, frame_cfg, map_cfg)
        if mesher is None:
            notes.append("unorganised frames: no TSDF (the map is a voxel map, no TSDF mesh)")
    vmap = VoxelMap(map_cfg.voxel_m) if mesher is None or map_cfg.map == "voxel" else None

    def integrate(frames: list[PreparedFrame], poses: np.ndarray) -> None:
        for f, T in zip(frames, poses):
            if vmap is not None:
                vmap.integrate(f.points @ T[:3, :3].T + T[:3, 3], amplitude=f.point_amplitude)
            if mesher is not None:
                mesher.integrate(f.xyz, T, f.amplitude)
    return vmap, mesher, integrate


#: in mapping every REMAP_IN_CALLER-th frame is prepared in the caller's process and the
#: others by the worker process: the worker's share of reading and preparing is then about
#: the caller's share plus its integration into the map, so both cores stay busy
REMAP_IN_CALLER = 3


def remap_worker(rec: Recording, frame_cfg: FramePrepConfig) -> PreparedFrames:
    """The frame-preparation worker of ``rebuild_map`` (its frames, without the
    registration's clouds), which may be started ahead so that its start-up overlaps other
    work: in a worker process, every frame but each REMAP_IN_CALLER-th (the caller
    prepares those); where it would be a thread (short recordings, frame sources that
    cannot be pickled), every frame, as the caller must then not read frames itself."""
    frame_cfg = replace(frame_cfg, clouds=False)
    n = 0 if rec.frames is None else len(rec.frames)
    worker = PreparedFrames(rec.frames, frame_cfg,
                            indices=[k for k in range(n) if k % REMAP_IN_CALLER != REMAP_IN_CALLER - 1])
    if not worker.in_process:
        worker.close()
        worker = PreparedFrames(rec.frames, frame_cfg)
    return worker


def rebuild_map(rec: Recording, poses: np.ndarray, map_cfg: MapConfig, frame_cfg: FramePrepConfig,
                progress: bool = False, worker: PreparedFrames | None = None
                ) -> tuple[VoxelMap, TsdfMesher | None, list[str]]:
    """The voxel map and mesher of every frame of ``rec`` re-prepared (``frame_cfg``)
    and integrated at ``poses`` (N, 4, 4, T_WC), as the registration maps them (organised
    frames without the registration's clouds: the map uses the kept points only); and
    notes. ``worker``: ``remap_worker(rec, frame_cfg)`` started earlier (closed here)."""
    n = 0 if rec.frames is None else len(rec.frames)
    with worker if worker is not None else remap_worker(rec, frame_cfg) as frames:
        if n != len(poses):
            raise TofmapError(f"{len(poses)} poses for {n} frames", path=rec.path)
        notes: list[str] = []
        vmap, mesher, integrate = map_model(rec, frame_cfg, map_cfg, notes)
        frame_cfg = replace(frame_cfg, clouds=False)
        from_worker, served = iter(frames), set(frames.order)
        for k in tqdm(range(n), desc="mapping", unit="frame", disable=not progress, mininterval=0.5):
            prepared = next(from_worker, None) if k in served else prepare_frame(rec.frames[k], frame_cfg)
            if prepared is None or prepared.index != k:
                raise RuntimeError(f"the mapping worker returned frame "
                                   f"{None if prepared is None else prepared.index} for frame {k}")
            integrate([prepared], poses[k:k + 1])
    return vmap, mesher, notes
