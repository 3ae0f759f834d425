"""An interactive view of OpenLane-V2 frames and a method's lanes: a rerun-sdk recording (.rrd).

    python -m topogpt.tools.view --data data/openlanev2_carla_A --split val --pred runs/submission_carla_A.pkl \\
        --frames 8 --out runs/view.rrd
    rerun runs/view.rrd          # the viewer (pip's rerun-sdk ships it)

Each frame of the split (the first `--frames`, in key order, or the ones `--every` steps apart) is a step of the
`frame` timeline, and holds:

- `cameras/<name>/image`: every camera's image (scaled by `--scale`), with the GT lanes projected into it
  (`cameras/<name>/gt`, green) and the predicted ones (`cameras/<name>/pred`, red) as 2-D line strips; segments with an
  end behind the camera are left out;
- `bev/gt/lanes`, `bev/pred/lanes`: the lanes in the ego frame (metres, z from the data), and their edges
  (`bev/gt/edges`, `bev/pred/edges`: an arrow across each joint, from a point before the predecessor's end to one
  after the successor's start);
- `bev/connections/broken`: GT edges whose two lanes are both matched but whose predicted lanes do not connect within
  0.5 m (yellow, at the middle of the gap), and `bev/connections/missed`: GT edges with a lane unmatched (blue, at the
  GT joint) (`topogpt.metrics.connections.edge_status`);
- `frame/name`: the frame's key, as a text log.

With `--png` it also writes a picture of the same frames' BEV graphs (`topogpt.viz.draw_topology` in the box of
`--bev`, a BEV YAML such as configs/data/bev/carla_half.yaml; default the paper's): GT grey, the prediction red,
arrows at its edges, the GT connections it breaks or misses marked. Without `--pred` the GT alone is drawn.

The submission is read like `python -m topogpt.evaluate` reads it (a pickle through the restricted unpickler:
loading one never runs code); every lane is drawn, edges where its topology > 0.5.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from topogpt.data.cameras.rig import CameraRig
from topogpt.data.openlanev2.datamodule import OpenLaneV2Index
from topogpt.data.openlanev2.format import OpenLaneV2Error, read_predictions
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.tools.curves import write_panels
from topogpt.viz import draw_topology, joint_arrows, projected_segments

log = logging.getLogger(__name__)

GT_COLOR, PRED_COLOR = (0, 220, 0), (255, 70, 70)
BROKEN_COLOR, MISSED_COLOR = (255, 230, 0), (80, 160, 255)


def lanes_3d(graph: LaneGraph) -> np.ndarray:
    """(M, K, 3) lane points with z (0 where the graph has none)."""
    z = graph.z if graph.z is not None else np.zeros(graph.lanes.shape[:2])
    return np.concatenate([graph.lanes.astype(np.float64), np.asarray(z, np.float64)[..., None]], axis=-1)


def log_frame(
    rec, index: OpenLaneV2Index, i: int, gt: LaneGraph, pred: LaneGraph | None, scale: float
) -> dict[str, int]:
    """Log frame `i` of `index` (its GT graph `gt`, and its prediction) at the recording's current time; returns
    counts logged."""
    import rerun as rr

    from topogpt.metrics.connections import edge_status

    images, k = [], index.intrinsics[i].copy()
    for img in index.read_images(i):
        if scale != 1.0:
            img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max(1, round(img.shape[0] * scale))),
                             interpolation=cv2.INTER_AREA)  # fmt: skip
        images.append(np.ascontiguousarray(img))
    k[:, :2] *= scale
    rig = CameraRig(index.cameras, np.array([im.shape[:2] for im in images]), k, index.cam_to_ego[i], name=gt.name)
    rec.log("frame/name", rr.TextLog(gt.name))
    for c, name in enumerate(index.cameras):
        rec.log(f"cameras/{name}/image", rr.Image(images[c]))
        for who, g, color in (("gt", gt, GT_COLOR), ("pred", pred, PRED_COLOR)):
            if g is not None:
                rec.log(f"cameras/{name}/{who}", rr.LineStrips2D(projected_segments(rig, c, g), colors=color))
    counts = {"gt_lanes": gt.num_lanes, "gt_edges": len(gt.edges)}
    for who, g, color in (("gt", gt, GT_COLOR), ("pred", pred, PRED_COLOR)):
        if g is None:
            continue
        rec.log(f"bev/{who}/lanes", rr.LineStrips3D(lanes_3d(g), colors=color))
        tails, heads = joint_arrows(lanes_3d(g), g.edges)
        rec.log(f"bev/{who}/edges", rr.Arrows3D(origins=tails, vectors=heads - tails, colors=color))
    if pred is not None:
        status, ends = edge_status(pred, gt)
        broken = np.concatenate([ends[status == 1].mean(axis=1), np.zeros(((status == 1).sum(), 1))], axis=1)
        joint = lanes_3d(gt)[np.asarray(gt.edges, np.int64).reshape(-1, 2)[status == 2, 0], -1] if len(status) else []
        rec.log("bev/connections/broken", rr.Points3D(broken.reshape(-1, 3), colors=BROKEN_COLOR, radii=0.6))
        rec.log("bev/connections/missed", rr.Points3D(np.reshape(joint, (-1, 3)), colors=MISSED_COLOR, radii=0.6))
        counts.update(pred_lanes=pred.num_lanes, pred_edges=len(pred.edges), connected=int((status == 0).sum()),
                      broken=int((status == 1).sum()), missed=int((status == 2).sum()))  # fmt: skip
    return counts


def write_view(
    data: str | Path,
    out: str | Path,
    split: str = "val",
    subset: str = "A",
    pred: str | Path | None = None,
    frames: int = 8,
    every: int = 1,
    scale: float = 0.5,
    png: str | Path | None = None,
    bev: BEVGrid = PAPER_BEV,
) -> tuple[Path, list[dict[str, int]]]:
    """Write the recording (and with `png` the BEV picture; see the module docstring); returns its path and the
    per-frame counts logged.

    Raises:
        OpenLaneV2Error: a malformed data root or submission, naming the file and field; a submission with no
            frame of the split.
    """
    import rerun as rr

    from topogpt.evaluate import _graph

    if frames < 1 or every < 1 or not scale > 0:
        raise ValueError(f"view: frames and every must be >= 1 and scale > 0, got {frames}, {every}, {scale}")
    index = OpenLaneV2Index.read(data, subset, split)
    order = np.argsort(["/".join(k) for k in index.keys], kind="stable")
    preds = None
    if pred is not None:
        _, preds = read_predictions(pred)
        order = np.array([i for i in order if tuple(index.keys[i]) in preds], np.int64)
        if not len(order):
            raise OpenLaneV2Error(f"{pred}: no frame of {data} split {split!r} (e.g. {tuple(index.keys[0])})")
    chosen = order[::every][:frames]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("topogpt_view")
    rec.save(str(out))
    counts, tiles = [], []
    try:
        for step, i in enumerate(tqdm(chosen, desc="view", unit="frame")):
            rec.set_time("frame", sequence=step)
            g = index.graph(int(i))
            p = None if preds is None else _graph(preds[tuple(index.keys[i])], name=g.name)[0]
            counts.append(log_frame(rec, index, int(i), g, p, scale))
            if png is not None:
                pic = draw_topology(g, None, bev, color=(200, 200, 200)) if p is None else draw_topology(p, g, bev)
                tiles.append(np.pad(pic, ((2, 2), (2, 2), (0, 0)), constant_values=255))
    finally:
        rec.flush()
        rec.disconnect()
    if png is not None and tiles:
        write_panels(tiles, png, 4, "view")
    return out, counts


def main(argv: Sequence[str] | None = None) -> Path:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="an OpenLane-V2 data root (frame JSONs or the collected pickle)")
    p.add_argument("--split", default="val")
    p.add_argument("--subset", default="A", choices=["A", "B"])
    p.add_argument("--pred", default=None, help="a submission (pickle or JSON); default: GT only")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--every", type=int, default=1, help="take every n-th frame")
    p.add_argument("--scale", type=float, default=0.5, help="image scale")
    p.add_argument("--out", default="runs/view.rrd")
    p.add_argument("--png", default=None, help="also a picture of the frames' BEV graphs with their edges")
    p.add_argument("--bev", default=None, help="the picture's box: a BEV YAML (default: the paper's box)")
    args = p.parse_args(argv)
    bev = PAPER_BEV if args.bev is None else BEVGrid.coerce(yaml.safe_load(Path(args.bev).read_text()))
    path, counts = write_view(args.data, args.out, args.split, args.subset, args.pred, args.frames, args.every,
                              args.scale, args.png, bev)  # fmt: skip
    total = {k: sum(c.get(k, 0) for c in counts) for k in counts[0]} if counts else {}
    print(f"wrote {path}: {len(counts)} frames; " + ", ".join(f"{k} {v}" for k, v in total.items()))
    print(f"open it with: rerun {path}" + (f"; wrote {args.png}" if args.png else ""))
    return path


if __name__ == "__main__":
    main()
