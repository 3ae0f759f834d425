"""Pictures of a DataModule's camera frames: every camera with the GT lanes projected, around the BEV raster.

    python -m topogpt.tools.show --config configs/pretrain/base.yaml --config configs/pretrain/carla_tiny.yaml \\
        --data.init_args.sensors.rig openlanev2_A --split validation --index 0 --count 2 --out runs/show

Takes the configs of a `python cli.py fit` run (any DataModule; `--data.init_args.sensors.*` turns its rendered
cameras on), builds the batch of scene `index` of `split` (`validation` unaugmented, `train` with the run's
augmentation, so the cameras have moved with the lanes), and writes `<out>/<scene>.png`: the cameras on a 3 x 3
grid by where they look (front on top, left on the left), GT lanes in green, the raster with the lanes in the
middle.
"""

from __future__ import annotations

import argparse
import logging
import re
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger(__name__)


def main(argv: list[str] | None = None) -> list[Path]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--split", choices=["validation", "train"], default="validation")
    ap.add_argument("--index", type=int, default=0, help="first batch to draw")
    ap.add_argument("--count", type=int, default=1, help="scenes to draw (from the batches from `index` on)")
    ap.add_argument("--out", type=Path, default=Path("runs/show"))
    args, rest = ap.parse_known_args(argv)

    from topogpt.cli import cli_main
    from topogpt.data.cameras.rig import CameraRig
    from topogpt.viz import camera_mosaic

    cli = cli_main([*rest, "--trainer.logger=false", "--data.init_args.num_workers=0"], run=False)
    dm = cli.datamodule
    if getattr(dm, "sensors", None) is None:
        raise SystemExit("show: the DataModule has no cameras; add --data.init_args.sensors.rig openlanev2_A (or _B)")
    dm.setup("fit")
    dm.train_collate.builder.keep_graphs = True  # the augmented lanes, to project them
    loader = dm.val_dataloader() if args.split == "validation" else dm.train_dataloader()
    args.out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    names, ground_z = dm.sensors.rig.names, dm.sensors.rig.ground_z
    for b, batch in enumerate(loader):
        if b < args.index:
            continue
        graphs = batch["graph"] or [None] * len(batch["scene_id"])
        for i, scene in enumerate(batch["scene_id"]):
            rig = CameraRig(
                names,
                dm.sensors.rig.hw,
                batch["intrinsics"][i].double().numpy(),
                batch["cam_to_ego"][i].double().numpy(),
                ground_z=ground_z,
            )
            pic = camera_mosaic(batch["images"][i].numpy(), rig, graphs[i], batch["raster"][i].numpy(), dm.bev)
            path = args.out / (re.sub(r"[^A-Za-z0-9_.-]+", "_", scene) + ".png")
            cv2.imwrite(str(path), np.ascontiguousarray(pic[..., ::-1]))
            written.append(path)
            print(path)
            if len(written) == args.count:
                return written
    return written


if __name__ == "__main__":
    main()
