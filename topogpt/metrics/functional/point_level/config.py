"""Parameters of the point-level metrics: `PointLevelConfig` (every threshold, window and reference
quirk, any field settable by name; the BEV box is a `topogpt.data.scene.bev.BEVGrid`), the named
`PRESETS` ("openlanev2": our defaults on the paper's BEV box `PAPER_BEV`; "cgnet_reference": CGNet's
evaluator code, which clamps no point; "cgnet_nuscenes": the same after the crop of CGNet's nuScenes
data pipeline, lane points clamped into its 30 m x 60 m patch) and `resolve_config`, which picks a
preset and replaces fields. Definitions: docs/metrics.md, "Point level".
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from topogpt.data.scene.bev import PAPER_BEV, BEVGrid


@dataclass(frozen=True)
class PointLevelConfig:
    """Parameters of the point-level metrics; presets in `PRESETS`, any field settable by name.

    Attributes:
        bev: the BEV box (`BEVGrid`, or its fields as a dict; its x_range / y_range, metres): the G-IoU
            raster (`iou_image` None), the default GEO window, and the clamp.
        clamp: clamp every lane point into the BEV box before scoring (CGNet's evaluator clamps
            nothing; its nuScenes pipeline clamps GT points into the patch, preset "cgnet_nuscenes").
        iou_resolution: metres per pixel of the G-IoU raster.
        iou_width: line thickness, pixels (cv2.line, LINE_8).
        iou_image: (rows, cols) of the raster; None: the whole BEV box.
        iou_shift: shift coordinates so the BEV box starts at pixel 0 (False: CGNet's raw int(x), int(y)).
        sda_threshold: SDA match distance, metres.
        geo_window_x: GEO/TOPO window x range [lo, hi), metres; None: the BEV box.
        geo_window_y: GEO/TOPO window y range.
        interp_dist: GEO/TOPO edge interpolation step, metres.
        match_radius: GEO/TOPO node match radius (strict), metres.
        prop_dist: TOPO sub-graph depth, metres.
        topo_every: TOPO grows sub-graphs at every n-th accepted pair (0th, n-th, ...).
        directed: GEO/TOPO directed mode (one-way adjacency).
        apls_snap: APLS snapping distance node -> nearest edge, metres.
        apls_reuse: APLS reuses an edge endpoint within this distance of the projection, metres.
        apls_min_length: APLS path length below which a node pair is ignored, metres.
        sequential_junctions: CGNet's sequential endpoint averaging of predictions, which can lose
            an edge into a lane with two predecessors (reference quirk); False: average each junction.
        topo_nan_without_match: CGNet gives TOPO NaN (dropped from the mean) for a frame with
            predicted nodes but no match (reference quirk); False: 0.
        cgnet_graphs: build the point graphs as CGNet's `get_graph_gt` and decoder do: CGNet's GT
            edge repair (flip a lane only when both coordinates of end(i) and start(j) differ, add no
            edge), self-loops of merged equal points kept, edges in (source, target) node order as
            networkx lists an adjacency matrix, and float32 where CGNet's tensors are float32
            (sequential junction averages, GEO / TOPO decimetre keys int(10 x), SDA distances).
        geo_zero_without_pred: CGNet's `topoMetric` returns 0 for G-F1, T-F1 and JT-F1 when no
            predicted node lies in the window, with or without GT nodes; False: NaN without GT nodes.
        apls_unsnapped_all_pairs: CGNet's APLS charges a GT (pred) node that did not snap into the
            other graph 1 for every node reachable from it, however short the path (its `CASE 1`);
            False: only paths of at least `apls_min_length`, like every other pair.
        apls_renaming: CGNet's APLS inserts the points one by one (`insert_point_into_G` with
            `allow_renaming=True`): a projection strictly inside an edge splits it, one exactly at an
            edge's end (or at an earlier point's projection) renames that node, so of the points
            landing on one node only the last keeps it and the others count as unsnapped; no
            `apls_reuse` and no nearest-node rule. False: every point within `apls_reuse` of a node
            takes that node.
    """

    bev: BEVGrid = PAPER_BEV
    clamp: bool = True
    iou_resolution: float = 1.0
    iou_width: int = 1
    iou_image: tuple[int, int] | None = None
    iou_shift: bool = True
    sda_threshold: float = 1.0
    geo_window_x: tuple[float, float] | None = None
    geo_window_y: tuple[float, float] | None = None
    interp_dist: float = 0.25
    match_radius: float = 0.5
    prop_dist: float = 8.0
    topo_every: int = 10
    directed: bool = True
    apls_snap: float = 0.5
    apls_reuse: float = 0.05
    apls_min_length: float = 5.0
    sequential_junctions: bool = False
    topo_nan_without_match: bool = False
    cgnet_graphs: bool = False
    geo_zero_without_pred: bool = False
    apls_unsnapped_all_pairs: bool = False
    apls_renaming: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "bev", BEVGrid.coerce(self.bev))  # frozen; BEVGrid checks lo < hi
        for name in ("iou_resolution", "interp_dist", "match_radius", "prop_dist", "sda_threshold", "apls_snap"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PointLevelConfig: {name} must be > 0, got {getattr(self, name)}")
        if self.iou_width < 1 or self.topo_every < 1:
            raise ValueError("PointLevelConfig: iou_width and topo_every must be >= 1")


#: CGNet's evaluator (`GraphEvaluator(radius=5, interp_dist=2.5, prop_dist=80, gmode='direct')` on
#: the graphs of its `get_graph_gt` and decoder): no clamp, image 30 x 60 px without offset, GEO window
#: x in [-15, 15), y in [-30, 30) m, its quirks. Checked per frame against CGNet's code:
#: tests/unit/metrics/test_point_level_cgnet.py.
_CGNET = PointLevelConfig(
    bev=BEVGrid(x_range=(-15.0, 15.0), y_range=(-30.0, 30.0)),
    clamp=False,
    iou_image=(30, 60),
    iou_shift=False,
    geo_window_x=(-15.0, 15.0),
    geo_window_y=(-30.0, 30.0),
    sequential_junctions=True,
    topo_nan_without_match=True,
    cgnet_graphs=True,
    geo_zero_without_pred=True,
    apls_unsnapped_all_pairs=True,
    apls_renaming=True,
)

PRESETS: dict[str, PointLevelConfig] = {
    # docs/metrics.md defaults for the OpenLane-V2 BEV range (lane points clamped into the box).
    "openlanev2": PointLevelConfig(),
    "cgnet_reference": _CGNET,
    # CGNet's evaluator after its nuScenes data pipeline: lane points clamped into the 30 m x 60 m patch.
    "cgnet_nuscenes": replace(_CGNET, clamp=True),
}


def resolve_config(preset: str | PointLevelConfig = "openlanev2", **overrides) -> PointLevelConfig:
    """A preset by name (or a config) with some fields replaced."""
    if isinstance(preset, PointLevelConfig):
        cfg = preset
    elif preset in PRESETS:
        cfg = PRESETS[preset]
    else:
        raise ValueError(f"point-level metrics: unknown preset {preset!r} (choose from {sorted(PRESETS)})")
    known = {f.name for f in fields(PointLevelConfig)}
    bad = set(overrides) - known
    if bad:
        raise ValueError(f"point-level metrics: unknown parameter(s) {sorted(bad)}; known: {sorted(known)}")
    return replace(cfg, **overrides) if overrides else cfg
