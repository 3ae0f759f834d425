"""Where lane topology is lost: the gap between the generated endpoints of GT-connected lanes.

M-T counts a GT edge i -> j only when both lanes are matched and the generated lanes matched to them are connected,
i.e. the first one's end lies within the endpoint rule's 0.5 m of the second one's start
(`LaneTokenizer.endpoint_edges`).
`edge_gaps` splits the GT edges of a set of frames along that chain: the share whose two lanes were both matched
(at the lane-level metrics' loosest threshold, 3 m Frechet, so that the most edges are looked at), and of those the
share connected, with the distribution of their end-to-start gap in bins of the tokenizer's grid (Chebyshev:
max(|dx| / bin x, |dy| / bin y), rounded; 0 is the same cell, which decodes to the same point). Copying an earlier
endpoint's token gives a gap of 0; a gap of 1 bin along y (0.5 m on the main job's grid) still connects, along x
(0.8 m) it does not.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.functional.lane_matching import graph_frame_records

#: Upper edges (bins, inclusive) of the gap buckets: 0, 1, 2, 3-4, 5-8, over 8.
GAP_EDGES = (0, 1, 2, 4, 8)
GAP_BUCKETS = ("0", "1", "2", "3-4", "5-8", ">8")


def edge_status(
    pred: LaneGraph, gt: LaneGraph, eps: float = 0.5, record=None, threshold: float = 3.0
) -> tuple[np.ndarray, np.ndarray]:
    """Each GT edge of a frame against the generated graph.

    Args:
        pred, gt: the generated and the GT graph of one frame.
        eps: the endpoint rule, metres.
        record: the frame's `LaneFrameRecord` at the one threshold (computed when None).
        threshold: Frechet threshold of the matching, metres.

    Returns:
        (E,) int8 status per GT edge: 0 connected (both lanes matched, generated gap within `eps`), 1 broken (both
        matched, gap beyond it), 2 missed (a lane unmatched); and (E, 2, 2) float64 the generated end of the
        predecessor's match and start of the successor's (NaN where missed).
    """
    e = np.asarray(gt.edges, np.int64).reshape(-1, 2)
    status = np.full(len(e), 2, np.int8)
    ends = np.full((len(e), 2, 2), np.nan)
    if not len(e) or not pred.num_lanes:
        return status, ends
    rec = record if record is not None else graph_frame_records([pred], [gt], (threshold,))[0]
    of_gt = np.full(gt.num_lanes, -1, np.int64)  # the prediction matched to each GT lane
    hit = np.flatnonzero(rec.match[0] >= 0)
    of_gt[rec.match[0, hit]] = hit
    a, b = of_gt[e[:, 0]], of_gt[e[:, 1]]
    both = (a >= 0) & (b >= 0)
    ends[both, 0], ends[both, 1] = pred.lanes[a[both], -1, :2], pred.lanes[b[both], 0, :2]
    gap = np.hypot(*(ends[both, 1] - ends[both, 0]).T)
    status[both] = np.where(gap <= eps, 0, 1)
    return status, ends


def edge_gaps(
    preds: Sequence[LaneGraph],
    gts: Sequence[LaneGraph],
    bin_size: Sequence[float],
    eps: float = 0.5,
    threshold: float = 3.0,
) -> dict[str, float]:
    """The GT edges' chain to M-T over frames (see the module docstring).

    Args:
        preds: generated LaneGraphs, one per frame.
        gts: GT LaneGraphs.
        bin_size: (x, y) metres of a grid cell (`BEVGrid.bin_size`).
        eps: the endpoint rule, metres.
        threshold: Frechet threshold of the matching, metres.

    Returns:
        `gt_edges` (count), `edges_matched` (share of GT edges with both lanes matched), `edges_connected` (share of
        those whose generated gap is within `eps`), `gap_median_m`, and `gap_<bucket>` for `GAP_BUCKETS` (shares of
        the matched edges; NaN shares where no edge is matched).
    """
    if len(preds) != len(gts):
        raise ValueError(f"edge_gaps: {len(preds)} predictions for {len(gts)} targets")
    records = graph_frame_records(preds, gts, (threshold,))
    gaps, n_edges = [], 0
    for pred, gt, rec in zip(preds, gts, records, strict=True):
        status, ends = edge_status(pred, gt, eps, rec)
        n_edges += len(status)
        gaps.append(ends[status < 2, 1] - ends[status < 2, 0])  # (E', 2) start(j) - end(i)
    d = np.concatenate(gaps) if gaps else np.zeros((0, 2))
    metres = np.hypot(d[:, 0], d[:, 1])
    bins = np.rint(np.abs(d) / np.asarray(bin_size, np.float64)).max(axis=1) if len(d) else np.zeros(0)
    bucket = np.searchsorted(np.asarray(GAP_EDGES), bins, side="left")  # 0..len(GAP_EDGES)
    counts = np.bincount(bucket.astype(np.int64), minlength=len(GAP_BUCKETS))
    n = len(d)
    out = {
        "gt_edges": float(n_edges),
        "edges_matched": n / n_edges if n_edges else float("nan"),
        "edges_connected": float((metres <= eps).mean()) if n else float("nan"),
        "gap_median_m": float(np.median(metres)) if n else float("nan"),
    }
    out.update({f"gap_{k}": (c / n if n else float("nan")) for k, c in zip(GAP_BUCKETS, counts, strict=True)})
    return out


def format_gaps(rows: Sequence[tuple[str, dict[str, float]]]) -> str:
    """Markdown table of labelled `edge_gaps` results, x100."""
    head = (
        "| lanes | GT edges | both lanes matched % | of those connected (<= 0.5 m) % | median gap m | "
        + " | ".join(f"gap {k} bins %" for k in GAP_BUCKETS)
        + " |"
    )
    lines = [head, "|" + "---|" * (5 + len(GAP_BUCKETS))]
    for label, g in rows:
        cells = [f"{100 * g[f'gap_{k}']:.1f}" for k in GAP_BUCKETS]
        lines.append(
            f"| {label} | {g['gt_edges']:.0f} | {100 * g['edges_matched']:.1f} | {100 * g['edges_connected']:.1f} | "
            f"{g['gap_median_m']:.2f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)
