"""Synthetic scenes of planes for the registration tests."""
from __future__ import annotations

import numpy as np
import open3d as o3d


def planes(spec, step=0.04) -> o3d.geometry.PointCloud:
    """Axis-aligned rectangles: (axis, offset, (lo, hi) of the other two axes, normal sign)."""
    pts, nrm = [], []
    for axis, off, (lo, hi), sign in spec:
        g = np.arange(lo, hi, step)
        u, v = np.meshgrid(g, g[: int(len(g) * 0.7)])
        p = np.zeros((u.size, 3))
        others = [i for i in range(3) if i != axis]
        p[:, axis], p[:, others[0]], p[:, others[1]] = off, u.ravel(), v.ravel()
        n = np.zeros(3)
        n[axis] = sign
        pts.append(p)
        nrm.append(np.tile(n, (len(p), 1)))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(pts)))
    cloud.normals = o3d.utility.Vector3dVector(np.vstack(nrm))
    return cloud
