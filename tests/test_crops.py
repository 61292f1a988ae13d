"""The ground-truth crop of the oracle protocol (mvpvnet.eval.crops), against the projection it centres."""
from types import SimpleNamespace

import numpy as np
import pytest

from mvpvnet.eval.crops import crop_label, crop_origin, gt_crops, parse_crop
from mvpvnet.geometry import project


def _sample(t, H=180, W=320):
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 89.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    return SimpleNamespace(K=K, R=np.eye(3), t=np.asarray(t, float), baseline=0.06,
                           left=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                           right=rng.integers(0, 256, (H, W, 3), dtype=np.uint8))


def test_the_crop_is_centred_on_each_views_projected_centre():
    kp3 = np.vstack([np.random.default_rng(1).uniform(-0.03, 0.03, (8, 3)), [[0.0, 0.0, 0.01]]])
    s = _sample([0.05, -0.02, 0.8])
    images, Ks, offsets = gt_crops(s, kp3, (64, 48), views=2)
    assert [im.shape for im in images] == [(48, 64, 3)] * 2
    for v, (img, Kc, (x0, y0)) in enumerate(zip(images, Ks, offsets)):
        t = s.t - [0.06 * v, 0, 0]
        uv = project(kp3[-1:], Kc, s.R, t)[0]  # the centre in the crop's pixels, by the crop's K
        assert abs(uv[0] - 31.5) <= 0.5 and abs(uv[1] - 23.5) <= 0.5
        np.testing.assert_array_equal(img, [s.left, s.right][v][y0:y0 + 48, x0:x0 + 64])
    assert offsets[0][0] > offsets[1][0]  # the right view sees the object further left
    _, Ks_shared, shared = gt_crops(s, kp3, (64, 48), views=2, shared=True)
    assert shared[0] == shared[1] == offsets[0] and np.allclose(Ks_shared[0], Ks_shared[1])


def test_a_crop_at_the_border_stays_inside_the_image():
    assert crop_origin((2.0, 170.0), (64, 48), (180, 320)) == (0, 132)
    assert crop_origin((319.0, 0.0), (64, 48), (180, 320)) == (256, 0)
    with pytest.raises(ValueError, match="crop: 400x48 px is larger than the 320x180 images"):
        crop_origin((10.0, 10.0), (400, 48), (180, 320))


@pytest.mark.parametrize("value,match", [("180", "expected WxH"), ("axb", "expected WxH"), ("8x8", "at least 16x16")])
def test_parse_crop_refuses(value, match):
    with pytest.raises(ValueError, match=match):
        parse_crop(value)


def test_parse_crop_and_label():
    assert parse_crop("180x120") == (180, 120) == parse_crop((180, 120))
    assert crop_label((180, 120)) == " (GT crop 180x120, oracle)"


def test_eval_cli_refuses_another_crop(capsys):
    from mvpvnet.cli.evaluate import main
    assert main(["--checkpoint", "x.pt", "--crop", "box", "180x120"]) != 0
    assert "--crop: the only crop is 'gt'" in capsys.readouterr().err
