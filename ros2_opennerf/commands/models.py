"""``opennerf models export|check``: convert the foundation models to ONNX, and validate a models directory.

    opennerf models export --out DIR [--clip NAME:PRETRAINED] [--sam vit_h|vit_l|vit_b|mobile --checkpoint FILE]
                                     [--detector owlv2|owlvit [--detector-checkpoint ID_OR_DIR]]
                                     [--tracker propagation [--tracker-top-k K]]
    opennerf models check DIR [--no-checksums]

Exporting needs torch and the model packages (requirements/models.txt); weights come from the given files or, when
the machine is online, from the model hubs. ``PRETRAINED`` ``random`` exports the architecture with random weights
(tests, benchmarks; ``check`` warns about it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ros2_opennerf.cli import CliError

DEFAULT_CLIP = "ViT-B-32-quickgelu:laion400m_e32"
SAM_VARIANTS = ("vit_h", "vit_l", "vit_b", "mobile")
DETECTORS = ("owlv2", "owlvit")


def add_parser(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="models_command", metavar="ACTION")
    sub.required = True
    exp = sub.add_parser("export", help="export models to ONNX and write the manifest",
                         description="Export models to ONNX into a models directory (merged into its manifest).")
    exp.add_argument("--out", required=True, metavar="DIR", help="models directory (created; existing entries kept)")
    exp.add_argument("--clip", metavar="NAME:PRETRAINED", nargs="?", const=DEFAULT_CLIP, default=None,
                     help=f"open_clip model and weights tag (bare --clip: {DEFAULT_CLIP}); NAME may be a model-config "
                     ".json; PRETRAINED 'random' for random weights")
    exp.add_argument("--clip-checkpoint", metavar="FILE", default=None,
                     help="local open_clip checkpoint for --clip NAME (instead of downloading PRETRAINED)")
    exp.add_argument("--dense-size", metavar="HxW", default="384x512",
                     help="input size of the dense (background) CLIP tower (default 384x512)")
    exp.add_argument("--no-dense", action="store_true", help="skip the dense CLIP tower")
    exp.add_argument("--sam", choices=SAM_VARIANTS, default=None, help="SAM variant to export")
    exp.add_argument("--checkpoint", metavar="FILE", default=None,
                     help="SAM checkpoint .pth (e.g. sam_vit_h_4b8939.pth); without it --sam needs --random-sam")
    exp.add_argument("--random-sam", action="store_true", help="export SAM with random weights (tests, benchmarks)")
    exp.add_argument("--detector", choices=DETECTORS, default=None, help="open-vocabulary detector to export")
    exp.add_argument("--detector-checkpoint", metavar="ID_OR_DIR", default=None,
                     help="hub id or save_pretrained directory of the detector (default: the variant's hub id); "
                     "'random' for random weights")
    exp.add_argument("--tracker", choices=("propagation",), default=None,
                     help="export the video-segmentation tracker's memory readout (keys: clip_dense or tracker_keys)")
    exp.add_argument("--tracker-top-k", type=int, default=5, metavar="K",
                     help="memory cells each new cell reads from (default 5; at most the key grid's cells)")
    exp.add_argument("--tracker-temperature", type=float, default=0.05, metavar="T",
                     help="softmax temperature of the readout's affinities (default 0.05)")
    exp.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    chk = sub.add_parser("check", help="validate a models directory",
                         description="Validate a models directory: files, checksums and model signatures.")
    chk.add_argument("dir", metavar="DIR", help="models directory")
    chk.add_argument("--no-checksums", action="store_true", help="skip the sha256 checks (fast on vit_h)")


def run(args: argparse.Namespace) -> int:
    if args.models_command == "export":
        return _export(args)
    return _check(args)


def _check(args: argparse.Namespace) -> int:
    from opennerf_core.backends.model_check import check_model_dir

    report = check_model_dir(args.dir, verify_checksums=not args.no_checksums)
    print(report.format())
    if not report.ok:
        raise CliError(f"{args.dir}: {len(report.problems)} problem(s); first: {report.problems[0]}")
    return 0


def parse_clip(spec: str, checkpoint: str | None) -> tuple[str, str | None]:
    """``NAME:PRETRAINED`` (or ``NAME`` with a checkpoint) -> (name, pretrained or None for random/checkpoint)."""
    name, sep, pretrained = spec.rpartition(":")
    if not sep:
        name, pretrained = spec, ""
    if not name:
        raise CliError(f"--clip {spec!r}: expected NAME:PRETRAINED, e.g. {DEFAULT_CLIP}")
    if not pretrained and checkpoint is None:
        raise CliError(f"--clip {spec!r}: give NAME:PRETRAINED (e.g. {DEFAULT_CLIP}), NAME with --clip-checkpoint "
                       "FILE, or NAME:random")
    return name, (None if pretrained in ("", "random") else pretrained)


def parse_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--dense-size {text!r}: expected HxW, e.g. 384x512") from None
    return h, w


def _export(args: argparse.Namespace) -> int:
    if not (args.clip or args.sam or args.detector or args.tracker):
        raise CliError(f"nothing to export: give --clip [{DEFAULT_CLIP}], --sam VARIANT --checkpoint FILE, "
                       "--detector owlv2 and/or --tracker propagation")
    if args.sam and args.checkpoint is None and not args.random_sam:
        raise CliError(f"--sam {args.sam}: give --checkpoint FILE (e.g. sam_vit_h_4b8939.pth) or --random-sam")
    if args.clip_checkpoint and not args.clip:
        raise CliError("--clip-checkpoint needs --clip NAME")
    out = Path(args.out)
    try:
        if args.clip:
            _export_clip(args, out)
        if args.sam:
            _export_sam(args, out)
        if args.detector:
            _export_detector(args, out)
        if args.tracker:
            from opennerf_core.export.tracker import export_tracker

            print(f"exporting the {args.tracker} tracker's memory readout (top_k {args.tracker_top_k}) to {out}")
            export_tracker(out, args.tracker_top_k, args.tracker_temperature, opset=args.opset)
    except ImportError as exc:
        raise CliError(str(exc)) from None
    except (ValueError, FileNotFoundError, OSError) as exc:
        raise CliError(str(exc)) from None
    from opennerf_core.backends.model_check import check_model_dir

    report = check_model_dir(out, verify_checksums=False)
    print(report.format())
    if not report.ok:
        raise CliError(f"{out}: exported files fail the check: {report.problems[0]}")
    return 0


def _export_clip(args: argparse.Namespace, out: Path) -> None:
    from opennerf_core.export.clip import export_clip

    name, pretrained = parse_clip(args.clip, args.clip_checkpoint)
    print(f"exporting CLIP {name} ({pretrained or args.clip_checkpoint or 'random weights'}) to {out}")
    export_clip(out, name, pretrained, args.clip_checkpoint, dense=not args.no_dense,
                dense_size=parse_size(args.dense_size), opset=args.opset)


def _export_sam(args: argparse.Namespace, out: Path) -> None:
    from opennerf_core.export.sam import export_sam

    print(f"exporting SAM {args.sam} ({args.checkpoint or 'random weights'}) to {out}")
    export_sam(out, args.sam, args.checkpoint, opset=args.opset)  # merges its entries into the manifest


def _export_detector(args: argparse.Namespace, out: Path) -> None:
    from opennerf_core.export.proposer import DETECTOR_VARIANTS, export_detector

    checkpoint = args.detector_checkpoint
    if checkpoint is None:
        checkpoint = DETECTOR_VARIANTS[args.detector]["hub"]
    elif checkpoint == "random":
        checkpoint = None
    print(f"exporting detector {args.detector} ({checkpoint or 'random weights'}) to {out}")
    export_detector(out, args.detector, checkpoint, opset=args.opset)
