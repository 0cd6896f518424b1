"""An incremental voxel map of world points (W frame, metres): per voxel the count and
the mean position (and mean colour, mean amplitude), in memory bounded by the mapped
volume."""
from __future__ import annotations

import numpy as np
import open3d as o3d

from tofmap.errors import TofmapError

_AXIS_BITS = 21                       # voxel indices per axis: −2^20 … 2^20 − 1
_OFFSET = 1 << (_AXIS_BITS - 1)
_EMPTY = -1                           # packed keys are ≥ 0
_HASH = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing multiplier
_MAX_LOAD = 0.5


class VoxelMap:
    """Points accumulated into cubic voxels of ``voxel_size`` metres (world frame W).

    Voxels live in an open-addressing hash table (packed int64 voxel index → slot)
    with dense per-slot arrays, so integrating the same surface again only updates
    sums: memory grows with the number of occupied voxels, not with frames.
    """

    def __init__(self, voxel_size: float = 0.02):
        if not voxel_size > 0:
            raise ValueError("voxel_size must be positive")
        self.voxel_size = float(voxel_size)
        self._n = 0
        self._table_keys = np.full(1 << 12, _EMPTY, np.int64)
        self._table_slots = np.zeros(1 << 12, np.int32)
        self._keys = np.zeros(0, np.int64)           # per slot: packed voxel index
        self._count = np.zeros(0, np.int64)
        self._sum = np.zeros((0, 3), np.float64)     # Σ position (m)
        self._color_sum: np.ndarray | None = None    # Σ colour (0–1), once colours are given
        self._amp_sum: np.ndarray | None = None      # Σ amplitude and the points that had one,
        self._amp_count: np.ndarray | None = None    # once an amplitude is given

    # ---------------------------------------------------------------- integration
    def integrate(self, points_world: np.ndarray, colors: np.ndarray | None = None,
                  amplitude: np.ndarray | None = None) -> None:
        """Add (N, 3) points in the world frame (m); non-finite rows are skipped.
        ``colors`` (N, 3) in 0–1 must be given on every call or on none. ``amplitude``
        (N,) in sensor units (gray value) may be given on some calls only: each voxel's
        mean amplitude is over the points that had a finite one."""
        p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        if (colors is None) != (self._color_sum is None) and self._n:
            raise ValueError("give colours on every integrate call or on none")
        c = None
        if colors is not None:
            c = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
            if len(c) != len(p):
                raise ValueError("colors must have one row per point")
        a = None
        if amplitude is not None:
            a = np.asarray(amplitude, dtype=np.float64).reshape(-1)
            if len(a) != len(p):
                raise ValueError("amplitude must have one value per point")
        if not np.isfinite(p).all():
            finite = np.isfinite(p @ np.ones(3))  # row-wise, much faster than isfinite().all(axis=1)
            p = p[finite]
            c = None if c is None else c[finite]
            a = None if a is None else a[finite]
        if not len(p):
            return
        if c is not None and self._color_sum is None:
            self._color_sum = np.zeros((len(self._keys), 3))
        if a is not None and self._amp_sum is None:
            self._amp_sum, self._amp_count = np.zeros(len(self._keys)), np.zeros(len(self._keys), np.int64)
        keys = self._pack(p)
        # reduce this batch per voxel first: sort once, then sum runs of equal keys
        order = np.argsort(keys)
        keys = keys[order]
        first = np.empty(len(keys), bool)
        first[0] = True
        np.not_equal(keys[1:], keys[:-1], out=first[1:])
        voxel = np.empty(len(keys), np.int64)     # per input point: index of its distinct voxel
        voxel[order] = np.cumsum(first) - 1
        ukeys = keys[first]
        m = len(ukeys)
        slots = self._slots(ukeys)
        self._count[slots] += np.bincount(voxel, minlength=m)
        self._sum[slots] += np.stack([np.bincount(voxel, p[:, j], minlength=m) for j in range(3)], axis=1)
        if c is not None:
            self._color_sum[slots] += np.stack([np.bincount(voxel, c[:, j], minlength=m) for j in range(3)], axis=1)
        if a is not None:
            has = np.isfinite(a)
            self._amp_sum[slots] += np.bincount(voxel, np.where(has, a, 0.0), minlength=m)
            self._amp_count[slots] += np.bincount(voxel[has], minlength=m)

    def _pack(self, p: np.ndarray) -> np.ndarray:
        g = np.floor(p * (1.0 / self.voxel_size)).astype(np.int64)
        g += _OFFSET
        if g.min() < 0 or g.max() >= 1 << _AXIS_BITS:
            raise TofmapError(f"points lie beyond ±{_OFFSET * self.voxel_size:.0f} m of the world origin; "
                              "the map cannot hold them (is a pose wrong?)")
        return (g[:, 0] << (2 * _AXIS_BITS)) | (g[:, 1] << _AXIS_BITS) | g[:, 2]

    def _slots(self, ukeys: np.ndarray) -> np.ndarray:
        """Slots of the distinct keys ``ukeys``, creating zeroed voxels for new ones."""
        if (self._n + len(ukeys)) > _MAX_LOAD * len(self._table_keys):
            self._rehash(self._n + len(ukeys))
        pos, new = self._probe(ukeys)
        slots = self._table_slots[pos]
        if new.any():
            k = int(new.sum())
            self._grow(self._n + k)
            fresh = np.arange(self._n, self._n + k)
            self._table_slots[pos[new]] = fresh
            self._keys[fresh] = ukeys[new]
            slots[new] = fresh
            self._n += k
        return slots

    def _probe(self, ukeys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Table positions of the distinct keys (linear probing, vectorised): the
        position holding each key, claiming an empty one for a key not yet present
        (returned True in the second array)."""
        mask = len(self._table_keys) - 1
        shift = np.uint64(64 - mask.bit_length())
        pos = ((ukeys.astype(np.uint64) * _HASH) >> shift).astype(np.int64)
        new = np.zeros(len(ukeys), bool)
        todo = np.arange(len(ukeys))
        while len(todo):
            at, want = pos[todo], ukeys[todo]
            held = self._table_keys[at]
            empty = held == _EMPTY
            self._table_keys[at[empty]] = want[empty]     # of keys racing for one slot, one wins
            won = empty & (self._table_keys[at] == want)
            new[todo[won]] = True
            resolved = won | (held == want)
            todo = todo[~resolved]
            pos[todo] = (pos[todo] + 1) & mask
        return pos, new

    def _rehash(self, needed: int) -> None:
        size = len(self._table_keys)
        while needed > _MAX_LOAD * size:
            size *= 2
        self._table_keys = np.full(size, _EMPTY, np.int64)
        self._table_slots = np.zeros(size, np.int32)
        if self._n:
            pos, _ = self._probe(self._keys[:self._n])
            self._table_slots[pos] = np.arange(self._n)

    def _grow(self, needed: int) -> None:
        cap = len(self._keys)
        if needed <= cap:
            return
        cap = max(needed, 2 * cap, 1024)
        self._keys = _resized(self._keys, cap)
        self._count = _resized(self._count, cap)
        self._sum = _resized(self._sum, cap)
        if self._color_sum is not None:
            self._color_sum = _resized(self._color_sum, cap)
        if self._amp_sum is not None:
            self._amp_sum, self._amp_count = _resized(self._amp_sum, cap), _resized(self._amp_count, cap)

    # ---------------------------------------------------------------- read-out
    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Memory held by the map's arrays (bytes)."""
        arrays = [self._table_keys, self._table_slots, self._keys, self._count, self._sum]
        if self._color_sum is not None:
            arrays.append(self._color_sum)
        if self._amp_sum is not None:
            arrays += [self._amp_sum, self._amp_count]
        return sum(a.nbytes for a in arrays)

    def counts(self) -> np.ndarray:
        """(M,) int64: points integrated into each voxel."""
        return self._count[:self._n].copy()

    def points(self) -> np.ndarray:
        """(M, 3) float64: mean position of each voxel, world frame (m)."""
        return self._sum[:self._n] / self._count[:self._n, None]

    def colors(self) -> np.ndarray | None:
        """(M, 3) mean colour (0–1) of each voxel, or None without colours."""
        if self._color_sum is None:
            return None
        return self._color_sum[:self._n] / self._count[:self._n, None]

    def amplitudes(self) -> np.ndarray | None:
        """(M,) mean amplitude (sensor units) of each voxel, NaN where none of its points
        had one; None when no amplitude was ever given."""
        if self._amp_sum is None:
            return None
        n = self._amp_count[:self._n]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, self._amp_sum[:self._n] / n, np.nan)

    def to_open3d(self) -> o3d.geometry.PointCloud:
        """The voxel means (and colours) as an open3d point cloud (world frame, m)."""
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points()))
        colors = self.colors()
        if colors is not None:
            cloud.colors = o3d.utility.Vector3dVector(colors.clip(0, 1))
        return cloud

    def denoise(self, min_count: int = 2, knn_k: int = 3, radius: float = 0.1) -> "VoxelMap":
        """A copy without the voxels seen fewer than ``min_count`` times, nor those with
        fewer than ``knn_k`` other voxel means within ``radius`` metres (open3d
        ``remove_radius_outlier``; ``knn_k`` = 0 skips that test)."""
        keep = self._count[:self._n] >= min_count
        if knn_k > 0 and keep.any():
            idx = np.flatnonzero(keep)
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points()[idx]))
            _, inliers = cloud.remove_radius_outlier(nb_points=int(knn_k), radius=float(radius))
            keep[:] = False
            keep[idx[np.asarray(inliers, dtype=np.int64)]] = True
        return self._subset(np.flatnonzero(keep))

    def _subset(self, slots: np.ndarray) -> "VoxelMap":
        out = VoxelMap(self.voxel_size)
        out._n = len(slots)
        out._keys = self._keys[slots]
        out._count = self._count[slots]
        out._sum = self._sum[slots]
        if self._color_sum is not None:
            out._color_sum = self._color_sum[slots]
        if self._amp_sum is not None:
            out._amp_sum, out._amp_count = self._amp_sum[slots], self._amp_count[slots]
        out._rehash(out._n)
        return out


def _resized(a: np.ndarray, n: int) -> np.ndarray:
    out = np.zeros((n,) + a.shape[1:], a.dtype)
    out[:len(a)] = a
    return out
