"""The object-grounding readout (not in the paper): targets, the loss, and that it learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from robobert.config import ConfigError
from robobert.policy import RoboBERTPolicy
from robobert.policy.configuration import GroundingConfig, VisionConfig, make_preset
from robobert.policy.grounding import GroundingHead, peak_soft_argmax, soft_targets
from robobert.policy.keypoints import cell_centres
from robobert.policy.testing import make_tiny_bert, micro_config

torch.set_num_threads(1)
OBJS = ("red", "blue")


@pytest.fixture(scope="module")
def bert(tmp_path_factory):
    return make_tiny_bert(tmp_path_factory.mktemp("bert"))


def _policy(bert, objects=OBJS, seed=0):
    torch.manual_seed(seed)
    vision = VisionConfig(backbone="conv", pretrained=False, image_size=None, conv_channels=(16, 32), conv_dim=32,
                          language_film=True)
    cfg = micro_config(cameras=("rgb_static",), text_encoder_path=bert, vision=vision,
                       grounding=GroundingConfig(objects=objects))
    p = RoboBERTPolicy(cfg)
    p.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    return p


def _batch(b=8, size=32, seed=0):
    """Images with a red and a blue square at random places; labels at their centres."""
    rng = np.random.default_rng(seed)
    img = np.full((b, 2, size, size, 3), 90, np.uint8)
    labels = np.zeros((b, 2, 2, 3), np.float32)
    tasks = []
    for i in range(b):
        for k, colour in enumerate(((230, 20, 20), (20, 40, 230))):
            y, x = rng.integers(2, size - 6, 2)
            img[i, :, y:y + 4, x:x + 4] = colour
            labels[i, :, k] = (x + 2, y + 2, 1.0)
        tasks.append(int(rng.integers(2)))
    return {"images": {"rgb_static": torch.from_numpy(img)},
            "actions": torch.from_numpy(rng.uniform(-1, 1, (b, 8, 7)).astype(np.float32)),
            "instruction": ["push the red block" if t == 0 else "push the blue block" for t in tasks],
            "object_labels": {"rgb_static": torch.from_numpy(labels)},
            "target_object": torch.tensor(tasks)}


def test_soft_targets_are_centred_on_the_label():
    side = 6
    xy = torch.tensor([[0.31, 0.77], [0.5, 0.5], [0.12, 0.9]])
    t = soft_targets(xy, side)
    assert torch.allclose(t.sum(-1), torch.ones(3))
    centres = (torch.arange(side) + 0.5) / side
    ys, xs = torch.meshgrid(centres, centres, indexing="ij")
    mean = torch.stack([(t * xs.reshape(-1)).sum(-1), (t * ys.reshape(-1)).sum(-1)], -1)
    assert torch.allclose(mean, xy, atol=1e-6)  # inside the outer cell centres the mean is exact


def test_the_loss_skips_unseen_labels_and_is_linear_under_mixup():
    torch.manual_seed(0)
    head = GroundingHead(4, ("cam",), 2)
    tokens = {"cam": torch.randn(3, 1, 16, 4)}
    lab = torch.tensor([[[10.0, 10.0, 1.0], [5.0, 20.0, 1.0]]]).repeat(3, 1, 1)[:, None]
    lab[1, :, 1, 2] = 0.0  # out of view
    lab[2, :, :, 2] = -1.0  # unknown
    sizes = {"cam": (32, 32)}
    base = head.loss(tokens, {"cam": lab}, sizes)
    moved = lab.clone()
    moved[1, :, 1, :2] = 0.0
    moved[2, :, :, :2] = 3.0
    assert torch.allclose(head.loss(tokens, {"cam": moved}, sizes), base)  # labels not in view never count
    shifted = head.loss(tokens, {"cam": lab}, sizes, shifts={"cam": torch.tensor([[0, 6], [0, 6], [0, 6]])})
    lab_dx = lab.clone()
    lab_dx[..., 0] += 6
    assert torch.allclose(shifted, head.loss(tokens, {"cam": lab_dx}, sizes))
    only_first = lab.clone()
    only_first[1:, :, :, 2] = -1.0
    warped = {"cam": torch.tensor([[False], [True], [True]])}
    assert torch.allclose(head.loss(tokens, {"cam": lab}, sizes, warped=warped),
                          head.loss(tokens, {"cam": only_first}, sizes))  # a warped frame's labels are left out
    perm = torch.tensor([1, 2, 0])
    mixed = head.loss(tokens, {"cam": lab}, sizes, mixup_lambda=1.0, mixup_perm=perm)
    assert torch.allclose(mixed, base)


def test_grounding_loss_falls_on_a_memorised_batch(bert):
    policy = _policy(bert)
    batch = _batch()
    opt = torch.optim.Adam(policy.trainable_parameters(), lr=3e-3)
    first = None
    for _ in range(80):
        loss, logs = policy.loss(batch, grounding_weight=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = logs["grounding"] if first is None else first
    assert set(logs) == {"loss", "action", "grounding"}
    assert logs["grounding"] < 0.3 * first, (first, logs)
    where = policy.locate_objects(batch["images"], batch["instruction"])["rgb_static"]  # (B, To, K + 1, 2)
    want = batch["object_labels"]["rgb_static"][..., :2] / 32
    err = (where[:, :, :2] - want).abs().mul(32)
    assert err.median() < 3.0  # pixels, on a 32-pixel image with 8 x 8 cells of 4 pixels
    named = want.gather(2, batch["target_object"][:, None, None, None].expand(-1, 2, 1, 2))
    assert (where[:, :, 2:] - named).abs().mul(32).median() < 4.0  # the instruction's own object


def test_a_batch_without_labels_or_a_zero_weight_is_the_plain_action_loss(bert):
    policy = _policy(bert)
    batch = _batch()
    torch.manual_seed(1)
    plain, _ = policy.loss({k: v for k, v in batch.items() if k not in ("object_labels", "target_object")},
                           grounding_weight=1.0)
    torch.manual_seed(1)
    zero, logs = policy.loss(batch, grounding_weight=0.0)
    assert torch.allclose(plain, zero) and "grounding" not in logs
    only, logs = policy.loss(batch, grounding_weight=2.0, action_loss=False)
    assert "action" not in logs and only.item() == pytest.approx(2.0 * logs["grounding"], rel=1e-5)


@pytest.mark.parametrize("which", ["target", "target+gripper", "all"])
def test_the_readout_positions_condition_the_action_head_and_take_no_action_gradient(bert, which):
    plain = _policy(bert, objects=(*OBJS, "gripper"))
    cfg = plain.config.replace(grounding=plain.config.grounding.replace(condition=which))
    per_cam = {"target": 1, "target+gripper": 2, "all": len(OBJS) + 2}[which]
    assert cfg.cond_dim == plain.config.cond_dim + cfg.n_obs_steps * len(cfg.cameras) * per_cam * 2
    torch.manual_seed(0)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    batch = _batch()
    emb, mask = policy.encode_instructions(batch["instruction"])
    queries, qmask = policy.connector(emb, mask)
    tokens = policy.encode_images(batch["images"], policy.vision_film(queries, qmask))
    cond = policy.fuse(tokens, queries, qmask).reshape(len(batch["instruction"]), cfg.n_obs_steps, -1)
    located = policy.grounding.locate(tokens)["rgb_static"]  # (B, To, K + 1, 2) in [0, 1]
    want = {"target": located[:, :, -1:], "target+gripper": located[:, :, [-1, len(OBJS)]], "all": located}[which]
    torch.testing.assert_close(cond[..., -per_cam * 2:], want.flatten(2) * 2 - 1)

    # the action head follows the readout: a readout peaked elsewhere changes the condition
    with torch.no_grad():
        policy.grounding.scores["rgb_static"].bias[-1] += 50.0
        policy.grounding.scores["rgb_static"].weight[-1].zero_()
        moved = policy.fuse(tokens, queries, qmask).reshape_as(cond)
    last = slice(-per_cam * 2, -per_cam * 2 + 2) if which == "target+gripper" else slice(-2, None)
    assert not torch.allclose(moved[..., last], cond[..., last])  # the instruction's object's position moved
    # ... and the action loss leaves the readout to the labels
    policy.zero_grad()
    loss, _ = policy.loss(batch, grounding_weight=0.0)
    loss.backward()
    assert all(p.grad is None or not p.grad.any() for p in policy.grounding.parameters())
    assert any(p.grad is not None and p.grad.any() for p in policy.head.parameters())


def test_condition_dropout_drops_the_fused_features_and_keeps_the_readout_positions(bert):
    plain = _policy(bert)
    torch.manual_seed(0)
    policy = RoboBERTPolicy(plain.config.replace(grounding=plain.config.grounding.replace(condition="target")))
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    batch = _batch()
    emb, mask = policy.encode_instructions(batch["instruction"])
    queries, qmask = policy.connector(emb, mask)
    tokens = policy.encode_images(batch["images"], policy.vision_film(queries, qmask))
    b, to = len(batch["instruction"]), policy.config.n_obs_steps
    with torch.no_grad():
        full = policy.fuse_eager(tokens, queries, qmask).reshape(b, to, -1)
        torch.manual_seed(3)
        dropped = policy.fuse_eager(tokens, queries, qmask, feature_dropout=0.5).reshape(b, to, -1)
    torch.testing.assert_close(dropped[..., -2:], full[..., -2:])  # the readout's position stays
    feats, kept = full[..., :-2], dropped[..., :-2]
    zeroed = (kept == 0) & (feats != 0)
    assert 0.35 < zeroed.float().mean().item() < 0.65
    torch.testing.assert_close(kept[~zeroed], 2.0 * feats[~zeroed])  # inverted dropout: the rest scaled by 1/(1-p)
    # the loss uses it: the same seed and batch give another action loss with it than without
    torch.manual_seed(1)
    off, _ = policy.loss(batch)
    torch.manual_seed(1)
    on, _ = policy.loss(batch, condition_dropout=0.5)
    assert not torch.allclose(off, on)


def _two_peaks(side=6):
    """One map over a ``side x side`` grid: its peak at cell (row 1, col 2) with 0.66 around it, and 0.34 at
    the far corner."""
    p = torch.zeros(side, side)
    p[1, 2] = 0.36
    p[0, 2] = p[1, 1] = p[2, 3] = 0.1
    p[side - 1, side - 1] = 0.34  # a distractor outside any small window around the peak
    return p.flatten()[:, None]  # (N, 1): one map


def test_the_windowed_readout_is_the_expectation_around_the_peak():
    side = 6
    probs = _two_peaks(side)
    grid = cell_centres(side, low=0.0)  # normalised positions in [0, 1]
    full = peak_soft_argmax(probs, side, 0)[0]
    torch.testing.assert_close(full, (probs * grid).sum(0))
    near = torch.zeros(side, side)  # the 3 x 3 cells around the peak at (1, 2): rows 0-2, columns 1-3
    near[0:3, 1:4] = 1
    kept = probs[:, 0] * near.flatten()
    expected = (kept[:, None] * grid).sum(0) / kept.sum()
    windowed = peak_soft_argmax(probs, side, 1)[0]
    torch.testing.assert_close(windowed, expected)
    assert (windowed - expected).abs().max() < 1e-6 and (full - windowed).norm() > 0.1  # the distractor pulls
    # the window centres on the map's peak; a grid-wide window is the whole grid
    torch.testing.assert_close(peak_soft_argmax(probs, side, side - 1), peak_soft_argmax(probs, side, 0))
    with pytest.raises(ValueError, match=">= 0"):
        peak_soft_argmax(probs, side, -1)


def test_the_head_and_its_condition_read_within_the_window():
    torch.manual_seed(0)
    tokens = {"rgb_static": torch.randn(2, 2, 36, 8)}
    whole, windowed = GroundingHead(8, ("rgb_static",), 2), GroundingHead(8, ("rgb_static",), 2, window=1)
    windowed.load_state_dict(whole.state_dict())
    probs = whole(tokens)["rgb_static"].softmax(dim=2)
    torch.testing.assert_close(windowed.locate(tokens)["rgb_static"], peak_soft_argmax(probs, 6, 1))
    torch.testing.assert_close(whole.locate(tokens)["rgb_static"], peak_soft_argmax(probs, 6, 0))
    assert not torch.allclose(whole.locate(tokens)["rgb_static"], windowed.locate(tokens)["rgb_static"])
    cond = windowed.condition(tokens, "all")
    torch.testing.assert_close(cond, (peak_soft_argmax(probs, 6, 1) * 2 - 1).flatten(2))
    with pytest.raises(ValueError, match=">= 0"):
        GroundingHead(8, ("rgb_static",), 2, window=-1)


def test_a_trained_policys_readout_window_can_be_changed_and_is_saved(bert, tmp_path):
    policy = _policy(bert).eval()
    batch = _batch(b=2)
    before = policy.locate_objects(batch["images"], batch["instruction"])["rgb_static"]
    policy.set_readout_window(1)
    after = policy.locate_objects(batch["images"], batch["instruction"])["rgb_static"]
    assert policy.config.grounding.window == 1 and not torch.allclose(before, after)
    policy.save_pretrained(tmp_path / "p")
    loaded = RoboBERTPolicy.from_pretrained(tmp_path / "p").eval()
    assert loaded.config.grounding.window == 1 and loaded.grounding.window == 1
    torch.testing.assert_close(loaded.locate_objects(batch["images"], batch["instruction"])["rgb_static"], after)
    with pytest.raises(ConfigError, match="window"):
        policy.set_readout_window(-2)


def test_a_readout_condition_needs_a_readout():
    with pytest.raises(ConfigError, match="needs a grounding readout"):
        GroundingConfig(condition="target")
    with pytest.raises(ConfigError, match="none, target, target\\+gripper, all"):
        GroundingConfig(objects=("a",), condition="near")
    with pytest.raises(ConfigError, match="needs 'gripper' among grounding.objects"):
        GroundingConfig(objects=("a",), condition="target+gripper")
    assert GroundingConfig(objects=("a", "gripper"), condition="target+gripper").positions_per_camera() == 2
    with pytest.raises(ValueError, match="gripper"):
        GroundingHead(8, ("rgb_static",), 2).condition({"rgb_static": torch.zeros(1, 1, 4, 8)}, "target+gripper")
    with pytest.raises(ConfigError, match="needs a grounding readout"):
        GroundingConfig(target="named")
    with pytest.raises(ConfigError, match="map or named"):
        GroundingConfig(objects=("a",), target="chosen")
    with pytest.raises(ConfigError, match="window"):
        GroundingConfig(objects=("a",), window=-1)


def test_a_named_target_is_the_chosen_objects_position_and_its_choice_is_trained():
    torch.manual_seed(0)
    head = GroundingHead(4, ("cam",), 3, query_dim=5)
    tokens = {"cam": torch.randn(2, 1, 16, 4)}
    language = (torch.randn(2, 3, 5), torch.tensor([[True, True, False], [True, True, True]]))
    with pytest.raises(ValueError, match="needs the instruction"):
        head.locate(tokens)
    with torch.no_grad():  # the chooser reads object 2 in the first sentence, object 0 in the second
        head.chooser.weight.zero_()
        head.chooser.bias.copy_(torch.tensor([0.0, 0.0, 0.0]))
    where = head.locate(tokens, language)["cam"]  # (B, To, K + 1, 2)
    torch.testing.assert_close(where[:, :, -1], where[:, :, :3].mean(dim=2))  # an even choice: the mean place
    with torch.no_grad():
        head.chooser.bias.copy_(torch.tensor([0.0, 0.0, 60.0]))
    where = head.locate(tokens, language)["cam"]
    torch.testing.assert_close(where[:, :, -1], where[:, :, 2])
    # the choice's cross-entropy joins the maps' loss for samples that name an object, mixed under mixup
    lab = torch.tensor([[[10.0, 10.0, 1.0], [5.0, 20.0, 1.0], [20.0, 3.0, 1.0]]]).repeat(2, 1, 1)[:, None]
    sizes = {"cam": (32, 32)}
    plain = GroundingHead(4, ("cam",), 3)
    plain.scores.load_state_dict(head.scores.state_dict())
    t = torch.tensor([2, 0])
    scores = head.choose(language)
    ce = torch.nn.functional.cross_entropy(scores, t)
    maps = plain.loss(tokens, {"cam": lab}, sizes, t)
    torch.testing.assert_close(head.loss(tokens, {"cam": lab}, sizes, t, language=language), maps + ce)
    torch.testing.assert_close(head.choice_loss(scores, torch.tensor([2, -1])),
                               torch.nn.functional.cross_entropy(scores[:1], t[:1]))
    perm = torch.tensor([1, 0])
    half = head.choice_loss(scores, t, 0.5, perm)
    torch.testing.assert_close(half, 0.5 * ce + 0.5 * torch.nn.functional.cross_entropy(scores, t[perm]))


def test_a_policy_with_a_named_target_learns_which_object_the_instruction_names(bert, tmp_path):
    plain = _policy(bert)
    cfg = plain.config.replace(grounding=plain.config.grounding.replace(condition="target", target="named"))
    torch.manual_seed(0)
    policy = RoboBERTPolicy(cfg)
    policy.set_action_stats({"min": -np.ones(7), "max": np.ones(7)})
    batch = _batch()
    opt = torch.optim.Adam(policy.trainable_parameters(), lr=3e-3)
    for _ in range(80):
        loss, _ = policy.loss(batch, grounding_weight=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    where = policy.locate_objects(batch["images"], batch["instruction"])["rgb_static"]
    want = batch["object_labels"]["rgb_static"][..., :2] / 32
    named = want.gather(2, batch["target_object"][:, None, None, None].expand(-1, 2, 1, 2))
    assert (where[:, :, 2:] - named).abs().mul(32).median() < 4.0  # as the per-object readout (8 x 8 cells)
    queries, qmask = policy.connector(*policy.encode_instructions(batch["instruction"]))
    assert torch.equal(policy.grounding.choose((queries, qmask)).argmax(-1), batch["target_object"])
    policy.save_pretrained(tmp_path / "p")
    again = RoboBERTPolicy.from_pretrained(tmp_path / "p")
    assert again.config.grounding.target == "named"
    torch.testing.assert_close(again.locate_objects(batch["images"], batch["instruction"])["rgb_static"], where)


def test_presets():
    assert make_preset("paper").grounding.objects == ()
    assert "button" in make_preset("tiny").grounding.objects
    assert make_preset("tiny").grounding.window == 1 and GroundingConfig().window == 0  # saved policies keep 0
    with pytest.raises(ConfigError, match="conv backbone"):
        make_preset("paper", grounding=GroundingConfig(objects=("button",)))
