"""Import the OpenLane-V2 devkit (openlanev2==2.1.0) as the lane-level oracle, or say why not.

Its `centerline.evaluation.f_score` imports `ortools.graph.pywrapgraph`, which current ortools no
longer ships; the lane-level functions never use it, so a stand-in module takes its name.

`devkit_pinned()` gives the same evaluation module with two numeric details pinned, so that the
comparison can be exact: float32 promoted to float64 (the devkit keeps tp/fp and per-vertex APs in
float32) and a stable `argsort` (its default quicksort orders ties machine-dependently, SIMD on x86;
docs/metrics.md fixes ties by ascending index).
"""

from __future__ import annotations

import importlib
import sys
import types

import numpy as np


def _install_pywrapgraph_stub() -> None:
    try:
        importlib.import_module("ortools.graph.pywrapgraph")
        return
    except ImportError:
        pass
    try:
        import ortools.graph  # noqa: F401
    except ImportError:
        return
    stub = types.ModuleType("ortools.graph.pywrapgraph")
    stub.__doc__ = "stand-in: SimpleMinCostFlow is only used by the F-score, which these tests do not run"
    sys.modules["ortools.graph.pywrapgraph"] = stub


def load_devkit():
    """(evaluation module, None) or (None, reason)."""
    _install_pywrapgraph_stub()
    try:
        ev = importlib.import_module("openlanev2.centerline.evaluation.evaluate")
        dist = importlib.import_module("openlanev2.centerline.evaluation.distance")
    except Exception as e:  # noqa: BLE001 - any import failure means "no oracle here"
        return (
            None,
            f"OpenLane-V2 devkit not importable ({type(e).__name__}: {e}); pip install -r requirements/devkit.txt",
        )
    ev.distance_module = dist
    return ev, None


class _PinnedNumpy(types.ModuleType):
    """numpy with a stable argsort and (optionally) float32 -> float64; finfo(float32) kept for eps."""

    def __init__(self, float64: bool) -> None:
        super().__init__("numpy_pinned_proxy")
        self.float32 = np.float64 if float64 else np.float32

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def argsort(a, *args, **kwargs):
        kwargs.pop("kind", None)
        return np.argsort(a, *args, kind="stable", **kwargs)

    @staticmethod
    def finfo(_dtype):
        return np.finfo(np.float32)


def devkit_pinned(float64: bool = True):
    """A second copy of the devkit's evaluate module running on `_PinnedNumpy` (or None)."""
    ev, _ = load_devkit()
    if ev is None:
        return None
    spec = importlib.util.find_spec("openlanev2.centerline.evaluation.evaluate")
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "openlanev2.centerline.evaluation"
    spec.loader.exec_module(mod)
    mod.np = _PinnedNumpy(float64)
    mod.distance_module = ev.distance_module
    return mod


def devkit_frames(gt_pts, gt_topo, pred_pts, pred_topo, pred_conf):
    """Per-frame lists -> the devkit's (gts, preds) annotation dicts keyed by frame token."""
    gts, preds = {}, {}
    for i, (gp, gtp, pp, ptp, pc) in enumerate(zip(gt_pts, gt_topo, pred_pts, pred_topo, pred_conf, strict=False)):
        token = f"f{i:05d}"
        gts[token] = {
            "lane_centerline": [{"points": p} for p in gp],
            "traffic_element": [],
            "topology_lclc": np.asarray(gtp, dtype=np.float32),
        }
        preds[token] = {
            "lane_centerline": [{"points": p, "confidence": float(c)} for p, c in zip(pp, pc, strict=False)],
            "traffic_element": [],
            "topology_lclc": np.asarray(ptp, dtype=np.float32),
        }
    return gts, preds


def devkit_lane_metrics(ev, gts, preds, thresholds=(1.0, 2.0, 3.0)):
    """The devkit's lane pipeline: distance matrices, `_tpfp` per frame, DET_l, TOP_ll.

    Returns:
        dict with per-threshold tp counts, #pred, #gt, DET_l and TOP_ll as the devkit computes them.
    """
    dist = ev.distance_module
    matrices = {}
    for token in gts:
        g = [x["points"] for x in gts[token]["lane_centerline"]]
        p = [x["points"] for x in preds[token]["lane_centerline"]]
        mask = dist.pairwise(g, p, dist.chamfer_distance, relax=True) < thresholds[-1]
        matrices[token] = dist.pairwise(g, p, dist.frechet_distance, mask=mask, relax=True)
    ap = ev._mAP_over_threshold(
        gts=gts,
        preds=preds,
        distance_matrixs=matrices,
        distance_thresholds=list(thresholds),
        object_type="lane_centerline",
        filter=lambda _: True,
        inject=True,
    )
    tp = {}
    for t in thresholds:
        tp[t] = sum(
            int(np.sum(~np.isnan(np.asarray(preds[k][f"lane_centerline_{t}_idx_match_gt"], dtype=float)))) for k in gts
        )
    top = ev._mAP_topology_lclc(gts, preds, list(thresholds))
    n_pred = sum(len(preds[k]["lane_centerline"]) for k in gts)
    n_gt = sum(len(gts[k]["lane_centerline"]) for k in gts)
    matches = {
        t: [np.asarray(preds[k][f"lane_centerline_{t}_idx_match_gt"], dtype=float) for k in gts] for t in thresholds
    }
    return {
        "tp": tp,
        "n_pred": n_pred,
        "n_gt": n_gt,
        "DET_l": float(np.mean(ap)),
        "TOP_ll": float(top),
        "matches": matches,
    }
