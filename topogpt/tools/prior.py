"""Probe a pre-trained geometry prior: reconstruct held-out scenes from full and degraded rasters, measure what
the prior adds to a reader of the raster, or sample.

    # Lane-level precision / recall of greedy reconstruction on the held-out split, for rasters with
    # 0 % and 50 % of the lanes removed (the removed lanes stay in the target):
    # (--data_dir: the checkpoint's own dataset unless given; a dataset cut at another BEV range is refused)
    python -m topogpt.tools.prior reconstruct --ckpt runs/.../last.ckpt --drop 0.0 0.5

    # The prior's value: recall of the lanes removed from the raster (50 % by default), the prior's against a
    # perfect reader of the raster with no prior, and their ratio:
    python -m topogpt.tools.prior evaluate --ckpt runs/.../last.ckpt

    # Sampled lane graphs (3 draws per scene and condition) as JSON + PNG for a full, a degraded (50 % removed)
    # and no condition, and 64 unconditional samples scored for plausibility against every scene of the split:
    python -m topogpt.tools.prior sample --ckpt runs/.../last.ckpt --limit 16 --num_samples 3 \\
        --temperature 1.0 --top_k 0 --seed 0 --num_unconditional 64 --out runs/samples

`reconstruct` also writes topology.png: the scenes with the most GT edges, each as its GT graph beside the
reconstruction from the full raster, with arrows at the edges and the GT connections the reconstruction breaks
(yellow crosses) or misses (blue circles), and prints where the GT edges are lost (`topogpt.metrics.connections`).

`reconstruct` reports the paper's lane-level metrics (M-P, M-R at 1 / 2 / 3 m, M-T: the GT edges whose two lanes
both match, found among the generated lanes' edges of the 0.5 m endpoint rule; `topogpt.metrics`), the
share of GT lanes still drawn in the raster, and the recall of the lanes the raster no longer shows
(scored against those lanes alone): above zero, and overall recall above the drawn share, means the
model completes the scene from its geometry prior rather than copying the raster.

The lane-level metrics need a generated lane to match a GT lane as a whole (same split at forks and
merges, same direction, Frechet within 1 / 2 / 3 m). `reconstruct` therefore also reports point coverage
(`topogpt.metrics.coverage`),
which ignores lane identity: the share of GT centreline points within 1.5 m of a generated lane
(`gt_points_covered`), the share of generated points within 1.5 m of a GT lane (`gen_points_on_gt`), and,
for a degraded raster, the share of the undrawn lanes' points covered by generated lanes
(`undrawn_points_covered`) next to the share already within 1.5 m of a drawn lane
(`undrawn_points_near_drawn`, what copying the raster would cover).

The lanes a scene's crop cuts at the BEV border on both ends (`border_share` of the GT lanes) are scored
apart from those with an end inside the box, at a fork, a merge or a dead end (`border_recall` /
`inner_recall`, M-R against each group alone): where a lane splits has to be read from where two drawn
lines part, and a right turn leaving a straight lane stays within one raster pixel of it for metres.

Each row also scores a perfect reader of its raster (`reader_recall`, `reader_precision`, `reader_topology`, its
M-T: the ceiling of the prior's): the lanes still
drawn, merged along the joints that no longer branch once the other lanes are gone (`merge_graph`: a lane
whose fork lost its other branch runs on through the fork) and put through the model's tokenizer. It is
what reading the raster alone can reach, with no prior: on the full raster the tokenizer's ceiling; on a
degraded one, well below the drawn share, because the drawn lanes are split where the GT splits them only
where the fork or merge is still drawn.

`evaluate` is `reconstruct` at the degraded rate(s) (`--drop`, default 0.5) read for one question: how many of the
lanes the raster no longer shows does the prior recover (`undrawn_recall`), against how many of them the perfect
reader finds (`reader_undrawn_recall`: its lanes scored against the removed lanes alone, which it matches only
where a drawn lane, or a merge of drawn lanes, coincides with a removed one), and the ratio (`prior_value`). The
whole-scene M-P / M-R of both stand beside it, so that recall bought with extra lanes shows.

`sample` draws from the prior with `--temperature` and `--top_k` (`topogpt.generate.select_tokens`; temperature 0
is greedy and every draw alike) from a torch.Generator seeded with `--seed`, `--num_samples` draws per scene and
condition (samples.json, one PNG per scene: a row per draw). With `--num_unconditional` N > 0 it also draws N
scenes from the null condition and scores them against every scene of the split (`topogpt.tools.plausibility`:
lanes per scene, lane length, curvature, forks and merges per scene, each by the 1-D Wasserstein distance; the
share of samples that decode into valid graphs), next to N real scenes through the tokenizer (what a perfect prior's
N draws would score); plausibility.json, plausibility.png (real vs sampled histograms), unconditional.json / .png.

Every checkpoint is read with `torch.load(weights_only=True)` (`topogpt.checkpoints.load_checkpoint`): a file
whose pickle would run code is refused with an error naming it.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from topogpt.checkpoints import as_buffer, load_checkpoint, read_checkpoint
from topogpt.data.batches.dataset import LaneGraphDataset
from topogpt.data.maps.merge import merge_graph
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.metrics.connections import edge_gaps, format_gaps
from topogpt.metrics.coverage import border_lanes, point_coverage, share_near
from topogpt.metrics.functional import lane_level_metrics
from topogpt.tools import plausibility
from topogpt.tools.prior_draws import (  # noqa: F401 (re-exported: the tool's API)
    degrade,
    draw,
    module_rasterizer,
    reconstruct,
    sampler,
    unconditional,
)
from topogpt.tools.prior_report import format_rows, format_value, prior_value
from topogpt.tools.prior_samples import plausibility_scores, sample, topology_picture

GAPS_NOTE = (
    "the GT edges whose two lanes are both matched (3 m), the share whose generated lanes connect (end within 0.5 m "
    "of start) and their end-to-start gap in bins of the grid (`topogpt.metrics.connections`)"
)


def load_prior(ckpt: str, device: str = "cpu"):
    """A `PretrainModule` from a checkpoint, in eval mode; a file that is not one gets a clear error.

    The file is read once, by `topogpt.checkpoints.read_checkpoint` (weights_only=True: a pickle that would run
    code is refused, naming the file and the global; upgraded in memory when it predates the BEV grid; checked to be
    a PretrainModule checkpoint) and handed to Lightning as those bytes with `weights_only=True` given (Lightning's
    default None is a full unpickling under TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1): what is built is what was checked,
    and the file is opened once.
    """
    from topogpt.lightning.pretrain import PretrainModule

    if not Path(ckpt).is_file():
        raise FileNotFoundError(f"prior: checkpoint not found: {ckpt}")
    buf = as_buffer(read_checkpoint(ckpt, kind="pretrain", where=f"prior: {ckpt}", mmap=False))
    return PretrainModule.load_from_checkpoint(buf, map_location=device, weights_only=True).eval()


def checkpoint_data_dir(ckpt: str, default: str = "data/carla") -> str:
    """The (first) data_dir of the DataModule a checkpoint was trained with, else `default`."""
    # mmap: only the hyper-parameters are read, not the weights `load_prior` has already loaded
    hp = load_checkpoint(ckpt).get("datamodule_hyper_parameters")  # weights_only, refusing code
    d = (hp or {}).get("data_dir", default)
    return d if isinstance(d, str) else (list(d) or [default])[0]


def prior_scenes(module, ckpt: str, data_dir: str | None, split: str, limit: int | None) -> tuple[str, list[LaneGraph]]:
    """(data_dir, non-empty scenes spread evenly over its split) for probing the prior `module` of `ckpt`.

    `data_dir` None: the one the checkpoint was trained on. A dataset cut at another BEV box than the prior's
    is refused (`topogpt.data.batches.dataset.check_scene_range`).
    """
    data_dir = data_dir or checkpoint_data_dir(ckpt)
    # evenly spread over the split, not one stretch of road
    return data_dir, spread([g for g in load_scenes(data_dir, split, None, module.bev) if g.num_lanes], limit)


def load_scenes(data_dir: str, split: str, limit: int | None, bev=None) -> list[LaneGraph]:
    """The first `limit` scenes of a prepared split (a fixed, unshuffled subset), checked against `bev`'s box."""
    ds = LaneGraphDataset(Path(data_dir) / split, bev=bev, drop_last=False)
    n = len(ds) if limit is None else min(limit, len(ds))
    return [ds[i] for i in range(n)]


def spread(items: Sequence[Any], limit: int | None) -> list[Any]:
    """At most `limit` items, evenly spaced over the sequence (all of them when limit is None or larger)."""
    if limit is None or len(items) <= limit:
        return list(items)
    return [items[i] for i in np.linspace(0, len(items) - 1, limit).round().astype(int)]


def set_decode_constraints(
    module, order_tol: float | None, distinct_radius: int | None, snap_radius: int | None = None
) -> None:
    """Override a prior's decode constraints (None keeps the checkpoint's setting, negative turns one off)."""
    from topogpt.generate import LaneConstraints

    def pick(value, given):
        return value if given is None else (None if given < 0 else given)

    c = module.decode_constraints
    module.decode_constraints = LaneConstraints(
        module.tokenizer, pick(c.order_tol, order_tol), pick(c.distinct_radius, distinct_radius),
        pick(c.snap_radius, snap_radius),
    )  # fmt: skip


def reconstruction_scores(
    module, graphs: Sequence[LaneGraph], drops: Sequence[float], seed: int = 0
) -> list[dict[str, float]]:
    """Reconstruction metrics for each raster drop rate (see the module docstring).

    The greedy output is scored as the set it is, score-free (every generated lane counts, docs/metrics.md): the
    lanes carry confidences, and the scored mode would report each GT set (all, undrawn, border, inner) at its
    own best-F1 confidence cut-off instead.
    """

    def score(preds: Sequence[LaneGraph], gts: Sequence[LaneGraph]) -> dict[str, Any]:
        return lane_level_metrics(preds, gts, scored=False)

    rows = []
    tok = module.tokenizer
    on_border = [border_lanes(g, module.bev) for g in graphs]
    border = [g.subset(b) for g, b in zip(graphs, on_border, strict=True)]
    inner = [g.subset(~b) for g, b in zip(graphs, on_border, strict=True)]
    n_gt = max(1, sum(g.num_lanes for g in graphs))
    border_share = sum(b.num_lanes for b in border) / n_gt
    for drop in drops:
        keeps = degrade(graphs, drop, seed)
        preds = []
        for s in tqdm(range(0, len(graphs), 32), desc=f"drop {drop:.0%}", leave=False, disable=not sys.stderr.isatty()):
            preds += reconstruct(module, graphs[s : s + 32], keeps[s : s + 32])
        m = score(preds, list(graphs))
        drawn = [g.subset(k) for g, k in zip(graphs, keeps, strict=False)]
        read = [tok.decode(tok.encode(merge_graph(d)), strict=False) for d in drawn]
        reader = score(read, list(graphs))
        removed = [g.subset(~k) for g, k in zip(graphs, keeps, strict=False)]
        n_removed = sum(r.num_lanes for r in removed)
        covered, on_gt = point_coverage(preds, graphs)
        row = {
            "drop": float(drop),
            "drawn_share": 1.0 - n_removed / n_gt,
            "gen_lanes_per_scene": sum(p.num_lanes for p in preds) / max(1, len(preds)),
            "gt_points_covered": covered,
            "gen_points_on_gt": on_gt,
            **{k: float(v) for k, v in m.items() if isinstance(v, (int, float, np.floating)) or torch.is_tensor(v)},
            "border_share": border_share,
            "border_recall": float(score(preds, border)["M-R"]),
            "inner_recall": float(score(preds, inner)["M-R"]),
            "reader_precision": float(reader["M-P"]),
            "reader_recall": float(reader["M-R"]),
            "reader_topology": float(reader["M-T"]),
            "edge_gaps": edge_gaps(preds, graphs, module.bev.bin_size, tok.endpoint_eps),
            "reader_edge_gaps": edge_gaps(read, graphs, module.bev.bin_size, tok.endpoint_eps),
        }
        if n_removed:
            mr = score(preds, removed)
            row["undrawn_recall"] = float(mr["M-R"])
            row["reader_undrawn_recall"] = float(score(read, removed)["M-R"])
            row["undrawn_R@2.0"] = float(mr["R@2.0"])
            row["undrawn_points_covered"] = share_near(removed, preds)
            row["undrawn_points_near_drawn"] = share_near(removed, drawn)
        rows.append(row)
    return rows


def parser() -> argparse.ArgumentParser:
    """The command line of `python -m topogpt.tools.prior`."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["reconstruct", "evaluate", "sample"])
    p.add_argument("--ckpt", required=True, help="a PretrainModule checkpoint")
    p.add_argument(
        "--data_dir", default=None, help="a prepared dataset; default: the one the checkpoint was trained on"
    )
    p.add_argument("--split", default="validation")
    p.add_argument("--limit", type=int, default=200, help="scenes, evenly spaced over the split")
    p.add_argument(
        "--drop",
        type=float,
        nargs="+",
        default=None,
        help="raster lane drop rates; default: 0.0 0.5 (reconstruct), 0.5 (evaluate; sample uses the last)",
    )
    p.add_argument("--seed", type=int, default=0, help="degradation masks and the sampling RNG")
    p.add_argument(
        "--temperature", type=float, default=1.0, help="sample: logits / temperature are sampled; 0 = greedy"
    )
    p.add_argument("--top_k", type=int, default=None, help="sample: keep the k most likely allowed ids; 0 = all")
    p.add_argument("--num_samples", type=int, default=1, help="sample: draws per scene and condition")
    p.add_argument(
        "--num_unconditional",
        type=int,
        default=64,
        help="sample: unconditional samples scored for plausibility against every scene of the split; 0 = none",
    )
    p.add_argument(
        "--order_tol",
        type=float,
        default=None,
        help="decode constraint (LaneConstraints): endpoints right of the previous lane's xmin minus this many "
        "metres; negative = off; default: the checkpoint's decode_order_tol",
    )
    p.add_argument(
        "--distinct_radius",
        type=int,
        default=None,
        help="decode constraint: no lane repeats an earlier one's start and end within this many bins; "
        "negative = off; default: the checkpoint's decode_distinct_radius",
    )
    p.add_argument(
        "--snap_radius",
        type=int,
        default=None,
        help="decoding: a lane's start or end within this many bins of an endpoint already emitted is snapped onto "
        "it; negative = off; default: the checkpoint's decode_snap_radius",
    )
    p.add_argument("--out", default="runs/prior", help="output folder")
    return p


def main(argv: Sequence[str] | None = None) -> Any:
    """Command-line entry point."""
    args = parser().parse_args(argv)
    drops = args.drop or ([0.5] if args.command == "evaluate" else [0.0, 0.5])
    top_k = args.top_k or None
    torch.manual_seed(args.seed)
    module = load_prior(args.ckpt)
    set_decode_constraints(module, args.order_tol, args.distinct_radius, args.snap_radius)
    args.data_dir = args.data_dir or checkpoint_data_dir(args.ckpt)
    real = load_scenes(args.data_dir, args.split, None, module.bev)
    scenes = spread([g for g in real if g.num_lanes], args.limit)  # evenly spread, not one stretch of road
    out = Path(args.out)
    c = module.decode_constraints
    where = (
        f"{len(scenes)} scenes of {args.data_dir}/{args.split} ({args.ckpt}; "
        f"decode constraints: order_tol {c.order_tol}, distinct_radius {c.distinct_radius}, "
        f"snap_radius {c.snap_radius})"
    )
    if args.command in ("reconstruct", "evaluate"):
        rows = reconstruction_scores(module, scenes, drops, args.seed)
        out.mkdir(parents=True, exist_ok=True)
        if args.command == "reconstruct":
            print(f"wrote {topology_picture(module, scenes, out / 'topology.png')}")
            print(f"Greedy reconstruction of {where}\n")
            print(format_rows(rows))
            print(f"\nWhere edges are lost: {GAPS_NOTE}\n")
            print(
                format_gaps(
                    [
                        (f"{who}, {100 * r['drop']:.0f} % removed", r[key])
                        for r in rows
                        for who, key in (("prior", "edge_gaps"), ("perfect reader", "reader_edge_gaps"))
                    ]
                )
            )
            (out / "reconstruct.json").write_text(json.dumps(rows, indent=2))
            return rows
        value = prior_value(rows)
        if not value:
            raise ValueError(f"prior evaluate: no lanes removed at --drop {drops}; give a rate above 0")
        print(f"The prior's value: recall of the lanes removed from the raster, greedy, {where}\n")
        print(format_value(value))
        (out / "evaluate.json").write_text(json.dumps({"value": value, "rows": rows}, indent=2))
        return value
    path = sample(module, scenes, out, drops[-1], args.seed, args.num_samples, args.temperature, top_k)
    print(f"wrote {path} and {len(scenes)} PNGs to {out}")
    if args.num_unconditional <= 0:
        return path
    scores = plausibility_scores(module, real, out, args.num_unconditional, args.seed, args.temperature, top_k)
    print(
        f"\nPlausibility of {args.num_unconditional} unconditional samples (temperature {args.temperature}, "
        f"top_k {top_k}, seed {args.seed}) against the {len(real)} scenes of {args.data_dir}/{args.split}; "
        f"W1: 1-D Wasserstein distance; reference: {min(args.num_unconditional, len(real))} real scenes through "
        "the tokenizer\n"
    )
    print(plausibility.format_table(scores))
    print(f"wrote {out / 'plausibility.png'}, {out / 'plausibility.json'}, {out / 'unconditional.json'}")
    return path


if __name__ == "__main__":
    main()
