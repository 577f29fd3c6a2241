"""Language-conditioned vision (``vision.language_film``): the conv encoder's blocks FiLM-modulated by
the instruction. Not in the paper; an option of the CPU presets, tested like the rest of the policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import VisionConfig
from robobert.policy.testing import micro_config
from robobert.train.config import STAGE_FREEZING

torch.set_num_threads(1)

SENTENCES = ("lift the red block", "push the blue block left")


def _vision(film: bool) -> VisionConfig:
    return VisionConfig(backbone="conv", pretrained=False, image_size=32, conv_channels=(8, 16), conv_dim=16,
                        language_film=film)


def _policy(bert, film: bool, seed: int = 0) -> RoboBERTPolicy:
    torch.manual_seed(seed)
    p = RoboBERTPolicy(micro_config(text_encoder_path=bert, vision=_vision(film), gripper_index=None))
    p.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    return p


def _randomise_film(policy: RoboBERTPolicy) -> None:
    with torch.no_grad():
        for lin in policy.vision.film:
            lin.weight.normal_(0.0, 0.5)


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [{"images": {"rgb_static": rng.integers(0, 256, (40, 40, 3), dtype=np.uint8),
                        "rgb_gripper": rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)}} for _ in range(n)]


def _window(frames):
    return {c: np.stack([f["images"][c] for f in frames])[None] for c in frames[0]["images"]}


def test_untrained_film_is_the_identity(bert):
    plain, film = _policy(bert, False), _policy(bert, True)
    missing, unexpected = film.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith("vision.film.") for k in missing)
    images = _window(_frames(2))
    a = plain.predict_chunk(images, SENTENCES[0], generator=torch.Generator().manual_seed(1))
    b = film.predict_chunk(images, SENTENCES[0], generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b)


def test_tokens_depend_on_the_instruction_only_with_film(bert):
    images = {c: torch.as_tensor(v) for c, v in _window(_frames(2, seed=4)).items()}
    film = _policy(bert, True)
    _randomise_film(film)
    with torch.no_grad():
        emb, mask = film.encode_instructions(list(SENTENCES))
        queries, qmask = film.connector(emb, mask)
        vec = film.film_vector(queries, qmask)
        assert vec.shape == (2, film.config.fusion.d_model)
        both = {c: x.expand(2, *x.shape[1:]) for c, x in images.items()}
        tokens = film.encode_images(both, vec)
    for cam in film.config.cameras:
        assert not torch.allclose(tokens[cam][0], tokens[cam][1])
    with pytest.raises(ValueError, match="film"):
        film.encode_images(images)
    plain = _policy(bert, False)
    with pytest.raises(ValueError, match="not language-conditioned"):
        plain.encode_images(images, vec[:1])


def test_film_vector_ignores_padded_queries():
    q = torch.tensor([[[1.0, 2.0], [3.0, 4.0], [100.0, 100.0]]])
    mask = torch.tensor([[True, True, False]])
    torch.testing.assert_close(RoboBERTPolicy.film_vector(q, mask), torch.tensor([[2.0, 3.0]]))


def test_act_matches_predict_chunk_and_reencodes_frames_for_a_new_instruction(bert):
    policy = _policy(bert, True)
    _randomise_film(policy)
    cfg = policy.config
    to, ta = cfg.n_obs_steps, cfg.n_action_steps
    frames = _frames(ta + 1, seed=5)
    session = policy.new_session(seed=3)
    executed = [policy.act(f, SENTENCES[0], session) for f in frames[:ta]]
    gen = torch.Generator().manual_seed(3)
    first = policy.predict_chunk(_window([frames[0]] * to), SENTENCES[0], generator=gen)
    np.testing.assert_allclose(np.stack(executed), first[0, to - 1: to - 1 + ta].numpy(), rtol=1e-5, atol=1e-5)
    encoded = session.encoded_frames
    switched = policy.act(frames[ta], SENTENCES[1], session)  # new instruction: the whole window re-encoded
    assert session.plans == 2 and session.encoded_frames == encoded + to
    second = policy.predict_chunk(_window(frames[ta + 1 - to: ta + 1]), SENTENCES[1], generator=gen)
    np.testing.assert_allclose(switched, second[0, to - 1].numpy(), rtol=1e-5, atol=1e-5)


def test_film_layers_train_and_checkpoints_round_trip(bert, tmp_path):
    policy = _policy(bert, True)
    policy.freeze(STAGE_FREEZING["stage1"])
    batch = {"images": {c: torch.as_tensor(v).expand(3, -1, -1, -1, -1)
                        for c, v in _window(_frames(2, seed=6)).items()},
             "actions": torch.rand(3, policy.config.horizon, 7) * 2 - 1, "instruction": [*SENTENCES, "open the drawer"]}
    before = [lin.weight.detach().clone() for lin in policy.vision.film]
    opt = torch.optim.Adam(policy.trainable_parameters(), lr=1e-2)
    for _ in range(2):
        loss, _ = policy.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert all(not torch.equal(b, lin.weight) for b, lin in zip(before, policy.vision.film))
    loaded = RoboBERTPolicy.from_pretrained(policy.save_pretrained(tmp_path / "ckpt"))
    assert loaded.config.vision.language_film and loaded.language_conditioned_vision
    images = _window(_frames(2, seed=7))
    a = policy.predict_chunk(images, SENTENCES[1], generator=torch.Generator().manual_seed(0))
    b = loaded.predict_chunk(images, SENTENCES[1], generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a, b)


def test_film_needs_the_conv_backbone():
    with pytest.raises(ConfigError, match="language_film"):
        VisionConfig(backbone="clip", language_film=True)
