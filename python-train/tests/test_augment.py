"""Colour randomization (nqr_train.augment): a hue rotation keeps grey grey and
brightness the same, a third of a turn swaps the channels, and a share of 0 leaves
the batch and the random stream untouched (committed configs train as before); the
negative of `invert` is 1 - x, on the share asked for."""

import numpy as np
import torch

from nqr_train import augment


def test_hue_rotation_keeps_grey_and_brightness_and_a_third_turn_permutes_channels():
    R = augment.hue_rotation(1.1)
    np.testing.assert_allclose(R @ np.ones(3), np.ones(3), atol=1e-12)
    c = np.array([0.9, 0.2, 0.1])
    assert abs((R @ c).sum() - c.sum()) < 1e-12
    np.testing.assert_allclose(augment.hue_rotation(2 * np.pi / 3) @ c, [c[2], c[0], c[1]], atol=1e-12)


def test_recolour_changes_the_share_asked_for_and_nothing_at_zero():
    x = torch.rand(64, 4, 4, 3)
    rng = np.random.default_rng(0)
    y = augment.recolour(x, rng, 0.0)
    assert y is x and rng.random() == np.random.default_rng(0).random()
    y = augment.recolour(x, np.random.default_rng(1), 0.5)
    changed = (y - x).abs().amax((1, 2, 3)) > 1e-4
    assert 15 < int(changed.sum()) < 49
    torch.testing.assert_close(y.sum(-1), x.sum(-1), atol=1e-4, rtol=0)


def test_invert_turns_the_share_asked_for_negative_and_nothing_at_zero():
    x = torch.rand(64, 4, 4, 3)
    rng = np.random.default_rng(0)
    assert augment.invert(x, rng, 0.0) is x and rng.random() == np.random.default_rng(0).random()
    y = augment.invert(x, np.random.default_rng(1), 0.3)
    flipped = (y - (1 - x)).abs().amax((1, 2, 3)) < 1e-6
    kept = (y - x).abs().amax((1, 2, 3)) < 1e-6
    assert bool((flipped ^ kept).all()) and 8 < int(flipped.sum()) < 32
