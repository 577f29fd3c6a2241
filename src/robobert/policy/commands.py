"""``robobert export-onnx``: a checkpoint's inference graphs for the onnxruntime backend;
``robobert export-grounding``: a policy's grounding-pretrained perception as one file; and
:func:`describe`, the parameter table of ``robobert info`` (the verb is the training area's, which knows
the stages whose freezings the table counts)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

if TYPE_CHECKING:
    from robobert.policy.freezing import Freezing
    from robobert.policy.policy import RoboBERTPolicy

# Every ``robobert`` command imports this module to list its verbs: the policy (and torch) load only in
# the functions that use them.


def describe(policy: RoboBERTPolicy, freezings: Mapping[str, Freezing]) -> str:
    """A table of parameters per component and the trainable totals under each named freezing (a column
    each, headed ``trainable NAME``); the policy's own freezing is put back afterwards."""
    from robobert.policy.policy import COMPONENTS

    before = policy.freezing
    counts = {}
    for name, freezing in freezings.items():
        policy.freeze(freezing)
        counts[name] = policy.parameter_counts()
    policy.freeze(before)
    every = policy.parameter_counts()
    cfg = policy.config
    lines = [f"policy {cfg.name!r}: cameras {list(cfg.cameras)}, action_dim {cfg.action_dim}, "
             f"proprio_dim {cfg.proprio_dim}, To={cfg.n_obs_steps} T={cfg.horizon} Ta={cfg.n_action_steps}",
             f"text encoder {cfg.text.encoder!r} ({'trainable' if cfg.text.trainable else 'frozen'}), vision "
             f"{cfg.vision.backbone} {cfg.vision.model if cfg.vision.backbone == 'clip' else ''}".rstrip(),
             "",
             f"{'component':<14}{'parameters':>14}" + "".join(f"{'trainable ' + s:>20}" for s in freezings)]
    for comp in COMPONENTS:
        lines.append(f"{comp:<14}{every[comp]['total']:>14,}"
                     + "".join(f"{counts[s][comp]['trainable']:>20,}" for s in freezings))
    total = sum(c["total"] for c in every.values())
    no_text = total - every["text_encoder"]["total"]
    lines.append(f"{'total':<14}{total:>14,}"
                 + "".join(f"{sum(c['trainable'] for c in counts[s].values()):>20,}" for s in freezings))
    lines.append(f"{'without text':<14}{no_text:>14,}  ({no_text / 1e6:.1f}M)")
    return "\n".join(lines)


def _export_onnx(args: argparse.Namespace) -> int:
    from robobert.policy.backend import onnxruntime_available
    from robobert.policy.policy import RoboBERTPolicy

    if not onnxruntime_available():
        print("robobert export-onnx: needs onnxruntime and onnx: pip install 'robobert[onnx]'", file=sys.stderr)
        return 2
    from robobert.policy.onnx_backend import export_onnx

    folder = Path(args.checkpoint)
    try:
        policy = RoboBERTPolicy.from_pretrained(folder)
    except (FileNotFoundError, ValueError) as e:
        print(f"robobert export-onnx: cannot load {folder}: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else folder / "onnx"
    sizes = dict(args.camera_size or [])
    unknown = sorted(set(sizes) - set(policy.config.cameras))
    if unknown:
        print(f"robobert export-onnx: --camera-size names unknown camera(s) {unknown}; the policy's cameras: "
              f"{list(policy.config.cameras)}", file=sys.stderr)
        return 2
    try:
        report = export_onnx(policy, out, camera_sizes=sizes)
    except ValueError as e:
        print(f"robobert export-onnx: {e}", file=sys.stderr)
        return 2
    for path in report["files"]:
        print(f"wrote {path} ({Path(path).stat().st_size / 2**20:.1f} MiB)")
    print(f"one plan through onnxruntime against eager torch, same noise: max |chunk difference| "
          f"{report['max_abs_diff']:.1e}")
    return 0


def _export_grounding(args: argparse.Namespace) -> int:
    import datetime

    from robobert import __version__
    from robobert.policy.policy import RoboBERTPolicy
    from robobert.policy.pretrained_grounding import save_pretrained_grounding
    from robobert.files import finished_run

    run = finished_run(args.policy)
    folder = run[1] if run else Path(args.policy)  # a run folder: its final policy
    try:
        policy = RoboBERTPolicy.from_pretrained(folder)
        provenance = {"note": args.note or "", "robobert": __version__,
                      "exported": datetime.date.today().isoformat(),
                      "demonstrations": policy.demonstrations.to_dict() if policy.demonstrations else None}
        out = save_pretrained_grounding(policy, args.out, provenance)
    except (FileNotFoundError, ValueError) as e:
        print(f"robobert export-grounding: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB): the connector, vision encoder and grounding readout "
          f"of {folder}; a fresh policy starts from it with grounding.pretrained={str(out)!r}")
    return 0


def _camera_size(text: str) -> tuple[str, tuple[int, int]]:
    """"CAMERA=HxW" (or "CAMERA=N", square) -> (camera, (height, width))."""
    cam, sep, size = text.partition("=")
    h, x, w = size.lower().partition("x")
    if not (sep and cam and h.isdigit() and (w.isdigit() if x else not w)):
        raise argparse.ArgumentTypeError(f"expected CAMERA=HxW, got {text!r}")
    return cam, (int(h), int(w or h))


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "export-onnx", help="export a checkpoint's inference graphs for the onnxruntime backend",
        description="Export the vision encoder, the fusion and one UNet step of CHECKPOINT to ONNX (fp32), run one "
                    "plan through onnxruntime and through eager torch with the same noise, and print the largest "
                    "difference. Serving and evaluation read the graphs from CHECKPOINT/onnx (and export what is "
                    "missing themselves).")
    p.add_argument("checkpoint", help="policy folder (config.json + model.safetensors)")
    p.add_argument("--out", default=None, help="output folder (default CHECKPOINT/onnx)")
    p.add_argument("--camera-size", type=_camera_size, action="append", metavar="CAMERA=HxW",
                   help="frame size of a camera the policy keeps at native resolution (repeatable)")
    p.set_defaults(func=_export_onnx)

    p = subparsers.add_parser(
        "export-grounding", help="export a policy's grounding-pretrained perception for new policies to start from",
        description="Write the language connector, the vision encoder and the grounding readout of POLICY (a policy "
                    "folder or a run folder; typically a grounding-only training) to OUT (safetensors) with the "
                    "configuration they fit. A fresh policy whose grounding.pretrained names OUT starts from them; "
                    "the package ships one as 'playtable' (robobert/assets/README.md: how it was made).")
    p.add_argument("policy", help="policy folder (config.json + model.safetensors) or run folder")
    p.add_argument("out", help="output file (.safetensors)")
    p.add_argument("--note", default=None, help="how the weights were trained, kept in the file's metadata")
    p.set_defaults(func=_export_grounding)
