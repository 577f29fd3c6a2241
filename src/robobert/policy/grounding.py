"""Grounding: a readout that says where each named object is, from the vision encoder's token grid.

Not part of the paper (``PolicyConfig.grounding.objects``, empty = off; on in ``tiny``). A from-scratch CNN
trained on actions alone picks fixtures by where they stood in the training scenes; this readout, trained
against the simulator's object labels (:mod:`robobert.data.labels`), teaches the encoder *what* the objects
look like. Per camera a linear map scores every grid cell for the K named objects and for one more map,
the object the instruction names (``target_object``; with a FiLM-conditioned encoder the tokens depend on
the instruction, so this map can follow it). A softmax over the cells gives a distribution per map; the
loss is its cross-entropy against the label's bilinear split over the four nearest cell centres (whose
mean is the label itself, so the soft-argmax of a perfect readout is exact, below the cell size). Labels
that are unknown or out of view are left out. With robotic mixup the images are blends, and so are the
targets: ``lam`` of the sample's own labels and ``1 - lam`` of its partner's (the loss is linear in the
target). A translation augmentation's shift (``translate_shift``) moves the labels with the pixels; frames a
resized crop or rotation warped (``warped``) are left out.

Coordinates: grid cells are row-major (as the tokens); positions are normalised to ``[0, 1]`` of the image
width / height (``x / W``, ``y / H`` of the continuous pixel coordinates), independent of resizing.

Reading a position (``GroundingConfig.window``): the soft-argmax over the whole grid is pulled towards the
image's middle by whatever mass a map leaves away from its peak; with ``window = r`` the expectation is taken
over the ``(2r + 1)^2`` cells around each map's peak only (:func:`peak_soft_argmax`). The loss is the same
either way; only :meth:`GroundingHead.locate` (and so the action head's condition) reads the window.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from robobert.policy.keypoints import cell_centres, grid_side


def tent_weights(u: torch.Tensor, side: int) -> torch.Tensor:
    """Bilinear weights of positions ``u`` ``(...)`` in ``[0, 1]`` over the ``side`` cell centres
    ``(i + 0.5) / side`` -> ``(..., side)`` summing to one (positions beyond the outer centres go to them)."""
    pos = (u * side - 0.5).clamp(0.0, side - 1.0)
    centres = torch.arange(side, device=u.device, dtype=u.dtype)
    return (1.0 - (pos[..., None] - centres).abs()).clamp_min(0.0)


def soft_targets(xy: torch.Tensor, side: int) -> torch.Tensor:
    """Normalised positions ``(..., 2)`` (x, y in [0, 1]) -> target distributions ``(..., side * side)``
    over a row-major grid."""
    wx, wy = tent_weights(xy[..., 0], side), tent_weights(xy[..., 1], side)
    return (wy[..., :, None] * wx[..., None, :]).flatten(-2)


def peak_soft_argmax(probs: torch.Tensor, side: int, window: int = 0) -> torch.Tensor:
    """Positions of distributions over a row-major grid: ``probs (..., side * side, M)`` (each of the M maps
    sums to one over the cells) -> ``(..., M, 2)`` normalised (x, y).

    ``window = 0``: the expectation over the whole grid. ``window = r > 0``: the expectation over the cells
    within ``r`` rows and columns of each map's most probable cell, its mass renormalised there (cut at the
    grid's edge; a window of ``side - 1`` or more is the whole grid)."""
    if window < 0:
        raise ValueError(f"the readout's window must be >= 0, got {window}")
    grid = cell_centres(side, probs.device, low=0.0).to(probs.dtype)
    if window == 0 or window >= side - 1:
        return torch.einsum("...nm,nc->...mc", probs, grid)
    peak = probs.argmax(dim=-2, keepdim=True)  # (..., 1, M)
    cells = torch.arange(side * side, device=probs.device)[:, None]  # (N, 1)
    near = ((cells // side - peak // side).abs() <= window) & ((cells % side - peak % side).abs() <= window)
    kept = probs * near.to(probs.dtype)
    kept = kept / kept.sum(dim=-2, keepdim=True).clamp_min(1e-12)
    return torch.einsum("...nm,nc->...mc", kept, grid)


Language = tuple[torch.Tensor, torch.Tensor]  # the connector's (queries (B, Lq, d), query_mask (B, Lq) bool)


class GroundingHead(nn.Module):
    """``tokens {cam: (B, To, N_cam, D_vis)}`` -> score maps ``{cam: (B, To, N_cam, K + 1)}``: one per named
    object and, last, the instruction's object.

    With ``query_dim`` (``GroundingConfig.target = "named"``) the instruction's object is located from the
    named objects' positions instead: a linear classifier of the connector's mean query scores the K objects
    (:meth:`choose`), and the last position is the named positions weighted by its softmax (the last score
    map is then unused). Every method that returns that position takes ``language`` (queries, mask).
    ``gripper``: the index of the gripper among the K objects, where one of them is (``"target+gripper"``)."""

    def __init__(self, vision_dim: int, cameras: tuple[str, ...], n_objects: int, query_dim: int | None = None,
                 window: int = 0, gripper: int | None = None):
        super().__init__()
        if n_objects < 1:
            raise ValueError(f"GroundingHead needs at least one object, got {n_objects}")
        if window < 0:
            raise ValueError(f"the readout's window must be >= 0, got {window}")
        if gripper is not None and not 0 <= gripper < n_objects:
            raise ValueError(f"the gripper's index {gripper} is not one of the {n_objects} objects")
        self.gripper = gripper
        self.window = int(window)
        self.cameras = tuple(cameras)
        self.n_objects = n_objects
        self.scores = nn.ModuleDict({cam: nn.Linear(vision_dim, n_objects + 1) for cam in self.cameras})
        self.chooser = nn.Linear(query_dim, n_objects) if query_dim else None

    def forward(self, tokens: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {cam: self.scores[cam](tokens[cam]).float() for cam in self.cameras if cam in tokens}

    def choose(self, language: Language) -> torch.Tensor:
        """Scores ``(B, K)`` of which named object the instruction is about (``target = "named"`` only)."""
        if self.chooser is None:
            raise ValueError("this grounding head locates the instruction's object by its own map (target='map')")
        queries, mask = language
        m = mask.to(queries.dtype)[..., None]
        pooled = (queries * m).sum(dim=1) / m.sum(dim=1).clamp_min(1.0)
        return self.chooser(pooled).float()

    def locate(self, tokens: Mapping[str, torch.Tensor], language: Language | None = None) -> dict[str, torch.Tensor]:
        """Soft-argmax positions ``{cam: (B, To, K + 1, 2)}``, normalised (x, y) in [0, 1] of the image, each
        read within ``window`` cells of its map's peak (:func:`peak_soft_argmax`); the last row is the
        instruction's object (``language`` needed when it is chosen among the named ones)."""
        if self.chooser is not None and language is None:
            raise ValueError("a grounding head with target='named' needs the instruction (language) to locate")
        choice = self.choose(language).softmax(dim=-1) if self.chooser is not None else None
        out = {}
        for cam, logits in self(tokens).items():
            xy = peak_soft_argmax(logits.softmax(dim=2), grid_side(logits.shape[2], cam), self.window)
            if choice is not None:
                named = xy[:, :, :-1]
                target = torch.einsum("btkc,bk->btc", named, choice.to(xy.dtype))
                xy = torch.cat([named, target[:, :, None]], dim=2)
            out[cam] = xy
        return out

    def condition(self, tokens: Mapping[str, torch.Tensor], which: str, language: Language | None = None
                  ) -> torch.Tensor:
        """What the action head is given of the readout (``GroundingConfig.condition``): ``(B, To, n_cam * P * 2)``,
        camera by camera P positions as (x, y) in ``[-1, 1]`` (the keypoints' convention): ``"target"`` the
        instruction's object (P = 1), ``"target+gripper"`` it, then the gripper (P = 2), ``"all"`` the K named
        objects, then it (P = K + 1).

        Detached: the action loss does not move the readout, which stays what the labels taught it, so the
        head learns to follow the place the encoder found rather than to reshape it."""
        if which not in ("target", "target+gripper", "all"):
            raise ValueError(f"grounding condition must be 'target', 'target+gripper' or 'all', got {which!r}")
        if which == "target+gripper" and self.gripper is None:
            raise ValueError("grounding condition 'target+gripper' needs a readout of the gripper (gripper=index)")
        rows = {"target": [-1], "target+gripper": [-1, self.gripper]}.get(which)
        located = self.locate(tokens, language)
        parts = [(located[cam] if rows is None else located[cam][:, :, rows]).detach() * 2.0 - 1.0
                 for cam in self.cameras]
        return torch.cat([p.flatten(2) for p in parts], dim=-1)

    def loss(self, tokens: Mapping[str, torch.Tensor], labels: Mapping[str, torch.Tensor],
             image_sizes: Mapping[str, tuple[int, int]], target_object: torch.Tensor | None = None,
             mixup_lambda: torch.Tensor | float | None = None, mixup_perm: torch.Tensor | None = None,
             shifts: Mapping[str, torch.Tensor] | None = None,
             warped: Mapping[str, torch.Tensor] | None = None, language: Language | None = None) -> torch.Tensor:
        """Mean KL divergence of the score maps from the labels' targets, per map in view (0 when none is);
        with ``target = "named"`` plus the chooser's cross-entropy against ``target_object`` (samples with one).

        ``labels {cam: (B, To, K, 3)}`` pixel (x, y, state) at ``image_sizes[cam]`` (H, W), the images' size
        as the batch holds them; ``target_object`` ``(B,)`` index or -1; ``shifts {cam: (B, 2)}`` integer
        ``(dy, dx)`` of a translation; ``warped {cam: (B, To)}`` bool marks frames a crop or rotation moved (their
        labels are left out); ``mixup_lambda`` / ``mixup_perm`` as the augmenter records them."""
        total = None
        weight = None
        for cam, logits in self(tokens).items():
            if cam not in labels:
                continue
            lab = labels[cam].to(logits.device, torch.float32)
            b, to, k = lab.shape[:3]
            if k != self.n_objects:
                raise ValueError(f"labels of {cam!r} have {k} objects, the grounding head {self.n_objects}")
            h, w = image_sizes[cam]
            xy = lab[..., :2]
            if shifts is not None and cam in shifts:
                dy, dx = shifts[cam].to(lab.device, torch.float32).unbind(-1)
                xy = xy + torch.stack([dx, dy], dim=-1)[:, None, None, :]
            seen = (lab[..., 2] == 1.0) & (xy[..., 0] >= 0) & (xy[..., 0] <= w) & (xy[..., 1] >= 0) & (xy[..., 1] <= h)
            if warped is not None and cam in warped:
                seen = seen & ~warped[cam].to(lab.device).bool()[:, :, None]
            xy = xy / torch.tensor([w, h], device=lab.device, dtype=torch.float32)
            if target_object is not None:
                t = target_object.to(lab.device).long()
                pick = t.clamp_min(0)[:, None, None, None].expand(b, to, 1, 2)
                xy = torch.cat([xy, xy.gather(2, pick)], dim=2)
                seen = torch.cat([seen, seen.gather(2, pick[..., 0]) & (t >= 0)[:, None, None]], dim=2)
            else:
                seen = torch.cat([seen, torch.zeros_like(seen[..., :1])], dim=2)
                xy = torch.cat([xy, xy[..., :1, :]], dim=2)
            side = grid_side(logits.shape[2], cam)
            logp = logits.log_softmax(dim=2)  # (B, To, N, K + 1)
            target = soft_targets(xy, side) * seen[..., None]  # (B, To, K + 1, N)
            mass = seen.float()
            if mixup_perm is not None and mixup_lambda is not None:
                lam = float(mixup_lambda)
                perm = mixup_perm.to(lab.device).long()
                target = lam * target + (1.0 - lam) * target[perm]
                mass = lam * mass + (1.0 - lam) * mass[perm]
            # KL divergence (the cross-entropy less the target's own entropy): 0 for a perfect readout
            ce = (target * (target.clamp_min(1e-12).log() - logp.transpose(2, 3))).sum()
            total = ce if total is None else total + ce
            weight = mass.sum() if weight is None else weight + mass.sum()
        if total is None:
            raise ValueError(f"no labels for the grounding head's cameras {list(self.cameras)}")
        loss = total / weight.clamp_min(1.0)
        if self.chooser is not None and target_object is not None:
            if language is None:
                raise ValueError("a grounding head with target='named' needs the instruction (language) for its loss")
            loss = loss + self.choice_loss(self.choose(language), target_object, mixup_lambda, mixup_perm)
        return loss

    @staticmethod
    def choice_loss(scores: torch.Tensor, target_object: torch.Tensor, mixup_lambda: torch.Tensor | float | None = None,
                    mixup_perm: torch.Tensor | None = None) -> torch.Tensor:
        """Cross-entropy of the chooser's scores ``(B, K)`` against ``target_object`` ``(B,)`` (-1: none, left
        out); with mixup (the language is a blend) ``lam`` of the sample's own object and ``1 - lam`` of its
        partner's. 0 when no sample names an object."""
        t = target_object.to(scores.device).long()
        k = scores.shape[1]
        onehot = torch.nn.functional.one_hot(t.clamp_min(0), k).float() * (t >= 0)[:, None]
        if mixup_perm is not None and mixup_lambda is not None:
            lam = float(mixup_lambda)
            onehot = lam * onehot + (1.0 - lam) * onehot[mixup_perm.to(scores.device).long()]
        mass = onehot.sum()
        return -(onehot * scores.log_softmax(dim=-1)).sum() / mass.clamp_min(1.0)
