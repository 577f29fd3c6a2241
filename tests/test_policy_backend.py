"""Inference precision and backends: bf16 only on CPUs with native bf16, and the ONNX Runtime backend
giving the same chunks as eager torch (tiny models, synthetic frames)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.policy import RoboBERTPolicy
from robobert.policy import precision
from robobert.policy.backend import resolve_backend
from robobert.policy.configuration import FusionConfig, GroundingConfig, UnetConfig, VisionConfig
from robobert.policy.testing import micro_config

torch.set_num_threads(1)

AVX2 = frozenset({"fpu", "sse2", "avx", "avx2", "fma"})  # an AMD EPYC (Zen 3): no native bf16
SAPPHIRE = AVX2 | {"avx512f", "avx512_bf16", "amx_bf16", "amx_tile"}


def _images(cameras, b, to, sizes, seed=0):
    """Random uint8 frames ``{cam: (b, to, H, W, 3)}`` with ``sizes[cam] = (H, W)``."""
    gen = torch.Generator().manual_seed(seed)
    return {c: torch.randint(0, 256, (b, to, *sizes[c], 3), dtype=torch.uint8, generator=gen) for c in cameras}


def _stats(a):
    return {"min": -np.ones(a), "max": np.ones(a)}


def _bf16_config(bert, clip):
    cfg = micro_config(text_encoder_path=bert, vision="clip", vision_path=clip,
                       unet=UnetConfig(down_dims=(16, 32), kernel_size=3, n_groups=4, step_embed_dim=16,
                                       cpu_inference_bf16=True))
    return cfg.replace(vision=cfg.vision.replace(cpu_inference_bf16=True))


def test_native_bf16_is_read_from_the_cpu_flags():
    assert not precision.native_bf16(AVX2)
    assert precision.native_bf16(AVX2 | {"avx512_bf16"}) and precision.native_bf16(AVX2 | {"amx_bf16"})
    assert precision.native_bf16(frozenset({"fp", "asimd", "bf16"}))  # Arm FEAT_BF16
    line = precision.describe_cpu()
    assert "native bf16: " in line and "torch kernels" in line


def test_requested_bf16_falls_back_to_fp32_without_native_bf16(bert, clip, monkeypatch):
    monkeypatch.setattr(precision, "cpu_flags", lambda: AVX2)
    policy = RoboBERTPolicy(_bf16_config(bert, clip))
    policy.set_action_stats(_stats(7))
    assert precision.cpu_precision(True) == "fp32"
    assert "vision fp32" in policy.backend_description() and "UNet fp32" in policy.backend_description()
    images = _images(policy.config.cameras, 1, 2, {"rgb_static": (32, 32), "rgb_gripper": (32, 32)})
    with torch.enable_grad():
        ref = policy.encode_images(images)["rgb_static"].detach()  # with gradients: the fp32 modules
    with torch.no_grad():
        out = policy.encode_images(images)["rgb_static"]
        chunk = policy.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    assert torch.equal(out, ref)  # fp32 kernels, not bf16 copies
    assert policy.backend._vision_bf16 is None and policy.backend._head_bf16 is None

    monkeypatch.setattr(precision, "cpu_flags", lambda: SAPPHIRE)  # the same request on a CPU with AMX
    assert precision.cpu_precision(True) == "bf16" and "vision bf16" in policy.backend_description()
    with torch.no_grad():
        fast = policy.encode_images(images)["rgb_static"]
        chunk16 = policy.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    assert policy.backend._vision_bf16 is not None and policy.backend._head_bf16 is not None
    assert not torch.equal(fast, ref) and ((fast - ref).norm() / ref.norm()) < 0.03
    assert not torch.equal(chunk16, chunk) and (chunk16 - chunk).abs().max() < 0.05


def test_auto_backend_keeps_native_bf16_and_otherwise_takes_onnxruntime(bert, clip, monkeypatch):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    policy = RoboBERTPolicy(_bf16_config(bert, clip))
    monkeypatch.setattr(precision, "cpu_flags", lambda: SAPPHIRE)
    assert resolve_backend("auto", policy) == "torch"
    monkeypatch.setattr(precision, "cpu_flags", lambda: AVX2)
    assert resolve_backend("auto", policy) == "onnxruntime"
    assert policy.use_backend("auto") == "onnxruntime" and policy.backend.name == "onnxruntime"
    assert policy.use_backend("torch") == "torch" and "torch" in policy.backend_description()
    with pytest.raises(ValueError, match="unknown inference backend"):
        policy.use_backend("tensorrt")


# ---------------------------------------------------------------------------------- onnxruntime backend
FILM_KEYPOINTS = dict(vision=VisionConfig(backbone="conv", pretrained=False, image_size=None,
                                          camera_sizes={"rgb_static": 40}, conv_channels=(8, 16), conv_dim=16,
                                          language_film=True),
                      fusion=FusionConfig(d_model=32, layers=2, heads=2, ff_dim=64, dropout=0.1, keypoints=3),
                      grounding=GroundingConfig(objects=("red_block", "button"), condition="all", window=1),
                      proprio_dim=3)


AUTHORS_FUSION = FusionConfig(d_model=32, layers=2, heads=2, ff_dim=64, dropout=0.1, norm_first=False,
                              activation="relu", final_norm=False, project_memory=False, position="sinusoidal")


@pytest.mark.parametrize("variant", ["conv_film_keypoints_proprio", "clip_authors_fusion"])
def test_onnxruntime_backend_gives_the_eager_chunk(bert, clip, tmp_path, variant):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    if variant == "clip_authors_fusion":  # the paper preset's fusion block and ViT post-norm, on a tiny ViT
        cfg = micro_config(text_encoder_path=bert, vision="clip", vision_path=clip, fusion=AUTHORS_FUSION)
        cfg = cfg.replace(vision=cfg.vision.replace(post_layernorm=True))
        sizes = {"rgb_static": (32, 32), "rgb_gripper": (32, 32)}
    else:
        cfg = micro_config(text_encoder_path=bert, **FILM_KEYPOINTS)
        sizes = {"rgb_static": (48, 48), "rgb_gripper": (24, 24)}
    torch.manual_seed(0)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    if cfg.vision.language_film:  # FiLM maps start at zero; give them weights so the test sees them
        with torch.no_grad():
            for lin in policy.vision.film:
                lin.weight.normal_(0, 0.1)
    sources = []
    for b in (1, 3):  # one batch size exported, the other run through the dynamic batch axis
        images = _images(cfg.cameras, b, cfg.n_obs_steps, sizes, seed=b)
        prop = torch.randn(b, cfg.n_obs_steps, cfg.proprio_dim) if cfg.proprio_dim else None
        words = ["open the drawer", "push the red block to the left", "turn on the led"][:b]
        policy.use_backend("torch")
        ref = policy.predict_chunk(images, words, prop, torch.Generator().manual_seed(7))
        policy.use_backend("onnxruntime", onnx_dir=tmp_path / "onnx")
        out = policy.predict_chunk(images, words, prop, torch.Generator().manual_seed(7))
        assert out.shape == ref.shape == (b, cfg.horizon, 7)
        torch.testing.assert_close(out, ref, atol=1e-4, rtol=0)
        sources.append({g.source for g in policy.backend.graphs.values()})
    graphs = policy.backend.graphs
    assert {k.split("_")[0] for k in graphs} == {"vision", "fusion", "unet"}
    assert sources == [{"exported"}, {"exported"}]  # switching back kept the backend and its graphs
    assert sorted(p.stem for p in (tmp_path / "onnx").glob("*.onnx")) == sorted(graphs)

    # the rollout API through the backend of another policy with these weights: it reads the graphs
    # from the folder, and acts as eager torch does
    other = RoboBERTPolicy(cfg)
    other.load_state_dict(policy.state_dict())
    actions = {}
    for name, pol in (("torch", policy), ("onnxruntime", other)):
        pol.use_backend(name, onnx_dir=tmp_path / "onnx")
        session = pol.new_session(seed=3)
        rng = np.random.default_rng(0)
        actions[name] = np.stack([pol.act(
            {"images": {c: rng.integers(0, 256, (*sizes[c], 3), dtype=np.uint8) for c in cfg.cameras},
             "proprio": rng.normal(size=cfg.proprio_dim).astype(np.float32)}, "open the drawer", session)
            for _ in range(2 * cfg.n_action_steps)])
    assert other.backend.graphs and all(g.source == "loaded" for g in other.backend.graphs.values())
    np.testing.assert_allclose(actions["onnxruntime"], actions["torch"], atol=1e-4)


def test_onnxruntime_backend_follows_weight_changes_and_leaves_training_eager(bert, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    cfg = micro_config(text_encoder_path=bert)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    images = _images(cfg.cameras, 1, 2, {"rgb_static": (32, 32), "rgb_gripper": (32, 32)})
    policy.use_backend("onnxruntime", onnx_dir=tmp_path)
    first = policy.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    with torch.no_grad():  # an optimizer-like in-place update: the graphs must not go stale
        for p in policy.parameters():
            p.mul_(1.1)
    moved = policy.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    policy.use_backend("torch")
    eager = policy.predict_chunk(images, "open the drawer", generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(moved, eager, atol=1e-4, rtol=0)
    assert not torch.allclose(first, moved, atol=1e-3)

    policy.use_backend("onnxruntime", onnx_dir=tmp_path)
    policy.train()
    batch = {"images": images, "actions": torch.rand(1, cfg.horizon, 7), "instruction": ["open the drawer"]}
    loss, _ = policy.loss(batch)  # gradients: eager modules, whatever the backend
    loss.backward()
    assert policy.head.final[1].weight.grad is not None and policy.vision.out.weight.grad is not None


def test_export_onnx_writes_the_graphs_and_checks_them(bert, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from robobert.policy.onnx_backend import export_onnx

    cfg = micro_config(text_encoder_path=bert, image_size=None)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    with pytest.raises(ValueError, match="native resolution"):
        export_onnx(policy, tmp_path / "x")
    report = export_onnx(policy, tmp_path / "onnx", camera_sizes={"rgb_static": (40, 40), "rgb_gripper": (24, 24)})
    assert report["max_abs_diff"] < 1e-4 and policy.backend.name == "torch"
    assert {"vision_40x40", "vision_24x24", "unet_step"} <= set(report["graphs"])
    assert all((tmp_path / "onnx" / f"{k}.onnx").stat().st_size > 0 for k in report["graphs"])


def test_export_onnx_cli_and_eval_policy_use_the_checkpoint_graphs(bert, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    from robobert.cli import main
    from robobert.evaluate.policies import CheckpointPolicy

    cfg = micro_config(text_encoder_path=bert, image_size=None, vision=VisionConfig(
        backbone="conv", pretrained=False, image_size=None, camera_sizes={"rgb_static": 32}, conv_channels=(8, 16),
        conv_dim=16))
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats(_stats(7))
    ckpt = policy.save_pretrained(tmp_path / "ckpt")
    assert main(["export-onnx", str(tmp_path / "missing")]) == 2
    assert main(["export-onnx", str(ckpt)]) == 2  # the gripper camera has no configured size
    assert "native resolution" in capsys.readouterr().err
    assert main(["export-onnx", str(ckpt), "--camera-size", "wrist=20x20"]) == 2
    assert main(["export-onnx", str(ckpt), "--camera-size", "rgb_gripper=24x24"]) == 0
    out = capsys.readouterr().out
    assert "max |chunk difference|" in out and (ckpt / "onnx" / "vision_24x24.onnx").is_file()

    evaluated = CheckpointPolicy.from_pretrained(ckpt, backend="auto")
    assert evaluated.policy.backend.name == "onnxruntime"
    assert "inference backend: onnxruntime" in capsys.readouterr().err
    rng = np.random.default_rng(0)
    obs = {"rgb_obs": {"rgb_static": rng.integers(0, 256, (40, 40, 3), dtype=np.uint8),
                       "rgb_gripper": rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)}}
    action = evaluated.act(obs, "open the drawer")  # under torch.inference_mode, as evaluation runs it
    assert action.shape == (7,) and np.isfinite(action).all()
    assert evaluated.policy.backend.graphs and all(g.source == "loaded" for g in evaluated.policy.backend.graphs.values())
