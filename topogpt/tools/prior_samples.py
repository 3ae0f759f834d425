"""What `python -m topogpt.tools.prior` writes besides its tables: the sampled graphs (JSON and pictures), the
plausibility of unconditional samples, and the topology picture of a reconstruction.

    from topogpt.tools import prior, prior_samples
    module = prior.load_prior("runs/.../last.ckpt")
    prior_samples.sample(module, scenes, Path("runs/samples"), temperature=1.0)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.tools import plausibility
from topogpt.tools.curves import write_panels
from topogpt.tools.prior_draws import degrade, draw, reconstruct, sampler, unconditional
from topogpt.viz import draw_lane_graph, draw_topology


def topology_picture(module, graphs: Sequence[LaneGraph], path: Path, count: int = 8) -> Path:
    """The `count` scenes with the most GT edges, two a row, each as [its GT graph (light grey) | the greedy
    reconstruction from the full raster (red) over the GT (`topogpt.viz.draw_topology`: arrows at the edges, broken
    and missed GT connections marked)]; written to `path` (PNG)."""
    pick = sorted(range(len(graphs)), key=lambda i: -len(graphs[i].edges))[:count]
    chosen = [graphs[i] for i in pick]
    preds = reconstruct(module, chosen, [np.ones(g.num_lanes, bool) for g in chosen])
    pics = [(draw_topology(g, None, module.bev, color=(200, 200, 200)), draw_topology(p, g, module.bev))
            for g, p in zip(chosen, preds, strict=True)]  # fmt: skip
    tiles = [np.pad(x, ((2, 2), (2, 2), (0, 0)), constant_values=255) for pair in pics for x in pair]
    return write_panels(tiles, path, 4, "prior reconstruct")


def graph_to_json(g: LaneGraph) -> dict[str, Any]:
    """A LaneGraph as plain JSON (ego frame, metres)."""
    out: dict[str, Any] = {"name": g.name, "lanes": np.round(g.lanes, 3).tolist(), "edges": g.edges.tolist()}
    if g.scores is not None:
        out["confidence"] = np.round(g.scores, 4).tolist()
    return out


def sample(
    module,
    graphs: Sequence[LaneGraph],
    out: Path,
    drop: float = 0.5,
    seed: int = 0,
    num_samples: int = 1,
    temperature: float = 1.0,
    top_k: int | None = None,
) -> Path:
    """Write GT and `num_samples` generated draws per scene for the full / degraded / null conditions as JSON
    (samples.json: per scene, each condition's `draws`) and one PNG per scene (a row per draw, a column per
    condition). Sampled with `temperature` and `top_k` from the RNG seeded with `seed` (temperature 0: greedy,
    every draw alike); the degraded rasters are `degrade(graphs, drop, seed)`."""
    out.mkdir(parents=True, exist_ok=True)
    keeps = degrade(graphs, drop, seed)
    rng = sampler(module, seed)
    settings = (temperature, top_k, rng)
    full = draw(module, graphs, [np.ones(g.num_lanes, bool) for g in graphs], num_samples, False, *settings, "full")
    part = draw(module, graphs, keeps, num_samples, False, *settings, f"{drop:.0%} removed")
    none = draw(module, graphs, [np.zeros(g.num_lanes, bool) for g in graphs], num_samples, True, *settings, "null")
    records = []
    bev = module.bev
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i, g in enumerate(graphs):
        rows = []
        for d in range(num_samples):
            panels = []
            for title, cond, pred in (
                ("full condition", g, full[i][d]),
                (f"{drop:.0%} of lanes removed", g.subset(keeps[i]), part[i][d]),
                ("no condition", None, none[i][d]),
            ):
                img = draw_lane_graph(g, bev, (90, 90, 90))
                if cond is not None:
                    img = draw_lane_graph(cond, bev, (0, 160, 255), canvas=img)
                img = draw_lane_graph(pred, bev, (255, 80, 80), canvas=img)
                label = title if d == 0 else f"draw {d + 1}"
                cv2.putText(img, label, (4, 12), font, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
                panels.append(img)
            sep = np.full((bev.raster_size[0], 2, 3), 255, np.uint8)
            rows.append(np.concatenate([panels[0], sep, panels[1], sep, panels[2]], 1))
        gap = np.full((2, rows[0].shape[1], 3), 255, np.uint8)
        picture = np.concatenate([x for r in rows for x in (r, gap)][:-1], 0)
        cv2.imwrite(str(out / f"scene_{i:03d}.png"), picture[..., ::-1])
        records.append(
            {
                "scene": g.name,
                "ground_truth": graph_to_json(g),
                "full": {"draws": [graph_to_json(x) for x in full[i]]},
                f"degraded_{int(round(100 * drop))}": {
                    "drawn_lanes": np.flatnonzero(keeps[i]).tolist(),
                    "draws": [graph_to_json(x) for x in part[i]],
                },
                "none": {"draws": [graph_to_json(x) for x in none[i]]},
            }
        )
    path = out / "samples.json"
    path.write_text(json.dumps(records))
    return path


def plausibility_scores(
    module,
    real: Sequence[LaneGraph],
    out: Path,
    num: int = 64,
    seed: int = 0,
    temperature: float = 1.0,
    top_k: int | None = None,
) -> dict[str, Any]:
    """Score `num` unconditional samples against the `real` scenes (`topogpt.tools.plausibility`) and write
    plausibility.json (the scores), plausibility.png (real vs sampled histograms), unconditional.json (the
    samples) and unconditional.png (the first 16).

    The reference column: `num` real scenes (drawn with `seed`) through the tokenizer, what a perfect prior's
    `num` draws would score (the tokenizer's quantisation and Bezier fit, and the noise of `num` draws).
    """
    out.mkdir(parents=True, exist_ok=True)
    samples = unconditional(module, num, temperature, top_k, sampler(module, seed))
    tok = module.tokenizer
    pick = np.random.default_rng(seed).choice(len(real), size=min(num, len(real)), replace=False)
    reference = [tok.decode(tok.encode(real[i]), strict=False) for i in sorted(pick)]
    scores = plausibility.plausibility(samples, real, reference)
    scores["settings"] = {"temperature": temperature, "top_k": top_k, "seed": seed}
    (out / "plausibility.json").write_text(json.dumps(scores, indent=2))
    stats = plausibility.scene_statistics(samples), plausibility.scene_statistics(real)
    plausibility.plot_histograms(*stats, scores, out / "plausibility.png")
    (out / "unconditional.json").write_text(json.dumps([graph_to_json(g) for g in samples]))
    tiles = []
    for i, g in enumerate(samples[:16]):
        img = draw_lane_graph(g, module.bev, (255, 80, 80))
        cv2.putText(img, f"sample {i}", (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(np.pad(img, ((1, 1), (1, 1), (0, 0)), constant_values=255))
    write_panels(tiles, out / "unconditional.png", 4, "prior sample")
    return scores
