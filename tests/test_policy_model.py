"""Shapes, masking and caching of the policy's components (tiny models, synthetic inputs)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import FusionConfig, TextConfig, UnetConfig
from robobert.policy.fusion import FusionDecoder
from robobert.policy.normalize import Normalizer
from robobert.policy.testing import micro_config
from robobert.policy.unet import ConditionalUnet1D

torch.set_num_threads(1)


def _images(cameras, b, to, sizes, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {c: torch.randint(0, 256, (b, to, sizes[c], sizes[c], 3), dtype=torch.uint8, generator=g) for c in cameras}


def _stats(a):
    return {"min": -np.ones(a), "max": np.ones(a), "mean": np.zeros(a), "std": np.ones(a)}


@pytest.mark.parametrize("cameras,action_dim,proprio_dim,vision", [
    (("rgb_static", "rgb_gripper"), 7, 0, "conv"),
    (("rgb_static",), 4, 15, "conv"),
    (("front", "wrist", "side"), 10, 3, "clip"),
])
def test_shapes_for_camera_sets_and_action_dims(bert, clip, cameras, action_dim, proprio_dim, vision):
    cfg = micro_config(cameras=cameras, action_dim=action_dim, proprio_dim=proprio_dim, text_encoder_path=bert,
                       vision=vision, vision_path=clip, image_size=None)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(action_dim))
    sizes = {c: s for c, s in zip(cameras, (40, 24, 32))}
    b = 3
    batch = {"images": _images(cameras, b, cfg.n_obs_steps, sizes), "actions": torch.rand(b, cfg.horizon, action_dim),
             "action_is_pad": torch.zeros(b, cfg.horizon, dtype=torch.bool), "instruction": ["open the drawer"] * b}
    if proprio_dim:
        batch["proprio"] = torch.randn(b, cfg.n_obs_steps, proprio_dim)
    loss, logs = policy.loss(batch)
    assert loss.ndim == 0 and torch.isfinite(loss) and logs["loss"] == pytest.approx(loss.item())
    loss.backward()
    tokens = policy.encode_images(batch["images"])
    for c in cameras:
        assert tokens[c].shape[:2] == (b, cfg.n_obs_steps) and tokens[c].shape[-1] == policy.vision.dim
    chunk = policy.predict_chunk(batch["images"], "push the button", proprio=batch.get("proprio"))
    assert chunk.shape == (b, cfg.horizon, action_dim)
    obs = {"images": {c: batch["images"][c][0, 0].numpy() for c in cameras}}
    if proprio_dim:
        obs["proprio"] = np.zeros(proprio_dim, np.float32)
    action = policy.act(obs, "push the button")
    assert action.shape == (action_dim,) and action.dtype == np.float32
    assert action[-1] in (-1.0, 1.0)


def test_vit_tokens_follow_input_resolution(clip):
    """Patch tokens only (no CLS), position embeddings interpolated for sizes other than the ViT's."""
    from robobert.policy.configuration import VisionConfig
    from robobert.policy.vision import ClipPatchEncoder

    enc = ClipPatchEncoder(VisionConfig(backbone="clip", model=str(clip)))
    for h, w in ((32, 32), (64, 48), (16, 16)):
        out = enc(torch.randn(2, 3, h, w))
        assert out.shape == (2, (h // 8) * (w // 8), enc.dim)


def test_resize_to_configured_size(bert):
    cfg = micro_config(cameras=("rgb_static", "rgb_gripper"), text_encoder_path=bert, image_size=32, vision="conv")
    policy = RoboBERTPolicy(cfg)
    tokens = policy.encode_images(_images(cfg.cameras, 2, 2, {"rgb_static": 200, "rgb_gripper": 84}))
    # conv: two stride-2 blocks, 32 -> 8 per side, for both cameras whatever their native size
    assert tokens["rgb_static"].shape[2] == tokens["rgb_gripper"].shape[2] == 64


@pytest.mark.parametrize("connector", [True, False])
def test_padding_does_not_change_the_condition(bert, connector):
    """Extra padding tokens (even with garbage features) leave the fused condition unchanged."""
    base = micro_config(text_encoder_path=bert, cameras=("rgb_static",))
    cfg = base.replace(text=TextConfig(**{**base.text.to_dict(), "connector": connector}))
    policy = RoboBERTPolicy(cfg).eval()
    images = _images(cfg.cameras, 2, 2, {"rgb_static": 32})
    tokens = policy.encode_images(images)
    emb, mask = policy.encode_instructions(["open the drawer", "push the red block into the drawer"])
    assert mask.dtype == torch.bool and not mask[0].all() and mask[1].all()
    with torch.no_grad():
        ref = policy.condition(tokens, emb, mask)
        alone_emb, alone_mask = policy.encode_instructions(["open the drawer"])
        alone = policy.condition({c: t[:1] for c, t in tokens.items()}, alone_emb, alone_mask)
        extra = 5
        garbage = torch.randn(2, extra, emb.shape[-1]) * 100
        padded = policy.condition(tokens, torch.cat([emb, garbage], 1),
                                  torch.cat([mask, torch.zeros(2, extra, dtype=torch.bool)], 1))
        emb_g = emb.clone()
        emb_g[~mask] = 1e3  # garbage in the existing padding slots
        in_place = policy.condition(tokens, emb_g, mask)
    torch.testing.assert_close(padded, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(in_place, ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(alone, ref[:1], atol=1e-4, rtol=1e-4)
    # and the mask matters: unmasking the garbage changes the result
    with torch.no_grad():
        leak = policy.condition(tokens, emb_g, torch.ones_like(mask))
    assert not torch.allclose(leak, ref, atol=1e-3)


def test_fusion_maxpool_over_valid_queries_only():
    fusion = FusionDecoder(FusionConfig(d_model=16, layers=1, heads=2, ff_dim=32, dropout=0.0), 8, ("a", "b"), 2).eval()
    q = torch.randn(2, 5, 16)
    mask = torch.tensor([[True, True, False, False, False], [True] * 5])
    tokens = {"a": torch.randn(2, 2, 4, 8), "b": torch.randn(2, 2, 3, 8)}
    out = fusion(q, mask, tokens)
    assert out.shape == (2, 2, 16)
    out2 = fusion(torch.cat([q[:1, :2], torch.randn(1, 9, 16)], 1), torch.tensor([[True, True] + [False] * 9]),
                  {k: v[:1] for k, v in tokens.items()})
    torch.testing.assert_close(out2, out[:1], atol=1e-5, rtol=1e-5)
    # each frame is fused on its own: changing frame 1's images leaves frame 0's vector alone
    tokens2 = {k: v.clone() for k, v in tokens.items()}
    tokens2["a"][:, 1] += 1.0
    out3 = fusion(q, mask, tokens2)
    torch.testing.assert_close(out3[:, 0], out[:, 0])
    assert not torch.allclose(out3[:, 1], out[:, 1])
    # cameras are told apart by their embeddings (attention alone is blind to key order): swapping the
    # tokens of two cameras changes the result
    a, b = torch.randn(2, 2, 3, 8), torch.randn(2, 2, 3, 8)
    assert not torch.allclose(fusion(q, mask, {"a": a, "b": b}), fusion(q, mask, {"a": b, "b": a}), atol=1e-4)


def test_text_cache_matches_uncached_and_is_reused(bert):
    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert))
    enc = policy.text_encoder
    assert enc.frozen
    sentences = ["open the drawer", "turn on the led light", "open the drawer"]
    emb, mask = policy.encode_instructions(sentences)
    assert len(enc._cache) == 2
    direct, dmask = enc._encode(sentences)
    torch.testing.assert_close(mask, dmask)
    torch.testing.assert_close(emb[mask], direct[dmask], atol=1e-5, rtol=1e-5)
    assert (emb[~mask] == 0).all()
    cached = enc._cache["open the drawer"]
    policy.encode_instructions(["open the drawer"])
    assert enc._cache["open the drawer"] is cached
    assert emb.shape[1] <= policy.config.text.max_length


def test_max_length_truncates(bert):
    cfg = micro_config(text_encoder_path=bert)
    cfg = cfg.replace(text=TextConfig(**{**cfg.text.to_dict(), "max_length": 5}))
    policy = RoboBERTPolicy(cfg)
    emb, mask = policy.encode_instructions(["open the drawer and push the button and turn on the led"])
    assert emb.shape[1] == 5 and mask.all()


def test_trainable_text_encoder_gets_gradients_and_no_cache(bert):
    cfg = micro_config(text_encoder_path=bert)
    cfg = cfg.replace(text=TextConfig(**{**cfg.text.to_dict(), "trainable": True}))
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    emb, _ = policy.encode_instructions(["open the drawer"])
    assert emb.requires_grad and not policy.text_encoder._cache
    batch = {"images": _images(cfg.cameras, 2, 2, {"rgb_static": 32, "rgb_gripper": 32}),
             "actions": torch.rand(2, cfg.horizon, 7), "instruction": ["open the drawer", "push the button"]}
    policy.loss(batch)[0].backward()
    grads = [p.grad for p in policy.text_encoder.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


def test_lang_emb_from_batch_is_used(bert):
    """loss() uses batch["lang_emb"]/["lang_mask"] (robotic mixup) instead of re-encoding instructions."""
    cfg = micro_config(text_encoder_path=bert)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    batch = {"images": _images(cfg.cameras, 2, 2, {"rgb_static": 32, "rgb_gripper": 32}),
             "actions": torch.rand(2, cfg.horizon, 7), "instruction": ["open the drawer", "push the button"]}
    batch["lang_emb"], batch["lang_mask"] = policy.encode_instructions(batch["instruction"])
    torch.manual_seed(0)
    a = policy.loss(batch)[0]
    torch.manual_seed(0)
    b = policy.loss({k: v for k, v in batch.items() if k not in ("lang_emb", "lang_mask")})[0]
    torch.manual_seed(0)
    c = policy.loss({**batch, "lang_emb": batch["lang_emb"] * 0 + 3.0})[0]
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_unet_shapes_and_step_conditioning():
    net = ConditionalUnet1D(5, 12, down_dims=(16, 32, 64), kernel_size=5, n_groups=8, step_embed_dim=16)
    x, cond = torch.randn(3, 16, 5), torch.randn(3, 12)
    out = net(x, torch.tensor([0, 5, 9]), cond)
    assert out.shape == (3, 16, 5)
    assert not torch.allclose(net(x, torch.tensor([1, 1, 1]), cond), net(x, torch.tensor([50, 50, 50]), cond))
    assert not torch.allclose(net(x, torch.tensor([1, 1, 1]), cond), net(x, torch.tensor([1, 1, 1]), cond + 1))


def test_horizon_must_divide_downsampling():
    from robobert.config import ConfigError

    with pytest.raises(ConfigError, match="divisible"):
        micro_config(horizon=10, unet=UnetConfig(down_dims=(16, 32, 64), kernel_size=3, n_groups=4))


def test_normalizer_limits_round_trip_and_constant_dims():
    norm = Normalizer(3, 0, "limits")
    with pytest.raises(RuntimeError, match="set_action_stats"):
        norm.normalize(torch.zeros(1, 3))
    norm.set_stats({"min": np.array([-2.0, 0.0, 1.0]), "max": np.array([2.0, 10.0, 1.0])})
    x = torch.tensor([[-2.0, 0.0, 1.0], [2.0, 10.0, 1.0], [0.0, 5.0, 1.0]])
    n = norm.normalize(x)
    torch.testing.assert_close(n, torch.tensor([[-1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]]))
    torch.testing.assert_close(norm.unnormalize(n), x)
    with pytest.raises(ValueError, match="max < min"):
        norm.set_stats({"min": np.zeros(3), "max": -np.ones(3)})
    with pytest.raises(ValueError, match="NaN"):
        norm.set_stats({"min": np.array([0, np.nan, 0]), "max": np.ones(3)})
    none = Normalizer(3, 0, "none")
    torch.testing.assert_close(none.unnormalize(none.normalize(x * 7)), x * 7)


def test_proprio_dropout_replaces_the_robot_state_by_its_mean(bert):
    """``loss(proprio_dropout=1)`` trains on the statistics' mean whatever the batch's robot state was; without it
    the state changes the loss."""
    cfg = micro_config(proprio_dim=3, text_encoder_path=bert)
    torch.manual_seed(0)
    policy = RoboBERTPolicy(cfg).eval()  # no module dropout: the diffusion noise is the loss's only draw
    policy.set_action_stats({**_stats(7), "proprio_mean": np.array([1.0, -2.0, 0.5]), "proprio_std": np.ones(3)})
    b = 4
    batch = {"images": _images(cfg.cameras, b, cfg.n_obs_steps, {"rgb_static": 32, "rgb_gripper": 32}),
             "actions": torch.rand(b, cfg.horizon, 7), "instruction": ["open the drawer"] * b,
             "proprio": torch.randn(b, cfg.n_obs_steps, 3)}
    other = {**batch, "proprio": torch.randn(b, cfg.n_obs_steps, 3) * 3}
    at_mean = {**batch, "proprio": policy.normalizer.proprio_mean.expand(b, cfg.n_obs_steps, 3).clone()}

    def loss(batch, p=0.0, draw_first=False):
        torch.manual_seed(1)
        if draw_first:  # the draw proprio_dropout makes, so that the diffusion noise after it is the same
            torch.rand(b, 1, 1)
        with torch.no_grad():
            return policy.loss(batch, proprio_dropout=p)[0]

    torch.testing.assert_close(loss(batch, 1.0), loss(other, 1.0))
    torch.testing.assert_close(loss(batch, 1.0), loss(at_mean, draw_first=True))
    assert not torch.allclose(loss(batch), loss(other))


def test_constant_proprio_dimension_passes_through_centred():
    """A zero std given directly gets the same rule as the data statistics (std 1), not a tiny divisor."""
    from robobert.data.stats import proprio_stats

    norm = Normalizer(2, 2, "limits")
    norm.set_stats({"min": -np.ones(2), "max": np.ones(2), "proprio_mean": np.array([1.0, 3.0]),
                    "proprio_std": np.array([2.0, 0.0])})
    out = norm.normalize_proprio(torch.tensor([[5.0, 3.5]]))
    torch.testing.assert_close(out, torch.tensor([[2.0, 0.5]]))
    data = proprio_stats(np.array([[0.0, 3.0], [2.0, 3.0]], dtype=np.float32))
    np.testing.assert_allclose(data["proprio_std"], [1.0, 1.0])


def test_cache_filled_under_inference_mode_still_trains(bert):
    """A sentence first seen under torch.inference_mode (serving, validation) can later be trained on."""
    cfg = micro_config(text_encoder_path=bert)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    images = _images(cfg.cameras, 1, 2, {"rgb_static": 32, "rgb_gripper": 32})
    with torch.inference_mode():
        policy.predict_chunk(images, "open the drawer")
    batch = {"images": images, "actions": torch.rand(1, cfg.horizon, 7), "instruction": ["open the drawer"]}
    loss, _ = policy.loss(batch)
    loss.backward()
    assert policy.head.final[1].weight.grad is not None


@pytest.fixture
def native_bf16_cpu(monkeypatch):
    """Simulate a CPU with native bf16 (AMX): bf16 copies are used only there (test_policy_backend.py)."""
    from robobert.policy import precision

    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset({"avx2", "avx512f", "avx512_bf16", "amx_bf16"}))


def test_bf16_cpu_inference_of_the_vit_tracks_the_fp32_weights(bert, clip, native_bf16_cpu):
    cfg = micro_config(text_encoder_path=bert, vision="clip", vision_path=clip)
    cfg = cfg.replace(vision=cfg.vision.replace(cpu_inference_bf16=True))
    policy = RoboBERTPolicy(cfg)
    images = _images(cfg.cameras, 2, 2, {"rgb_static": 32, "rgb_gripper": 32})
    with torch.enable_grad():
        ref = policy.encode_images(images)["rgb_static"].detach()  # with gradients: the fp32 encoder
    with torch.no_grad():
        fast = policy.encode_images(images)["rgb_static"]
    assert policy.backend._vision_bf16 is not None and fast.dtype == torch.float32
    assert not torch.equal(fast, ref)  # really another precision ...
    assert ((fast - ref).norm() / ref.norm()) < 0.03  # ... close to the fp32 result
    with torch.no_grad():  # an in-place weight update is picked up (no stale copies)
        for p in policy.vision.parameters():
            p.mul_(1.5)
        moved = policy.encode_images(images)["rgb_static"]
    with torch.enable_grad():
        ref2 = policy.encode_images(images)["rgb_static"].detach()
    assert ((moved - ref2).norm() / ref2.norm()) < 0.03
    assert not torch.allclose(moved, fast, atol=1e-3)


def test_conv_as_matmul_matches_conv1d():
    from robobert.policy.unet import conv1d_as_matmul

    x, w, b = torch.randn(3, 6, 16), torch.randn(5, 6, 5), torch.randn(5)
    torch.testing.assert_close(conv1d_as_matmul(x, w, b), torch.nn.functional.conv1d(x, w, b, padding=2),
                               atol=1e-5, rtol=1e-5)


def test_bf16_cpu_sampling_of_the_unet_stays_close_to_fp32(bert, native_bf16_cpu):
    cfg = micro_config(text_encoder_path=bert, unet=UnetConfig(down_dims=(16, 32), kernel_size=3, n_groups=4,
                                                               step_embed_dim=16, cpu_inference_bf16=True))
    fast = RoboBERTPolicy(cfg)
    exact = RoboBERTPolicy(cfg.replace(unet=cfg.unet.replace(cpu_inference_bf16=False)))
    exact.load_state_dict(fast.state_dict())
    for p in (fast, exact):
        p.set_action_stats(_stats(7))
    images = _images(cfg.cameras, 2, 2, {"rgb_static": 32, "rgb_gripper": 32})
    a = fast.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    b = exact.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    assert fast.backend._head_bf16 is not None and exact.backend._head_bf16 is None
    assert not torch.equal(a, b)
    assert (a - b).abs().max() < 0.05  # actions in [-1, 1]


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_diffusion_loss_regresses_the_configured_target(prediction):
    from robobert.policy.configuration import DiffusionConfig
    from robobert.policy.diffusion import ActionDiffusion

    diff = ActionDiffusion(DiffusionConfig(scheduler="ddim", train_timesteps=50, inference_steps=5, prediction=prediction))
    actions = torch.rand(6, 8, 3) * 2 - 1

    def noise_of(noisy, steps):  # recovers the injected noise exactly
        ab = diff.train_scheduler.alphas_cumprod[steps].view(-1, 1, 1)
        return (noisy - ab.sqrt() * actions) / (1 - ab).sqrt()

    def clean(noisy, steps):
        return actions

    right, wrong = (noise_of, clean) if prediction == "epsilon" else (clean, noise_of)
    torch.manual_seed(0)
    assert diff.loss(right, actions).item() < 1e-8
    torch.manual_seed(0)
    assert diff.loss(wrong, actions).item() > 0.1  # the other target is not what is regressed
    # sampling with an oracle of the clean chunk lands on it
    if prediction == "sample":
        out = diff.sample(lambda x, t: actions, tuple(actions.shape), torch.device("cpu"), torch.Generator().manual_seed(0))
        assert torch.allclose(out, actions, atol=1e-4)


def test_diffusion_samples_noise_each_chunk_several_times_against_its_own_condition():
    from robobert.policy.configuration import DiffusionConfig
    from robobert.policy.diffusion import ActionDiffusion

    diff = ActionDiffusion(DiffusionConfig(scheduler="ddim", train_timesteps=50, inference_steps=5, prediction="sample"))
    actions = torch.rand(4, 8, 3) * 2 - 1
    valid = torch.ones(4, 8, dtype=torch.bool)
    valid[1, 5:] = False
    seen = {}

    def spy(noisy, steps):
        seen["noisy"], seen["steps"] = noisy, steps
        return actions.repeat_interleave(3, dim=0)  # the clean chunk of each copy: a zero loss

    torch.manual_seed(0)
    assert diff.loss(spy, actions, valid, samples=3).item() < 1e-10
    noisy, steps = seen["noisy"], seen["steps"]
    assert noisy.shape == (12, 8, 3) and steps.shape == (12,)
    # the three copies of one chunk carry their own noise (a wrong order would give other chunks' clean ones)
    ab = diff.train_scheduler.alphas_cumprod[steps].view(-1, 1, 1)
    noise = (noisy - ab.sqrt() * actions.repeat_interleave(3, dim=0)) / (1 - ab).sqrt()
    assert noise.abs().max() < 20 and not torch.allclose(noise[0], noise[1]) and not torch.allclose(noise[1], noise[2])
    # one sample is the plain loss, draw for draw
    torch.manual_seed(1)
    plain = diff.loss(lambda x, t: x, actions, valid)
    torch.manual_seed(1)
    assert diff.loss(lambda x, t: x, actions, valid, samples=1).item() == plain.item()
    with pytest.raises(ValueError, match="samples per chunk"):
        diff.loss(spy, actions, samples=0)


def test_policy_loss_with_diffusion_samples_trains_the_encoders_through_one_pass(bert):
    cfg = micro_config(text_encoder_path=bert)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    batch = {"images": _images(cfg.cameras, 3, 2, {"rgb_static": 32, "rgb_gripper": 32}),
             "actions": torch.rand(3, cfg.horizon, 7) * 2 - 1, "instruction": ["open the drawer"] * 3}
    calls = []
    head = policy.head.forward
    policy.head.forward = lambda x, t, cond: calls.append((x.shape[0], cond.shape[0])) or head(x, t, cond)
    loss, _ = policy.loss(batch, diffusion_samples=4)
    loss.backward()
    assert calls == [(12, 12)]  # 3 samples x 4 draws, each draw beside its own sample's condition
    vision_grads = [p.grad for p in policy.vision.parameters() if p.requires_grad]
    assert vision_grads and all(g is not None for g in vision_grads)


def test_tiny_preset_predicts_the_clean_chunk():
    from robobert.policy import make_preset

    assert make_preset("tiny").diffusion.prediction == "sample"
    assert make_preset("paper").diffusion.prediction == "epsilon"
