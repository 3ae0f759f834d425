"""Tokenizer round-trip report: how much geometry and topology survives LaneGraph -> tokens -> LaneGraph.

For each bin count it encodes every scene, decodes it again and reports, per lane: the endpoint
error (metres, max over both endpoints), the discrete Frechet distance between the decoded and the
original lane, the share of clipped control-point coordinates, the share of ground-truth edges the
endpoint rule recovers (and the spurious edges it adds), and sequence-length statistics.

    python -m topogpt.tools.tokenizer_report                      # built-in example graphs
    python -m topogpt.tools.tokenizer_report --shards data/carla/train --limit 2000
    python -m topogpt.tools.tokenizer_report --bins 64 128 --json report.json
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from topogpt.data.batches.dataset import LaneGraphDataset, prepared_scene_range
from topogpt.data.scene.bev import PAPER_BEV, BEVGrid
from topogpt.data.scene.geometry import evaluate_bezier, frechet_distance
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer


def round_trip_stats(graphs: Iterable[LaneGraph], tokenizer: LaneTokenizer) -> dict[str, float]:
    """Round-trip statistics of `tokenizer` over `graphs` (see the module docstring)."""
    endpoint, frechet, lengths = [], [], []
    clipped = coords = gt_edges = recovered = spurious = dropped = 0
    for g in graphs:
        info = tokenizer.encode_with_info(g)
        lengths.append(len(info.ids))
        dropped += info.dropped_lanes
        clipped += info.clipped_points
        m = len(info.order)
        coords += m * 8
        if m == 0:
            continue
        tokens, _ = tokenizer.parse(info.ids)
        dec = evaluate_bezier(tokenizer.tokens_to_control(tokens), g.num_points)  # (M, K, 2), sorted order
        orig = g.lanes[info.order].astype(np.float64)
        err = np.linalg.norm(dec[:, [0, -1]] - orig[:, [0, -1]], axis=-1).max(axis=1)
        endpoint.append(err)
        frechet.append(frechet_distance(dec, orig))
        # Edges: decoded topology in original lane indices vs the graph's own edges.
        pos = np.full(g.num_lanes, -1)
        pos[info.order] = np.arange(m)
        truth = {(a, b) for a, b in g.edges.tolist() if pos[a] >= 0 and pos[b] >= 0}
        found = {(int(info.order[a]), int(info.order[b])) for a, b in tokenizer.endpoint_edges(dec).tolist()}
        gt_edges += len(truth)
        recovered += len(truth & found)
        spurious += len(found - truth)
    ep = np.concatenate(endpoint) if endpoint else np.zeros(0)
    fr = np.concatenate(frechet) if frechet else np.zeros(0)
    ln = np.asarray(lengths, dtype=np.float64)
    return {
        "scenes": float(len(lengths)),
        "lanes": float(len(ep)),
        "endpoint_err_mean_m": float(ep.mean()) if len(ep) else float("nan"),
        "endpoint_err_max_m": float(ep.max()) if len(ep) else float("nan"),
        "frechet_mean_m": float(fr.mean()) if len(fr) else float("nan"),
        "frechet_p95_m": float(np.percentile(fr, 95)) if len(fr) else float("nan"),
        "clipped_share": clipped / coords if coords else 0.0,
        "edges_recovered_share": recovered / gt_edges if gt_edges else float("nan"),
        "spurious_edges_per_scene": spurious / max(len(lengths), 1),
        "lanes_dropped_over_cap": float(dropped),
        "seq_len_mean": float(ln.mean()) if len(ln) else 0.0,
        "seq_len_p95": float(np.percentile(ln, 95)) if len(ln) else 0.0,
        "seq_len_max": float(ln.max()) if len(ln) else 0.0,
    }


def tokenizer_report(
    graphs: Sequence[LaneGraph], bins: Sequence[int] = (32, 64, 128, 256), bev: BEVGrid = PAPER_BEV, **tokenizer_kwargs
) -> dict[int, dict[str, float]]:
    """`round_trip_stats` for each bin count (same bins on both axes) in the box of `bev`."""
    out = {}
    for n in tqdm(bins, desc="tokenizer report", leave=False, disable=not sys.stderr.isatty()):
        tok = LaneTokenizer(replace(bev, n_bins_x=n, n_bins_y=n), **tokenizer_kwargs)
        out[int(n)] = round_trip_stats(graphs, tok)
    return out


def format_report(report: dict[int, dict[str, float]]) -> str:
    """Markdown table, one row per bin count."""
    cols = [
        ("bins", None),
        ("endpoint mean/max (m)", ("endpoint_err_mean_m", "endpoint_err_max_m")),
        ("Frechet mean/p95 (m)", ("frechet_mean_m", "frechet_p95_m")),
        ("clipped ctrl %", ("clipped_share",)),
        ("edges recovered %", ("edges_recovered_share",)),
        ("spurious edges/scene", ("spurious_edges_per_scene",)),
        ("seq len mean/p95/max", ("seq_len_mean", "seq_len_p95", "seq_len_max")),
    ]
    lines = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for n, r in report.items():
        cells = [str(n)]
        for name, keys in cols[1:]:
            if name.endswith("%"):
                cells.append(f"{100 * r[keys[0]]:.2f}")
            elif name.startswith("seq"):
                cells.append("/".join(f"{r[k]:.0f}" for k in keys))
            else:
                cells.append("/".join(f"{r[k]:.3f}" for k in keys))
        lines.append("| " + " | ".join(cells) + " |")
    first = next(iter(report.values()), {})
    lines.append(f"\n{first.get('scenes', 0):.0f} scenes, {first.get('lanes', 0):.0f} lanes")
    return "\n".join(lines)


def _load_shards(path: str, limit: int | None) -> list[LaneGraph]:
    ds = LaneGraphDataset(path)
    n = len(ds) if limit is None else min(limit, len(ds))
    return [ds[i] for i in range(n)]


def main(argv: Sequence[str] | None = None) -> dict[int, dict[str, float]]:
    """Command-line entry point."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shards", help="a prepared shard directory (default: the built-in example graphs)")
    p.add_argument("--limit", type=int, default=None, help="at most this many scenes from --shards")
    p.add_argument("--bins", type=int, nargs="+", default=[32, 64, 128, 256])
    p.add_argument("--json", help="also write the numbers to this JSON file")
    p.add_argument("--x_range", type=float, nargs=2, help="BEV x range (default: the shards' prepared range)")
    p.add_argument("--y_range", type=float, nargs=2, help="BEV y range (default: the shards' prepared range)")
    args = p.parse_args(argv)
    x_range, y_range = PAPER_BEV.x_range, PAPER_BEV.y_range
    if args.shards:
        graphs = _load_shards(args.shards, args.limit)
        source = args.shards
        x_range, y_range = prepared_scene_range(Path(args.shards).parent) or (x_range, y_range)
    else:
        from topogpt.data.scene.examples import example_graphs

        graphs = example_graphs()
        source = "built-in example graphs"
    x_range, y_range = tuple(args.x_range or x_range), tuple(args.y_range or y_range)
    report = tokenizer_report(graphs, args.bins, BEVGrid(x_range, y_range))
    print(f"Tokenizer round trip on {source} (BEV x {list(x_range)} m, y {list(y_range)} m, K = 20)\n")
    print(format_report(report))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({str(k): v for k, v in report.items()}, f, indent=2)
    return report


if __name__ == "__main__":
    main()
