"""SPEC 6 augmentation: colour jitter on every view, crop + rotation on the base view only."""
import torch

from retouch_rl.data import AugmentConfig, augment_images
from retouch_rl.data.augment import color_jitter, crop_rotate


def views(b=4, size=32):
    g = torch.Generator().manual_seed(0)
    return {v: torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8, generator=g) for v in ("wrist", "front", "side")}


def test_same_seed_same_images_and_uint8_shapes_kept():
    x = views()
    a = augment_images(x, AugmentConfig(), torch.Generator().manual_seed(1))
    b = augment_images(x, AugmentConfig(), torch.Generator().manual_seed(1))
    c = augment_images(x, AugmentConfig(), torch.Generator().manual_seed(2))
    for v in x:
        assert a[v].dtype == torch.uint8 and a[v].shape == x[v].shape
        assert torch.equal(a[v], b[v])
        assert not torch.equal(a[v], c[v])


def test_zero_strength_is_the_identity():
    x = views()
    none = AugmentConfig(brightness=0, contrast=0, saturation=0, crop_area=1.0, rotation_deg=0)
    out = augment_images(x, none, torch.Generator().manual_seed(0))
    for v in x:
        assert (out[v].int() - x[v].int()).abs().max() <= 1


def test_only_the_base_view_is_cropped_and_rotated():
    x = views()
    geometry_only = AugmentConfig(brightness=0, contrast=0, saturation=0)
    out = augment_images(x, geometry_only, torch.Generator().manual_seed(0))
    assert (out["wrist"].int() - x["wrist"].int()).abs().max() <= 1
    assert (out["side"].int() - x["side"].int()).abs().max() <= 1
    assert (out["front"].int() - x["front"].int()).abs().float().mean() > 10


def test_jitter_factors_stay_in_their_ranges():
    img = torch.full((64, 8, 8, 3), 0.5)
    cfg = AugmentConfig(contrast=0, saturation=0)
    out = color_jitter(img.clone(), cfg, torch.Generator().manual_seed(0))
    f = out[:, 0, 0, 0] / 0.5
    assert f.min() >= 0.7 - 1e-6 and f.max() <= 1.3 + 1e-6 and f.std() > 0.1
    gray = torch.full((4, 8, 8, 3), 0.3)
    out = color_jitter(gray.clone(), AugmentConfig(brightness=0), torch.Generator().manual_seed(0))
    assert torch.allclose(out, gray, atol=1e-6)  # contrast and saturation leave a flat gray image alone


def test_crop_keeps_95_percent_of_the_area():
    # A bright centre square grows by 1/sqrt(0.95) in each direction under the crop's zoom.
    img = torch.zeros(1, 3, 101, 101)
    img[:, :, 30:71, 30:71] = 1.0
    out = crop_rotate(img, AugmentConfig(rotation_deg=0.0), torch.Generator().manual_seed(0))
    assert abs(out.sum().item() / img.sum().item() - 1 / 0.95) < 0.02
