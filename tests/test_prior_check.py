"""The prior check (tofmap.registration.prior_check): innovations of a prior against the
aligner scale the noise of whichever of the two the data say is worse than stated."""
from __future__ import annotations

import numpy as np
import pytest

from tofmap.registration.aligner import Alignment
from tofmap.registration.prior_check import PriorCheck
from tofmap.rigid import from_twist_about

H = np.diag([4e5] * 3 + [1e5] * 3)            # the aligner's information (1/rad², 1/m²)


def feed(check: PriorCheck, prior_var: float, aligner_var: float, shares: np.ndarray, seed: int = 0) -> None:
    """Frames whose prior information is ``shares`` × H (varying how much each of the two
    weighs), with true errors ``prior_var`` and ``aligner_var`` times the stated ones."""
    rng = np.random.default_rng(seed)
    for share in shares:
        lam = H * share
        prior_error = rng.standard_normal(6) * np.sqrt(prior_var / np.diag(lam))
        aligner_error = rng.standard_normal(6) * np.sqrt(aligner_var / np.diag(H))
        fit = from_twist_about(aligner_error - prior_error, np.zeros(3), 1.0)
        res = Alignment(fit, 1.0, 0.01, np.ones(6), 0, True, np.zeros((0, 6)), H.copy(), np.zeros(3), fit)
        check.observe(res, np.eye(4), lam)


MIXED = np.geomspace(0.05, 20.0, 25)            # frames where either weighs most, and both alike


def test_noise_as_stated_keeps_both_weights():
    check = PriorCheck()
    feed(check, 1.0, 1.0, MIXED)
    for name in ("rotation", "translation"):
        assert check.prior_scale[name] <= 2.0 and check.aligner_scale[name] <= 2.0
        assert 0.5 <= check.weight(name) <= 2.0


@pytest.mark.parametrize("prior_var, aligner_var", [(100.0, 1.0), (1.0, 25.0)])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_noisier_of_the_two_is_found(prior_var, aligner_var, seed):
    """The culprit's scale within a factor of 3 (25 frames of χ² noise), the other's well below it."""
    check = PriorCheck()
    feed(check, prior_var, aligner_var, MIXED, seed=seed)
    for name in ("rotation", "translation"):
        culprit, other = (check.prior_scale, check.aligner_scale) if prior_var > 1 else \
            (check.aligner_scale, check.prior_scale)
        true = max(prior_var, aligner_var)
        assert true / 3 <= culprit[name] <= true * 3 and other[name] <= culprit[name] / 3, (culprit, other)


def test_where_the_frames_cannot_tell_the_prior_keeps_its_stated_noise():
    """Every frame with the same shares (a still camera): the excess is put on the aligner."""
    check = PriorCheck()
    feed(check, 1.0, 30.0, np.full(25, 0.5))
    assert check.prior_scale["rotation"] == 1.0 and check.aligner_scale["rotation"] > 10.0


def test_the_scaled_information_weighs_each_block_by_its_weight():
    check = PriorCheck()
    check.prior_scale.update(rotation=4.0, translation=1.0)
    check.aligner_scale.update(rotation=1.0, translation=9.0)
    info = np.diag([1.0] * 3 + [2.0] * 3)
    np.testing.assert_allclose(np.diag(check.scaled(info)), [0.25] * 3 + [18.0] * 3)


def test_a_rejected_fit_or_one_without_information_is_not_counted():
    check = PriorCheck()
    fit = from_twist_about(np.full(6, 0.1), np.zeros(3), 1.0)
    rejected = Alignment(fit, 0.1, 1.0, np.ones(6), 0, False, np.zeros((0, 6)), H.copy(), np.zeros(3), fit)
    silent = Alignment(fit, 1.0, 0.01, np.ones(6), 6, True, np.eye(6), np.zeros((6, 6)), np.zeros(3), fit)
    for res in (rejected, silent):
        check.observe(res, np.eye(4), H)
    assert check.prior_scale == {"rotation": 1.0, "translation": 1.0} and not any(check._seen.values())
