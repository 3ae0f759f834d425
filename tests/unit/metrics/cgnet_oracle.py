"""Runs CGNet's point-level evaluator on our frames and writes the fixture of `test_point_level_cgnet.py`.

CGNet's code is not part of this repository: this script loads it from a checkout. From
XiaoMi/CGNet (https://github.com/XiaoMi/CGNet) it runs, unchanged:

- `projects/mmdet3d_plugin/datasets/topo_eval/` (topo_evaluator.py, topo_metrics.py, geotopo.py,
  apls.py, apls_utils.py): `GraphEvaluator(radius=5, interp_dist=2.5, prop_dist=80, gmode='direct')`,
  as `_evaluate_single` in `datasets/nuscenes_map_dataset.py` builds it;
- the GT graph builder `LiDARInstanceLines.get_graph_gt` (`datasets/nuscenes_map_dataset.py`: lanes
  chained, a GT edge with mismatching endpoints repaired by flipping a lane, exact duplicates
  merged) and the predicted graph builder `CGNetNMSFreeCoder.decode_single`
  (`core/bbox/coders/nms_free_coder.py`: endpoints of connected lanes averaged in lane order, then
  the same chaining and merging). These two are methods of classes that need mmdet, so their source
  is cut out of the files with `ast` and run on a stand-in `self` (the data the method reads).
  `decode_single` gets the lanes as its normalised points with `pc_range = [0, 0, -2, 1, 1, 2]`
  (denormalisation is then the identity, exactly), descending class logits (topk keeps the lane
  order), all boxes inside `post_center_range` and the adjacency as 0 / 1 scores.

Frames: `metric_frames.box_frames` (roads over the OpenLane-V2 box and beyond, forks, merges,
perturbed predictions), float32 as CGNet's tensors. Each frame is scored once without a crop
(`cgnet_reference`) and, for the first `--crop-frames`, once more with CGNet's nuScenes crop: GT
points clamped into the 30 m x 60 m patch by `get_graph_gt` (its `max_x = 15`, `max_y = 30`),
predictions clamped likewise before the decoder (a CGNet model cannot place a point outside the
patch), pred lanes left with no length dropped (`cgnet_nuscenes`).

A frame with predicted but no GT nodes in the GEO window makes CGNet's `topoMetric` raise
ZeroDivisionError (its evaluation stops); such frames are kept, flagged `geo_error`, with G-IoU, SDA
and APLS computed by the same calls `evaluate_graph` makes and G-F1 / T-F1 / JT-F1 NaN.

Reproduce (about 10 minutes on one core):

    git clone https://github.com/XiaoMi/CGNet /tmp/CGNet   # fda280c / 1fe115b were read
    pip install rtree utm                                 # besides networkx, shapely, opencv, torch
    python tests/unit/metrics/cgnet_oracle.py --cgnet /tmp/CGNet

`--cgnet` is the checkout or its `projects/mmdet3d_plugin/datasets/topo_eval` folder (the graph
builders are then looked up two and four levels up). Output: tests/fixtures/cgnet/frames.npz.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import sys
import textwrap
import time
import types
import warnings
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from metric_frames import box_frames  # noqa: E402

FIXTURE = HERE.parents[1] / "fixtures" / "cgnet" / "frames.npz"
#: CGNet's metric names in `POINT_METRICS` order (G-IoU, SDA, G-F1, T-F1, JT-F1, APLS).
CGNET_NAMES = ("Graph IoU", "SDA", "GEO F1", "TOPO F1", "JTOPO F1", "APLS")
#: nuScenes patch of CGNet's configs: (max_x, max_y) = (patch_w / 2, patch_h / 2).
PATCH = (15.0, 30.0)
SEED = 2024


def _paths(root: Path) -> tuple[Path, Path, Path]:
    """(topo_eval folder, nuscenes_map_dataset.py, nms_free_coder.py) of a checkout."""
    if (root / "topo_evaluator.py").exists():
        topo = root
        datasets = root.parent
    else:
        datasets = root / "projects" / "mmdet3d_plugin" / "datasets"
        topo = datasets / "topo_eval"
    coder = datasets.parent / "core" / "bbox" / "coders" / "nms_free_coder.py"
    found = [topo / "topo_evaluator.py", datasets / "nuscenes_map_dataset.py", coder]
    missing = [str(p) for p in found if not p.exists()]
    if missing:
        raise SystemExit(f"cgnet_oracle: not a CGNet checkout, missing {missing}")
    return topo, datasets / "nuscenes_map_dataset.py", coder


def _functions(path: Path, names: set[str], namespace: dict) -> dict:
    """Exec the (module- or class-level) functions `names` of a source file in `namespace`."""
    src = path.read_text()
    found = {}
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.FunctionDef) and node.name in names and node.name not in found:
            found[node.name] = textwrap.dedent(ast.get_source_segment(src, node))
    if set(found) != names:
        raise SystemExit(f"cgnet_oracle: {path} lacks {sorted(names - set(found))}")
    for code in found.values():
        exec(compile(code, str(path), "exec"), namespace)
    return {k: namespace[k] for k in names}


def load_cgnet(root: Path):
    """(GraphEvaluator class, topo_metrics module, get_graph_gt, decode_single) from a checkout."""
    import networkx as nx
    import torch
    from shapely.geometry import LineString

    topo, dataset_py, coder_py = _paths(root)
    pkg = types.ModuleType("cgnet_topo_eval")  # the folder has no __init__.py: a namespace package
    pkg.__path__ = [str(topo)]
    sys.modules["cgnet_topo_eval"] = pkg
    evaluator = importlib.import_module("cgnet_topo_eval.topo_evaluator")
    metrics = importlib.import_module("cgnet_topo_eval.topo_metrics")

    def to_tensor(data):  # mmdet.datasets.pipelines.to_tensor for arrays
        return torch.from_numpy(data)

    def bbox_cxcywh_to_xyxy(bbox):  # mmdet.core.bbox.transforms.bbox_cxcywh_to_xyxy
        cx, cy, w, h = bbox.split((1, 1, 1, 1), dim=-1)
        return torch.cat([cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h], dim=-1)

    ns = {"np": np, "torch": torch, "nx": nx, "LineString": LineString, "to_tensor": to_tensor}
    ns["bbox_cxcywh_to_xyxy"] = bbox_cxcywh_to_xyxy
    gt_fn = _functions(dataset_py, {"get_graph_gt"}, dict(ns))["get_graph_gt"]
    coder = _functions(coder_py, {"decode_single", "denormalize_2d_bbox", "denormalize_2d_pts"}, dict(ns))
    return evaluator.GraphEvaluator, metrics, gt_fn, coder["decode_single"]


def gt_graph(get_graph_gt, lanes: np.ndarray, edges: np.ndarray, crop: bool):
    """CGNet's GT graph of one frame (lanes (G, K, 2) float32, edges (E, 2))."""
    from shapely.geometry import LineString

    adj = np.zeros((len(lanes), len(lanes)))
    adj[edges[:, 0], edges[:, 1]] = 1
    max_x, max_y = PATCH if crop else (np.inf, np.inf)
    me = types.SimpleNamespace(instance_list=[LineString(p) for p in lanes], max_x=max_x, max_y=max_y, adj_matrix=adj)
    return get_graph_gt(me)


def pred_graph(decode_single, lanes: np.ndarray, edges: np.ndarray):
    """CGNet's predicted graph of one frame, built by its decoder from the lanes and the adjacency."""
    import torch

    p = len(lanes)
    sm = torch.zeros((p, p), dtype=torch.float32)
    sm[torch.as_tensor(edges[:, 0]), torch.as_tensor(edges[:, 1])] = 1.0
    me = types.SimpleNamespace(
        max_num=p,
        num_classes=1,
        pc_range=[0, 0, -2, 1, 1, 2],
        score_threshold=None,
        post_center_range=[-1e6] * 4 + [1e6] * 4,
        adj_threshold=0.9,
        vis_mode=False,
        simple_distance=0.2,
    )
    logits = torch.linspace(3.0, -3.0, p).reshape(p, 1)
    pts = torch.from_numpy(np.ascontiguousarray(lanes, dtype=np.float32))
    return decode_single(me, logits, torch.zeros((p, 4)), pts, sm)["graph"]


def crop_pred(lanes: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predictions clamped into the nuScenes patch; lanes left without length dropped, edges remapped."""
    lanes = lanes.copy()
    lanes[..., 0] = np.clip(lanes[..., 0], -PATCH[0], PATCH[0])
    lanes[..., 1] = np.clip(lanes[..., 1], -PATCH[1], PATCH[1])
    keep = np.linalg.norm(np.diff(lanes, axis=1), axis=-1).sum(axis=1) >= 1e-3
    new = np.cumsum(keep) - 1
    e = edges[keep[edges[:, 0]] & keep[edges[:, 1]]]
    return lanes[keep], new[e].reshape(-1, 2)


def evaluate(GraphEvaluator, metrics, g_gt, g_pred) -> tuple[np.ndarray, bool]:
    """CGNet's six values of one frame in `CGNET_NAMES` order, and whether topoMetric raised."""
    ev = GraphEvaluator(radius=5, interp_dist=2.5, prop_dist=80, gmode="direct")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            out = ev.evaluate_graph(g_gt, g_pred)
            return np.array([float(out[k]) for k in CGNET_NAMES]), False
        except ZeroDivisionError:
            # topoMetric with predicted but no GT nodes; the other metrics as evaluate_graph computes them
            mod = sys.modules["cgnet_topo_eval.topo_evaluator"]
            g_gt, g_pred = mod.assign_edge_lengths(g_gt), mod.assign_edge_lengths(g_pred)
            iou = metrics.calc_iou(g_gt, g_pred, area_size=ev.area_size, lane_width=ev.lane_width)
            sda = metrics.calc_sda(g_gt, g_pred)
            try:
                apls = metrics.calc_apls(mod.prepare_graph_apls(g_gt), mod.prepare_graph_apls(g_pred))
            except Exception:
                apls = 0
            nan = float("nan")
            return np.array([iou, sda, nan, nan, nan, apls], dtype=np.float64), True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cgnet", type=Path, required=True, help="CGNet checkout (or its topo_eval folder)")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--crop-frames", type=int, default=40)
    ap.add_argument("--out", type=Path, default=FIXTURE)
    args = ap.parse_args()
    GraphEvaluator, metrics, get_graph_gt, decode_single = load_cgnet(args.cgnet)
    rows = {k: [] for k in ("gl", "ge", "pl", "pe", "crop", "values", "geo_error")}
    t0 = time.time()
    jobs = [(f, False) for f in box_frames(SEED, args.frames)]
    jobs += [(f, True) for f in box_frames(SEED + 1, args.crop_frames)]
    for n, ((gl, gt, pl, pt), crop) in enumerate(jobs):
        g_lanes, p_lanes = gl[..., :2].astype(np.float32), pl[..., :2].astype(np.float32)
        g_edges, p_edges = np.argwhere(gt > 0.5), np.argwhere(pt > 0.5)
        p_edges = p_edges[p_edges[:, 0] != p_edges[:, 1]]
        if crop:
            p_lanes, p_edges = crop_pred(p_lanes, p_edges)
        if len(p_lanes) == 0:
            continue
        vals, err = evaluate(
            GraphEvaluator,
            metrics,
            gt_graph(get_graph_gt, g_lanes, g_edges, crop),
            pred_graph(decode_single, p_lanes, p_edges),
        )
        for k, v in zip(rows, (g_lanes, g_edges, p_lanes, p_edges, crop, vals, err), strict=True):
            rows[k].append(v)
        if n % 20 == 0:
            print(f"{n + 1}/{len(jobs)} frames, {time.time() - t0:.0f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        args.out,
        gt_lanes=np.concatenate(rows["gl"]),
        gt_lane_count=np.array([len(x) for x in rows["gl"]], np.int32),
        gt_edges=np.concatenate(rows["ge"]).astype(np.int16),
        gt_edge_count=np.array([len(x) for x in rows["ge"]], np.int32),
        pred_lanes=np.concatenate(rows["pl"]),
        pred_lane_count=np.array([len(x) for x in rows["pl"]], np.int32),
        pred_edges=np.concatenate(rows["pe"]).astype(np.int16),
        pred_edge_count=np.array([len(x) for x in rows["pe"]], np.int32),
        crop=np.array(rows["crop"]),
        values=np.stack(rows["values"]),
        geo_error=np.array(rows["geo_error"]),
    )
    print(f"wrote {args.out}: {len(rows['crop'])} frames in {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
