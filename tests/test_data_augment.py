"""The four augmentations: each changes what it should and nothing else."""

import colorsys

import numpy as np
import pytest
import torch

from robobert.data import AugmentConfig, Augmenter
from robobert.data.augment import hsv_jitter, hsv_to_rgb, rgb_to_hsv, sample_beta, translate

OFF = AugmentConfig.none()


def make_batch(b=6, to=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "images": {"rgb_static": torch.randint(0, 256, (b, to, 20, 24, 3), generator=g, dtype=torch.uint8),
                   "rgb_gripper": torch.randint(0, 256, (b, to, 10, 10, 3), generator=g, dtype=torch.uint8)},
        "actions": torch.rand(b, 16, 7, generator=g) * 2 - 1,
        "action_is_pad": torch.arange(16).expand(b, 16) >= torch.randint(8, 17, (b, 1), generator=g),
        "proprio": torch.randn(b, to, 15, generator=g),
        "instruction": [f"sentence {i}" for i in range(b)],
        "task": [f"task_{i}" for i in range(b)],
    }


def _untouched(out, batch, keys=("actions", "action_is_pad", "proprio", "instruction", "task")):
    for k in keys:
        if isinstance(batch[k], torch.Tensor):
            assert torch.equal(out[k], batch[k]), k
        else:
            assert out[k] == batch[k], k


def test_all_off_only_converts_to_float():
    batch = make_batch()
    out = Augmenter(OFF).images(batch)
    for c, x in batch["images"].items():
        assert out["images"][c].dtype == torch.float32
        torch.testing.assert_close(out["images"][c], x.float() / 255)
    _untouched(out, batch)
    assert Augmenter(OFF).mixup(batch) is batch


def test_salt_and_pepper_replaces_the_expected_fraction_with_black_or_white():
    batch = make_batch(b=8)
    cfg = OFF.replace(salt_pepper=True, salt_pepper_snr=0.9, salt_pepper_prob=1.0)
    out = Augmenter(cfg).images(batch, torch.Generator().manual_seed(1))
    _untouched(out, batch)
    x0, x1 = batch["images"]["rgb_static"].float() / 255, out["images"]["rgb_static"]
    changed = (x0 != x1).any(-1)
    frac = changed.float().mean().item()
    assert 0.08 < frac < 0.11  # ~ (1 - snr), minus pixels already black/white
    px = x1[changed]
    assert bool(((px == 0).all(-1) | (px == 1).all(-1)).all())  # impulses: all channels black or white
    assert 0.35 < (px == 0).all(-1).float().mean().item() < 0.65  # half salt, half pepper
    # frames get independent noise
    assert not torch.equal(changed[:, 0], changed[:, 1])


def test_salt_and_pepper_probability_selects_whole_samples():
    batch = make_batch(b=64)
    cfg = OFF.replace(salt_pepper=True, salt_pepper_prob=0.5)
    out = Augmenter(cfg).images(batch, torch.Generator().manual_seed(2))
    x0 = batch["images"]["rgb_static"].float() / 255
    hit = (out["images"]["rgb_static"] != x0).flatten(1).any(1)
    assert 16 < int(hit.sum()) < 48
    p0 = Augmenter(cfg.replace(salt_pepper_prob=0.0)).images(batch)
    torch.testing.assert_close(p0["images"]["rgb_static"], x0)


def test_translation_moves_all_frames_of_a_window_alike():
    b, to = 5, 3
    img = torch.zeros(b, to, 30, 40, 3)
    for t in range(to):
        img[:, t, 10 + t, 15 + 2 * t] = 1.0  # a different dot per frame
    batch = {"images": {"cam": img}, "actions": torch.zeros(b, 4, 2)}
    cfg = OFF.replace(translate=True, translate_amplitude=0.15)
    out = Augmenter(cfg).images(batch, torch.Generator().manual_seed(3))["images"]["cam"]
    shifts = set()
    for i in range(b):
        moves = []
        for t in range(to):
            pos = torch.nonzero(out[i, t, ..., 0])
            assert len(pos) == 1  # the dot moved, nothing else appeared
            moves.append((int(pos[0, 0]) - (10 + t), int(pos[0, 1]) - (15 + 2 * t)))
        assert len(set(moves)) == 1  # same shift for every frame of the window
        dy, dx = moves[0]
        assert abs(dy) <= round(0.15 * 30) and abs(dx) <= round(0.15 * 40)
        shifts.add(moves[0])
    assert len(shifts) > 1  # but different per sample


def test_translate_is_an_exact_integer_shift_with_padding():
    x = torch.arange(2 * 1 * 4 * 5 * 1, dtype=torch.float32).view(2, 1, 4, 5, 1) + 1
    out = translate(x, torch.tensor([[1, -2], [0, 0]]), "zeros")
    torch.testing.assert_close(out[1], x[1])
    expected = torch.zeros(4, 5)
    expected[1:, :3] = x[0, 0, :3, 2:, 0]
    torch.testing.assert_close(out[0, 0, ..., 0], expected)
    border = translate(x, torch.tensor([[1, -2], [0, 0]]), "border")
    torch.testing.assert_close(border[0, 0, 0, :3, 0], x[0, 0, 0, 2:, 0])  # top row copies the edge


def test_hsv_round_trip_matches_colorsys():
    rgb = torch.rand(500, 3, generator=torch.Generator().manual_seed(4))
    hsv = rgb_to_hsv(rgb)
    ref = torch.tensor([colorsys.rgb_to_hsv(*map(float, p)) for p in rgb])
    torch.testing.assert_close(hsv, ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(hsv_to_rgb(hsv), rgb, atol=1e-5, rtol=0)


def test_color_jitter_stays_in_range_and_is_consistent_across_frames_and_cameras():
    b = 4
    base = torch.rand(b, 1, 8, 8, 3, generator=torch.Generator().manual_seed(5))
    same = base.expand(b, 2, 8, 8, 3).contiguous()
    batch = {"images": {"a": (same * 255).round().to(torch.uint8), "b": (same * 255).round().to(torch.uint8)},
             "actions": torch.zeros(b, 4, 7)}
    cfg = OFF.replace(color_jitter=True, jitter_hue=0.5, jitter_saturation=0.9, jitter_value=0.9)
    out = Augmenter(cfg).images(batch, torch.Generator().manual_seed(6))
    a, c = out["images"]["a"], out["images"]["b"]
    assert float(a.min()) >= 0.0 and float(a.max()) <= 1.0
    torch.testing.assert_close(a[:, 0], a[:, 1])  # frames alike
    torch.testing.assert_close(a, c)  # cameras alike
    assert not torch.allclose(a, batch["images"]["a"].float() / 255, atol=1e-3)
    assert not torch.allclose(a[0], a[1])  # samples differ
    _untouched(out, batch, keys=("actions",))


def test_value_jitter_only_scales_brightness():
    x = torch.rand(3, 2, 4, 4, 3, generator=torch.Generator().manual_seed(7)) * 0.5
    zeros = torch.zeros(3)
    out = hsv_jitter(x, zeros, torch.ones(3), torch.tensor([0.5, 1.0, 1.5]))
    torch.testing.assert_close(out, x * torch.tensor([0.5, 1.0, 1.5]).view(3, 1, 1, 1, 1), atol=1e-5, rtol=0)


def test_mixup_is_a_convex_combination_of_images_language_and_actions():
    batch = Augmenter(OFF).images(make_batch(b=8))
    g = torch.Generator().manual_seed(8)
    batch["lang_emb"] = torch.randn(8, 5, 12, generator=g)
    batch["lang_mask"] = torch.arange(5).expand(8, 5) < torch.randint(1, 6, (8, 1), generator=g)
    out = Augmenter(OFF.replace(mixup=True)).mixup(batch, torch.Generator().manual_seed(9))
    lam, perm = float(out["mixup_lambda"]), out["mixup_perm"]
    assert 0.0 <= lam <= 1.0 and sorted(perm.tolist()) == list(range(8)) and perm.tolist() != list(range(8))
    for c in batch["images"]:
        x = batch["images"][c]
        torch.testing.assert_close(out["images"][c], lam * x + (1 - lam) * x[perm])
    torch.testing.assert_close(out["lang_emb"], lam * batch["lang_emb"] + (1 - lam) * batch["lang_emb"][perm])
    torch.testing.assert_close(out["actions"], lam * batch["actions"] + (1 - lam) * batch["actions"][perm])
    torch.testing.assert_close(out["proprio"], lam * batch["proprio"] + (1 - lam) * batch["proprio"][perm])
    assert torch.equal(out["lang_mask"], batch["lang_mask"] | batch["lang_mask"][perm])
    assert torch.equal(out["action_is_pad"], batch["action_is_pad"] | batch["action_is_pad"][perm])
    assert out["instruction"] == batch["instruction"] and out["task"] == batch["task"]
    assert not torch.allclose(out["actions"], batch["actions"])  # it really mixes
    # proprio can be left alone
    kept = Augmenter(OFF.replace(mixup=True, mixup_proprio=False)).mixup(batch, torch.Generator().manual_seed(9))
    assert torch.equal(kept["proprio"], batch["proprio"])


def test_mixup_lambda_follows_beta_alpha():
    g = torch.Generator().manual_seed(10)
    lams = np.array([sample_beta(0.4, g) for _ in range(4000)])
    assert abs(lams.mean() - 0.5) < 0.03
    assert abs(lams.var() - 0.25 / 1.8) < 0.01  # Beta(a, a): var = 1 / (4 (2a + 1))
    assert (lams < 0.1).mean() > 0.2  # U-shaped for alpha < 1
    a = [sample_beta(0.4, torch.Generator().manual_seed(3)) for _ in range(2)]
    assert a[0] == a[1]


def test_mixup_of_uint8_images_converts_them():
    batch = make_batch(b=4)
    out = Augmenter(OFF.replace(mixup=True)).mixup(batch, torch.Generator().manual_seed(11))
    lam, perm = float(out["mixup_lambda"]), out["mixup_perm"]
    x = batch["images"]["rgb_gripper"].float() / 255
    torch.testing.assert_close(out["images"]["rgb_gripper"], lam * x + (1 - lam) * x[perm])


def test_generator_makes_it_reproducible_and_default_config_runs():
    batch = make_batch()
    aug = Augmenter(AugmentConfig(translate=True))
    o1 = aug.images(batch, torch.Generator().manual_seed(12))
    o2 = aug.images(batch, torch.Generator().manual_seed(12))
    for c in batch["images"]:
        assert torch.equal(o1["images"][c], o2["images"][c])
        assert float(o1["images"][c].min()) >= 0 and float(o1["images"][c].max()) <= 1


def test_bad_images_and_config():
    from robobert.config import ConfigError

    with pytest.raises(ValueError, match=r"\(B, To, H, W, 3\)"):
        Augmenter().images({"images": {"c": torch.zeros(2, 3, 8, 8, dtype=torch.uint8)}})
    with pytest.raises(ConfigError, match="salt_pepper_snr"):
        AugmentConfig(salt_pepper_snr=1.5)
    with pytest.raises(ConfigError, match="mixup_alpha"):
        AugmentConfig(mixup_alpha=0)


def test_hsv_jitter_matches_a_colorsys_reference():
    g = torch.Generator().manual_seed(13)
    x = torch.rand(3, 1, 5, 6, 3, generator=g)
    x[0, 0, 0, 0] = torch.tensor([0.3, 0.3, 0.3])  # grey: hue undefined, stays grey
    hue, sat, val = torch.tensor([0.1, -0.3, 0.45]), torch.tensor([1.3, 0.6, 1.0]), torch.tensor([0.8, 1.2, 1.0])
    out = hsv_jitter(x, hue, sat, val)
    ref = torch.empty_like(x)
    for b in range(3):
        for idx in np.ndindex(1, 5, 6):
            h, s, v = colorsys.rgb_to_hsv(*map(float, x[b][idx]))
            h = (h + float(hue[b])) % 1.0
            s, v = min(1.0, s * float(sat[b])), min(1.0, v * float(val[b]))
            ref[b][idx] = torch.tensor(colorsys.hsv_to_rgb(h, s, v))
    torch.testing.assert_close(out, ref, atol=2e-5, rtol=0)
