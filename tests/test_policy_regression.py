"""Regression artifact: a seeded micro policy's loss and sampled chunk, stored in tests/data.

Catches silent numerical changes of any component (initialisation order, masking, FiLM, scheduler).
After an intended change, regenerate with ``python tests/test_policy_regression.py`` and say why in
the commit message.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

ARTIFACT = Path(__file__).parent / "data" / "policy_micro_regression.json"


def compute(tmp: Path) -> dict:
    from robobert.policy import RoboBERTPolicy
    from robobert.policy.testing import make_tiny_bert, micro_config

    torch.set_num_threads(1)
    bert = make_tiny_bert(tmp / "bert", seed=0)
    torch.manual_seed(0)
    policy = RoboBERTPolicy(micro_config(text_encoder_path=bert, proprio_dim=2))
    policy.set_action_stats({"min": -np.arange(1, 8, dtype=np.float32), "max": np.arange(1, 8, dtype=np.float32)})
    g = torch.Generator().manual_seed(0)
    images = {"rgb_static": torch.randint(0, 256, (2, 2, 32, 32, 3), dtype=torch.uint8, generator=g),
              "rgb_gripper": torch.randint(0, 256, (2, 2, 24, 24, 3), dtype=torch.uint8, generator=g)}
    proprio = torch.randn(2, 2, 2, generator=g)
    actions = torch.rand(2, 8, 7, generator=g) * 2 - 1
    torch.manual_seed(1)
    loss, _ = policy.loss({"images": images, "proprio": proprio, "actions": actions,
                           "instruction": ["open the drawer", "push the red block to the left"]})
    chunk = policy.predict_chunk(images, ["open the drawer", "turn on the led"], proprio=proprio,
                                 generator=torch.Generator().manual_seed(2))
    return {"loss": loss.item(), "chunk": chunk[:, :3].flatten().tolist()}


def test_micro_policy_matches_the_stored_artifact(tmp_path):
    expected = json.loads(ARTIFACT.read_text())
    got = compute(tmp_path)
    np.testing.assert_allclose(got["loss"], expected["loss"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got["chunk"], expected["chunk"], rtol=1e-3, atol=1e-4)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
        ARTIFACT.write_text(json.dumps(compute(Path(d)), indent=1) + "\n")
    print(f"wrote {ARTIFACT}", file=sys.stderr)
