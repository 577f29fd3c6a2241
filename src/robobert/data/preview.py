"""``robobert augment-preview``: a PNG grid of one window under each augmentation.

Rows: original, salt-and-pepper, translation, colour jitter, robotic mixup (with a second window);
columns: every frame of every camera. Each augmentation is shown alone and forced on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from robobert.data.augment import Augmenter
from robobert.data.config import AugmentConfig
from robobert.data.datasets import make_pool
from robobert.data.store import Store
from robobert.data.windows import WindowDataset


def preview_rows(batch: dict, cfg: AugmentConfig, seed: int = 0) -> list[tuple[str, dict[str, torch.Tensor]]]:
    """``(label, {camera: (To, H, W, 3) float in [0, 1]})`` for the original and each augmentation.

    ``batch`` holds two samples (the second is the mixup partner); rows show the first.
    """
    off = AugmentConfig.none()
    variants = [
        ("original", off),
        (f"salt-and-pepper snr={cfg.salt_pepper_snr}", off.replace(salt_pepper=True, salt_pepper_prob=1.0,
                                                                  salt_pepper_snr=cfg.salt_pepper_snr)),
        (f"translation amp={cfg.translate_amplitude}", off.replace(translate=True,
                                                                  translate_amplitude=cfg.translate_amplitude)),
        (f"resized crop area>={cfg.resized_crop_scale}", off.replace(resized_crop=True, resized_crop_prob=1.0,
                                                                    resized_crop_scale=cfg.resized_crop_scale)),
        (f"rotation +-{cfg.rotate_degrees:g} deg", off.replace(rotate=True, rotate_prob=1.0,
                                                               rotate_degrees=cfg.rotate_degrees)),
        (f"hsv jitter h={cfg.jitter_hue} s={cfg.jitter_saturation} v={cfg.jitter_value}",
         off.replace(color_jitter=True, jitter_hue=cfg.jitter_hue, jitter_saturation=cfg.jitter_saturation,
                     jitter_value=cfg.jitter_value)),
    ]
    rows = []
    for label, vcfg in variants:
        g = torch.Generator().manual_seed(seed)
        out = Augmenter(vcfg).images(batch, g)
        rows.append((label, {c: x[0] for c, x in out["images"].items()}))
    mix = Augmenter(off.replace(mixup=True, mixup_alpha=cfg.mixup_alpha))
    for s in range(seed, seed + 64):  # a draw whose partner of sample 0 is the other sample
        mixed = mix.mixup(batch, torch.Generator().manual_seed(s))
        if int(mixed["mixup_perm"][0]) != 0:
            break
    lam = float(mixed["mixup_lambda"])
    rows.append((f"mixup lambda={lam:.2f} (alpha={cfg.mixup_alpha})", {c: x[0] for c, x in mixed["images"].items()}))
    return rows


def render_grid(rows: list[tuple[str, dict[str, torch.Tensor]]], cell: int = 160) -> Image.Image:
    """Compose the rows into one RGB image with a label above each row."""
    label_h = 16
    n_cols = sum(x.shape[0] for x in rows[0][1].values())
    grid = Image.new("RGB", (n_cols * cell, len(rows) * (cell + label_h)), "white")
    draw = ImageDraw.Draw(grid)
    for r, (label, cams) in enumerate(rows):
        y = r * (cell + label_h)
        draw.text((4, y + 2), label, fill="black")
        col = 0
        for cam, frames in cams.items():
            for t in range(frames.shape[0]):
                arr = (frames[t].clamp(0, 1).numpy() * 255).round().astype(np.uint8)
                grid.paste(Image.fromarray(arr).resize((cell, cell), Image.NEAREST), (col * cell, y + label_h))
                if r == 0:
                    text = f"{cam} t{t}"
                    box = draw.textbbox((col * cell + 4, y + label_h + 2), text)
                    draw.rectangle(box, fill="black")
                    draw.text((col * cell + 4, y + label_h + 2), text, fill="white")
                col += 1
    return grid


def write_preview(store_path: str | Path, out: str | Path, index: int = 0, seed: int = 0,
                  cfg: AugmentConfig | None = None, n_obs_steps: int = 2, horizon: int = 16) -> Path:
    """Write the augmentation grid of window ``index`` of the store to ``out`` (PNG)."""
    store = Store(store_path)
    ds = WindowDataset(store, store.annotations, make_pool(store.annotations, "standard", ()), store.cameras,
                       n_obs_steps, horizon, "pad", use_proprio=False)
    if not 0 <= index < len(ds):
        raise IndexError(f"--index {index} out of range: the store has {len(ds)} windows")
    partner = (index + len(ds) // 2) % len(ds)
    items = [ds[index], ds[partner]]
    batch = {"images": {c: torch.stack([it["images"][c] for it in items]) for c in ds.cameras},
             "actions": torch.stack([it["actions"] for it in items])}
    grid = render_grid(preview_rows(batch, cfg or AugmentConfig(), seed))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out, format="PNG")
    return out
