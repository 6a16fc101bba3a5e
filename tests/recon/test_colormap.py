"""The depth pictures' colours are matplotlib's Spectral, without matplotlib."""

import numpy as np
import pytest

from recon.core.colormap import colorize_depth, depth_picture, spectral_lut


def test_the_lookup_table_is_matplotlibs_spectral():
    colormaps = pytest.importorskip("matplotlib", reason="the comparison needs matplotlib").colormaps
    expected = colormaps["Spectral"](np.linspace(0, 1, 256))[:, :3]
    np.testing.assert_allclose(spectral_lut(), expected, atol=1e-12)
    depth = np.linspace(-0.1, 1.1, 1000).reshape(20, 50)
    index = np.clip(np.floor(depth * 256), 0, 255).astype(int)
    np.testing.assert_array_equal(colorize_depth(depth), (expected[index] * 255).astype(np.uint8))


def test_depth_picture_is_near_warm_far_cool_and_white_outside_the_mask():
    depth = np.tile(np.linspace(1.0, 5.0, 8), (4, 1))
    mask = np.ones_like(depth, bool)
    mask[0, 0] = False
    picture = depth_picture(depth, mask)
    assert tuple(picture[0, 0]) == (255, 255, 255)
    near, far = picture[1, 0].astype(int), picture[1, -1].astype(int)
    assert near[0] > near[2] and far[2] > far[0]  # red near, blue-violet far
