"""Registration methods as objects (tofmap.registration.methods): every method in the
table answers the protocol the frame loop asks, with the answers each method stands for;
a new method is one class and one table entry, and runs through ``register_frames`` and
the pipeline's navigation check like the four."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import open3d as o3d
import pandas as pd
import pytest

from planes import planes
from poses import pose
from tofmap.errors import TofmapError
from tofmap.nav.priors import tilt_information
from tofmap.registration.methods import (FULL_NAVIGATION, FULL_OR_TILT, GATED_SOURCE, METHODS, NO_NAVIGATION, FrameStep,
                                         RegistrationConfig, RegistrationMethod, method_class)
from tofmap.registration.pipeline import navigation_available
from tofmap.registration.registrar import Registrar, register_frames

#: (navigation, every_frame, stitches, keeps_vertical, kiss_prediction) each method stands for
EXPECTED = {1: (FULL_NAVIGATION, True, False, True, None),
            2: (FULL_NAVIGATION, False, True, True, None),
            3: (NO_NAVIGATION, False, True, False, "constant velocity"),
            4: (FULL_OR_TILT, False, True, True, "navigation")}


def answers_protocol(m: RegistrationMethod) -> None:
    assert isinstance(m, RegistrationMethod)
    assert isinstance(m.number, int) and isinstance(m.name, str) and m.name
    assert m.navigation in (NO_NAVIGATION, FULL_NAVIGATION, FULL_OR_TILT)
    for flag in ("every_frame", "stitches", "keeps_vertical", "own_map", "stitch_keeps_rotation", "gates_icp"):
        assert isinstance(getattr(m, flag), bool), flag
    assert m.kiss_prediction in (None, "constant velocity", "navigation")
    assert 0.0 <= m.stitch_weight <= 1.0
    for call in ("first_pose", "register_frame", "guess", "prior_information", "align", "fuse", "notes"):
        assert callable(getattr(m, call)), call


@pytest.mark.parametrize("number", sorted(METHODS))
def test_every_method_in_the_table_answers_the_protocol(number):
    m = method_class(number)(RegistrationConfig(method=number, nav_weight=0.3))
    answers_protocol(m)
    assert m.number == number
    assert (m.navigation, m.every_frame, m.stitches, m.keeps_vertical, m.kiss_prediction) == EXPECTED[number]
    assert not m.own_map
    assert m.stitch_weight == pytest.approx(0.7 if number == 2 else 1.0)
    assert m.stitch_keeps_rotation == (number == 4) and not m.gates_icp  # the rotation fused: no gate
    if number == 4:
        assert method_class(4)(RegistrationConfig(method=4, nav_rotation=True)).gates_icp
    T, source = m.first_pose(None, np.stack([pose(t=(1.0, 2.0, 3.0))]), True)
    assert source == "nav" and T[1, 3] == 2.0
    T, source = m.first_pose(None, None, False)
    assert source == "origin" and np.array_equal(T, np.eye(4))


def test_method_4_with_a_partial_prior_or_no_gate_says_so():
    cfg = RegistrationConfig(method=4)
    partial = method_class(4)(cfg, tilt_information(np.array([0.05])))
    assert not partial.stitch_keeps_rotation and not partial.gates_icp
    assert not method_class(4)(RegistrationConfig(method=4, nav_gate_quantile=None)).gates_icp
    frames = pd.DataFrame({"source": [GATED_SOURCE, "nav+icp", GATED_SOURCE]})
    kept = RegistrationConfig(method=4, nav_rotation=True, adapt_prior=False)
    (note,) = method_class(4)(kept).notes(frames)
    assert "2 frames kept the navigation's relative motion" in note
    unchecked = RegistrationConfig(method=4, adapt_prior=False)
    assert method_class(4)(unchecked, tilt_information(np.array([0.05]))).notes(frames) == []
    assert method_class(3)(RegistrationConfig(method=3)).notes(frames) == []
    # the prior check says what it found, per block (here: no frame with its columns)
    frames = frames.assign(frame=[0, 1, 2], prior_scale_rotation=[np.nan, 4.0, 1.0],
                           aligner_scale_rotation=[np.nan, 1.0, 1.0])
    notes = method_class(4)(cfg).notes(frames)
    assert any(n.startswith("navigation prior's rotation noisier than stated on 1 of 2 frames (variance × 4")
               for n in notes), notes
    assert any(n.startswith("ICP's rotation: the innovations fit") for n in notes), notes


def test_the_kiss_icp_backend_answers_the_protocol():
    pytest.importorskip("kiss_icp")
    from tofmap.registration.kiss import KissIcp

    for number in (3, 4):
        cfg = RegistrationConfig(method=number, backend="kiss-icp")
        nav = np.stack([np.eye(4)] * 3)
        m = KissIcp(method_class(number)(cfg), nav, np.ones(3, bool), 4.0, 0.1)
        answers_protocol(m)
        assert m.number == number and m.own_map and not m.stitches and not m.keeps_vertical
        assert (m.priors is None) == (number == 3)


class Frame:
    """The PreparedFrame fields the frame loop reads."""

    def __init__(self, t: float, cloud: o3d.geometry.PointCloud):
        self.t, self.cloud, self.source = t, cloud, cloud
        self.xyz = np.zeros((1, 1, 3))


def corner(step: float = 0.04) -> o3d.geometry.PointCloud:
    """Two walls and a floor meeting in a corner (world frame, with normals)."""
    return planes([(0, 2.0, (-1.5, 1.5), -1.0), (1, 1.5, (-1.5, 1.5), -1.0), (2, -1.0, (-1.5, 1.5), 1.0)], step)


class ZeroVelocity(RegistrationMethod):
    """A toy method 5: ICP from the previous pose (no motion model), no navigation."""

    number, name = 5, "zero velocity"
    stitches = False

    def guess(self, step: FrameStep) -> np.ndarray:
        return step.previous.copy()

    def fuse(self, step, guess, info, res):
        return res.T, "zero velocity icp" if res.accepted else "previous pose (icp rejected)"


def test_a_new_method_is_one_class_and_one_table_entry(monkeypatch):
    world = corner()
    truth = [pose((0.0, 0.0, 0.004 * k), (0.0, 0.015 * k, 0.0)) for k in range(5)]
    frames = [Frame(0.2 * k, o3d.geometry.PointCloud(world).transform(np.linalg.inv(T))) for k, T in enumerate(truth)]
    with pytest.raises(ValueError, match=r"method must be one of \(1, 2, 3, 4\)"):
        register_frames(frames, None, None, RegistrationConfig(method=5))
    no_nav = SimpleNamespace(navdata=None, path="rec")
    with pytest.raises(TofmapError, match="unknown method 5"):
        navigation_available(no_nav, RegistrationConfig(method=5))

    monkeypatch.setitem(METHODS, 5, ZeroVelocity)
    assert navigation_available(no_nav, RegistrationConfig(method=5)) == (False, False)
    with pytest.raises(TofmapError, match="kiss-icp backend serves methods 3 and 4, not method 5"):
        navigation_available(no_nav, RegistrationConfig(method=5, backend="kiss-icp"))
    reg = Registrar(RegistrationConfig(method=5), None, None, lambda f, p: None)
    assert isinstance(reg.method, ZeroVelocity)
    answers_protocol(reg.method)
    poses, rows = register_frames(frames, None, None, RegistrationConfig(method=5))
    assert [r["source"] for r in rows] == ["origin"] + ["zero velocity icp"] * 4
    for P, T in zip(poses, truth):
        assert np.linalg.norm(P[:3, 3] - T[:3, 3]) < 2e-3
