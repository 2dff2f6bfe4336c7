"""Runs inside nerfstudio's own venv (not the project's), called by ``bench/bench_vs_nerfacto.py``.

    python nerfacto_helper.py alexnet TORCH_HOME           # an AlexNet file with random weights for LPIPS
    python nerfacto_helper.py times EVENTS_DIR OUT.json    # wall time of each logged training step
    python nerfacto_helper.py render CONFIG.yml STEP OUT_DIR   # render the held-out views of one checkpoint

nerfacto's model builds torchmetrics' LPIPS, which loads torchvision's ImageNet AlexNet; that file cannot be
downloaded here, so ``alexnet`` writes one with random weights into ``TORCH_HOME/hub/checkpoints`` (torch.hub loads a
cached file without checking it). LPIPS is therefore meaningless and not reported; PSNR and SSIM do not use it.
``render`` writes ``OUT_DIR/<image stem>.png`` (the rendered colour) and ``OUT_DIR/metrics.json`` (nerfstudio's own
per-image PSNR / SSIM, for reference: the bench scores the PNGs with the project's metric code, so that both fields are
measured by the same functions).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def write_random_alexnet(torch_home: Path) -> Path:
    import torch
    import torchvision

    path = torch_home / "hub" / "checkpoints" / "alexnet-owt-7be5be79.pth"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(torchvision.models.alexnet(weights=None).state_dict(), path)
    return path


def step_times(events_dir: Path, out: Path) -> None:
    """``{"steps": [...], "wall_time": [...]}`` of the training loop's logged steps (tensorboard events: nerfstudio
    logs every ``steps_per_log`` steps, step 0 included)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(events_dir), size_guidance={"scalars": 0})
    acc.Reload()
    tag = "Train Iter (time)"
    if tag not in acc.Tags()["scalars"]:
        raise SystemExit(f"{events_dir}: no {tag!r} scalars; tags: {acc.Tags()['scalars']}")
    events = acc.Scalars(tag)
    out.write_text(json.dumps({"steps": [e.step for e in events], "wall_time": [e.wall_time for e in events],
                               "iter_seconds": [e.value for e in events]}))


def render_checkpoint(config_path: Path, step: int, out_dir: Path) -> None:
    import numpy as np
    import torch
    from nerfstudio.utils.eval_utils import eval_setup
    from PIL import Image

    def at_step(config):
        config.load_step = step
        return config

    _config, pipeline, _ckpt, loaded_step = eval_setup(config_path, test_mode="test", update_config_callback=at_step)
    if loaded_step != step:
        raise SystemExit(f"{config_path}: loaded step {loaded_step}, asked for {step}")
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = pipeline.datamanager.eval_dataset
    names = [Path(p).stem for p in dataset._dataparser_outputs.image_filenames]
    per_image = {}
    pipeline.eval()
    with torch.no_grad():
        for camera, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
            outputs = pipeline.model.get_outputs_for_camera(camera=camera)
            metrics, _images = pipeline.model.get_image_metrics_and_images(outputs, batch)
            name = names[int(batch["image_idx"])]
            rgb = (outputs["rgb"].clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
            Image.fromarray(rgb).save(out_dir / f"{name}.png")
            per_image[name] = {k: float(metrics[k]) for k in ("psnr", "ssim") if k in metrics}
    (out_dir / "metrics.json").write_text(json.dumps({"step": step, "per_image": per_image}, indent=1))


def main(argv: list[str]) -> None:
    if argv[:1] == ["alexnet"] and len(argv) == 2:
        print(write_random_alexnet(Path(argv[1])))
    elif argv[:1] == ["times"] and len(argv) == 3:
        step_times(Path(argv[1]), Path(argv[2]))
    elif argv[:1] == ["render"] and len(argv) == 4:
        render_checkpoint(Path(argv[1]), int(argv[2]), Path(argv[3]))
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
