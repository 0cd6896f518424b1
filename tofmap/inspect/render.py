"""A perspective render of a point cloud with open3d's offscreen renderer (Filament).

Headless, the renderer needs a Vulkan or EGL driver (on Debian: ``libvulkan1`` and
``mesa-vulkan-drivers`` give the CPU driver llvmpipe); without one it raises or, on
some drivers, crashes the process. So it runs in a child process
(``python -m tofmap.inspect.render PLY PNG``) with a timeout, and ``render_perspective``
falls back to ``(None, reason)`` — logged — wherever it fails.

The camera looks at the cloud's centre from above one corner of its bounding box
(world frame, z up); points are coloured by height.

``TOFMAP_RENDER=0`` in the environment switches the render off (``(None, reason)`` at
once): for tests and batch runs that do not need the picture.
"""
from __future__ import annotations

import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_path

log = logging.getLogger(__name__)
WIDTH, HEIGHT = 1000, 700     # px
TIMEOUT_S = 120.0
ANSI = re.compile(r"\x1b\[[0-9;]*m")  # open3d colours its messages
SWITCH = "TOFMAP_RENDER"               # environment variable: 0 / false / no / off switch the render off


def render_enabled() -> bool:
    """False where the environment variable ``TOFMAP_RENDER`` is 0, false, no or off."""
    return os.environ.get(SWITCH, "1").strip().lower() not in ("0", "false", "no", "off")


def render_perspective(cloud_path: str | Path, png_path: str | Path, width: int = WIDTH, height: int = HEIGHT,
                       timeout_s: float | None = None) -> tuple[Path | None, str]:
    """Render the point cloud file ``cloud_path`` (PLY/PCD, metres) to ``png_path``
    within ``timeout_s`` (default ``TIMEOUT_S``). Returns (path, "") or, where it cannot
    render here or it is switched off (``TOFMAP_RENDER=0``), (None, the reason)."""
    if not render_enabled():
        return None, f"switched off ({SWITCH}={os.environ[SWITCH]})"
    timeout_s = TIMEOUT_S if timeout_s is None else timeout_s
    cmd = [sys.executable, "-m", "tofmap.inspect.render", str(cloud_path), str(png_path), str(width), str(height)]
    package_root = str(Path(__file__).resolve().parents[2])  # the child imports this tofmap
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    except subprocess.TimeoutExpired:
        reason = f"open3d's offscreen renderer did not finish within {timeout_s:g} s"
    else:
        if proc.returncode == 0 and Path(png_path).exists():
            return Path(png_path), ""
        lines = [ANSI.sub("", ln).strip() for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
        last = lines[-1] if lines else f"exit code {proc.returncode}"
        reason = f"open3d's offscreen renderer failed here ({last})"
    log.warning("no perspective render of %s: %s", cloud_path, reason)
    return None, reason


def _render(cloud_path: Path, png_path: Path, width: int, height: int) -> None:
    """In the child process: load, colour by height, render, write the PNG."""
    import open3d as o3d
    from matplotlib import colormaps

    cloud = o3d.io.read_point_cloud(str(cloud_path))
    pts = np.asarray(cloud.points)
    if not len(pts):
        raise SystemExit(f"{cloud_path}: no points to render")
    z = pts[:, 2]
    lo, hi = np.quantile(z, [0.01, 0.99])
    cloud.colors = o3d.utility.Vector3dVector(colormaps["viridis"](np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1))[:, :3])
    renderer = o3d.visualization.rendering.OffscreenRenderer(width, height)
    material = o3d.visualization.rendering.MaterialRecord()
    material.shader = "defaultUnlit"
    material.point_size = 2.0
    renderer.scene.view.set_post_processing(False)  # else tone mapping greys the white background and the colours
    renderer.scene.set_background([1.0, 1.0, 1.0, 1.0])
    renderer.scene.add_geometry("map", cloud, material)
    box = cloud.get_axis_aligned_bounding_box()
    centre, extent = box.get_center(), box.get_extent()
    eye = centre + np.array([-0.9 * extent[0], -1.1 * extent[1], 1.2 * max(extent[2], 0.5 * extent[:2].max())])
    renderer.setup_camera(60.0, centre, eye, [0.0, 0.0, 1.0])
    image = renderer.render_to_image()
    with atomic_path(png_path) as tmp:
        if not o3d.io.write_image(str(tmp), image):
            raise SystemExit(f"{png_path}: could not write the render")


if __name__ == "__main__":
    _render(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]))
