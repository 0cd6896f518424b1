"""Test-session settings: the perspective render (open3d's offscreen renderer, up to
TIMEOUT_S a call) is switched off for every test and the processes they start; the two
tests of tofmap.inspect.render switch it back on."""
import os

os.environ["TOFMAP_RENDER"] = "0"
