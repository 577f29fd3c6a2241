"""Grounding-pretrained perception: the weights a fresh policy's language connector, vision encoder (with its
FiLM maps) and grounding readout start from (``GroundingConfig.pretrained``).

Not part of the paper. The paper starts from a pretrained CLIP; the ``tiny`` CNN is learnt from scratch, and
a training of a few thousand steps on 2 cores cannot spend many of them on learning what the objects look
like. A grounding-only training (``TrainConfig.grounding_only_steps`` = its steps, on labelled demonstrations
and still frames) teaches exactly that; :func:`save_pretrained_grounding` keeps what it trained, and
:func:`load_pretrained_grounding` puts it into a new policy, whose action head then learns on top.

File: one safetensors file holding the tensors of the three modules under their policy keys
(``connector.*``, ``vision.*``, ``grounding.*``). Its metadata ``robobert_grounding`` is JSON: what the
weights fit (:func:`fit_of`: the text encoder, the connector's and the vision encoder's shapes, the model
width, the cameras, the named objects in order and how the instruction's object is chosen) and
``provenance`` (free-form: how it was trained). Loading refuses a file whose fit differs, naming the fields.

Shipped: ``"playtable"`` (``robobert/assets/playtable_grounding.safetensors``, how it was made:
``robobert/assets/README.md``), for the quickstart's ``tiny`` policy on the play table's 96 / 84 px cameras.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from robobert.config import ConfigError
from robobert.policy.checkpoint import CheckpointError, read_weights
from robobert.policy.configuration import PolicyConfig

MODULES = ("connector", "vision", "grounding")
METADATA_KEY = "robobert_grounding"
SHIPPED = {"playtable": "playtable_grounding.safetensors"}
# vision fields that do not change what the conv encoder's weights mean (the ViT's, the inference precision)
_VISION_IGNORED = ("model", "pretrained", "post_layernorm", "vit", "freeze_blocks", "cpu_inference_bf16")


def fit_of(cfg: PolicyConfig) -> dict[str, Any]:
    """What a set of pretrained perception weights fits: a JSON-able dict compared field by field on loading."""
    text = cfg.text.to_dict()
    vision = {k: v for k, v in cfg.vision.to_dict().items() if k not in _VISION_IGNORED}
    fit = {"text_encoder": text["encoder"],
           "connector": {k: v for k, v in text.items() if k.startswith("connector")},
           "vision": vision, "d_model": cfg.fusion.d_model, "cameras": list(cfg.cameras),
           "objects": list(cfg.grounding.objects), "target": cfg.grounding.target}
    return json.loads(json.dumps(fit))  # as the file's metadata holds it (tuples as lists)


def from_option(text: str) -> str | None:
    """The ``grounding.pretrained`` value of a command-line option: ``"none"`` -> None (learnt from scratch)."""
    return None if text == "none" else text


def resolve(source: str | Path) -> Path:
    """A shipped name (:data:`SHIPPED`) or a file path -> the file (FileNotFoundError names both kinds)."""
    name = str(source)
    if name in SHIPPED:
        return Path(str(resources.files("robobert").joinpath("assets", SHIPPED[name])))
    path = Path(name).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"pretrained grounding weights {name!r}: neither a shipped name "
                                f"({', '.join(sorted(SHIPPED))}) nor an existing file")
    return path


def _state_of(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v for k, v in policy.state_dict().items() if k.split(".", 1)[0] in MODULES}


def save_pretrained_grounding(policy: Any, path: str | Path, provenance: dict[str, Any] | None = None) -> Path:
    """Write ``policy``'s connector, vision encoder and grounding readout to ``path`` (safetensors, atomically)
    with their fit and ``provenance`` in the metadata."""
    from safetensors.torch import save_file

    if policy.grounding is None:
        raise ValueError("the policy has no grounding readout (grounding.objects is empty): nothing was pretrained")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"fit": fit_of(policy.config), "provenance": provenance or {}}
    state = {k: v.detach().cpu().contiguous() for k, v in _state_of(policy).items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata={"format": "pt", "producer": "robobert", METADATA_KEY: json.dumps(meta)})
    tmp.replace(path)
    return path


def read_pretrained_grounding(source: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any], Path]:
    """(tensors, metadata {"fit", "provenance"}, file) of a shipped name or a file written by
    :func:`save_pretrained_grounding`."""
    path = resolve(source)
    state, metadata = read_weights(path)
    if METADATA_KEY not in metadata:
        raise CheckpointError(f"{path} holds no pretrained grounding weights (no {METADATA_KEY!r} metadata; "
                              f"`robobert export-grounding` writes them)")
    try:
        meta = json.loads(metadata[METADATA_KEY])
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: its {METADATA_KEY!r} metadata is not JSON: {e}") from e
    return state, meta, path


def fit_differences(saved: dict[str, Any], wanted: dict[str, Any], prefix: str = "") -> list[str]:
    """The fields where two fits differ, as ``"name: saved X, policy Y"``."""
    out = []
    for key in sorted(set(saved) | set(wanted)):
        a, b = saved.get(key), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += fit_differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: saved {a!r}, policy {b!r}")
    return out


def load_pretrained_grounding(policy: Any, source: str | Path) -> dict[str, Any]:
    """Copy the pretrained connector, vision encoder and grounding readout of ``source`` into ``policy`` (in
    place); returns the file's metadata. Refuses (ConfigError) weights trained for another configuration and
    (CheckpointError) a file whose tensors do not match the policy's."""
    state, meta, path = read_pretrained_grounding(source)
    differences = fit_differences(meta.get("fit", {}), fit_of(policy.config))
    if differences:
        raise ConfigError(f"the pretrained grounding weights {path} were trained for another policy configuration: "
                          + "; ".join(differences[:6]) + (f" and {len(differences) - 6} more" if len(differences) > 6
                                                          else ""))
    own = _state_of(policy)
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    wrong = [f"{k} {tuple(state[k].shape)} (policy {tuple(v.shape)})" for k, v in own.items()
             if k in state and state[k].shape != v.shape]
    if missing or unexpected or wrong:
        raise CheckpointError(f"{path} does not match the policy: missing {missing[:4]}, unexpected {unexpected[:4]}, "
                              f"shapes {wrong[:4]}")
    if not all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point()):
        raise CheckpointError(f"{path} holds NaN or infinite weights")
    policy.load_state_dict(state, strict=False)
    return meta
