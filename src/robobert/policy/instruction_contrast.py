"""Instruction contrast: an objective that keeps the instructions of different tasks apart (not in the paper).

The paper's BERT is fine-tuned in stage 2; the CPU presets keep a small pretrained BERT frozen, and its
features of two instructions that differ in one word ("push the pink block to the left" / "... to the
right") are nearly the same vector (cosine 0.985 for all-MiniLM-L6-v2's mean features). The action loss
alone then teaches the language connector the words that the images cannot stand in for slowly: where
the scene decides the task (the LED is on, so the instruction must be "turn it off") it need not listen,
and a direction word that only the instruction carries stays unheard at the quickstart's budget. This
objective trains the connector on the stage's sentence pool with task identities: a supervised
contrastive loss (Khosla et al., 2020) over the flattened connector output, in which the phrasings of one
task attract and those of other tasks repel.

For ``z`` the L2-normalised rows, ``s_ij = z_i . z_j / tau`` and ``P(i)`` the rows of row i's task
(i itself included, so that a task with one sentence, stage 1's standard language, only repels):

    loss = mean_i [ -log( sum_{j in P(i)} exp(s_ij) / sum_j exp(s_ij) ) ]
"""

from __future__ import annotations

import torch


def supervised_contrast(z: torch.Tensor, labels: torch.Tensor, temperature: float) -> torch.Tensor:
    """``z (N, D)`` float, ``labels (N,)`` int64 task ids -> scalar loss (0 when every row is one task).

    Raises ValueError for fewer than two rows, mismatched lengths or a non-positive temperature."""
    if z.ndim != 2 or labels.shape != (z.shape[0],):
        raise ValueError(f"instruction contrast needs z (N, D) and labels (N,), got {tuple(z.shape)} and "
                         f"{tuple(labels.shape)}")
    if z.shape[0] < 2:
        raise ValueError(f"instruction contrast needs at least two sentences, got {z.shape[0]}")
    if not temperature > 0:
        raise ValueError(f"instruction contrast temperature must be positive, got {temperature}")
    z = torch.nn.functional.normalize(z.float(), dim=1)
    logits = z @ z.T / temperature
    same = labels[:, None] == labels[None, :]
    positive = torch.logsumexp(logits.masked_fill(~same, float("-inf")), dim=1)
    return (torch.logsumexp(logits, dim=1) - positive).mean()
