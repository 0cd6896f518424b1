"""Open a recording of any layout, look at its navdata and frames (also works in Jupyter).

    python examples/read_recording.py [REC]     (default: the bundled data/demo)
"""
import sys
from pathlib import Path

import numpy as np

from tofmap.inspect.recording import format_summary, summarise
from tofmap.read.recording import open_recording

rec_path = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "data" / "demo"
rec = open_recording(rec_path)
print(format_summary(summarise(rec)))

if rec.navdata is not None:
    nav = rec.navdata.table           # SI units: t [s], angles [rad], ax.. [m/s²], gx.. [rad/s]
    print(nav.describe().T[["mean", "std", "min", "max"]])
if rec.frames is not None and len(rec.frames):
    frame = rec.frames[len(rec.frames) // 2]   # read on demand; the rest stays on disk
    pts = frame.points()                       # (M, 3) metres, camera frame (x right, y down, z forward)
    print(f"frame {frame.index} at t={frame.t:.3f} s: {len(pts)} points, median range "
          f"{np.median(np.linalg.norm(pts, axis=1)):.2f} m")
