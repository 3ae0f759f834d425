import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.graphs import inside_graph, seeds
from topogpt.data.scene.bev import BEVGrid
from topogpt.data.scene.examples import example_graphs
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer, TokenizerError

TOK = LaneTokenizer()


def _line(x0, y0, x1, y1, k=20):
    return np.stack([np.linspace(x0, x1, k), np.linspace(y0, y1, k)], -1)


def test_vocabulary_and_grammar():
    assert TOK.vocab_size == 4 + 64 * 64 and TOK.max_length == 602
    assert (TOK.pad_id, TOK.sos_id, TOK.sep_id, TOK.eos_id) == (0, 1, 2, 3)
    g = LaneGraph(np.stack([_line(-10, 0, 10, 0), _line(10, 0, 30, 5)]), [[0, 1]])
    ids = TOK.encode(g)
    assert len(ids) == 2 + 5 * 2 and ids[0] == 1 and ids[-1] == 3
    assert (ids[1:-1:5] == 2).all()
    assert ((ids[1:-1].reshape(2, 5)[:, 1:] >= 4) & (ids[1:-1].reshape(2, 5)[:, 1:] < TOK.vocab_size)).all()
    assert TOK.encode(LaneGraph.empty()).tolist() == [1, 3]


def test_quantisation_follows_the_paper():
    # Q(v, vmax) = floor(v / vmax * (N - 1)) + 1 on the shifted coordinate; token = 4 + qy * Nx + qx, q = Q - 1
    q, _ = TOK.bev.quantize(np.array([[-52.0, -32.0], [52.0, 32.0], [0.0, 0.0]]))
    assert q.tolist() == [[0, 0], [63, 63], [31, 31]]
    assert TOK.bev.bins_to_tokens(q).tolist() == [4, 4 + 63 * 64 + 63, 4 + 31 * 64 + 31]
    assert np.allclose(TOK.bev.dequantize(np.array([63, 63])), [52.0, 32.0])


@settings(max_examples=50, deadline=None)
@given(seeds, st.sampled_from([32, 64, 128]))
def test_round_trip_endpoint_error_within_half_a_bin(seed, bins):
    tok = LaneTokenizer(BEVGrid(n_bins_x=bins, n_bins_y=bins))
    g = inside_graph(seed, n_chains=5)
    info = tok.encode_with_info(g)
    dec = tok.decode(info.ids)
    assert dec.num_lanes == g.num_lanes - info.collapsed_lanes == len(info.order)
    orig = g.lanes[info.order]
    err = np.abs(dec.lanes[:, [0, -1]] - orig[:, [0, -1]])  # (M, 2, 2)
    assert (err <= tok.bev.bin_size / 2 + 1e-4).all()


@settings(max_examples=50, deadline=None)
@given(seeds)
def test_connected_endpoints_share_a_token_and_every_edge_is_recovered(seed):
    g = inside_graph(seed, n_chains=6)
    info = TOK.encode_with_info(g)
    groups = info.ids[1:-1].reshape(-1, 5)[:, 1:]  # (M, 4) sorted order
    pos = np.full(g.num_lanes, -1, np.int64)
    pos[info.order] = np.arange(len(info.order))
    kept_edges = [(a, b) for a, b in g.edges.tolist() if pos[a] >= 0 and pos[b] >= 0]  # not collapsed
    assert len(kept_edges) >= len(g.edges) - 2 * info.collapsed_lanes
    for a, b in kept_edges:
        assert groups[pos[a], 3] == groups[pos[b], 0]
    dec = TOK.decode(info.ids)
    found = {(int(info.order[a]), int(info.order[b])) for a, b in dec.edges.tolist()}
    assert set(kept_edges) <= found


@pytest.mark.parametrize("graph", example_graphs(), ids=lambda g: g.name)
def test_examples_round_trip(graph):
    info = TOK.encode_with_info(graph)
    dec = TOK.decode(info.ids)
    assert dec.num_lanes == graph.num_lanes
    found = {(int(info.order[a]), int(info.order[b])) for a, b in dec.edges.tolist()}
    assert set(map(tuple, graph.edges.tolist())) <= found
    assert (np.abs(dec.lanes[:, [0, -1]] - graph.lanes[info.order][:, [0, -1]]) <= TOK.bev.bin_size / 2 + 1e-4).all()


def test_too_many_lanes_drops_the_farthest_and_counts():
    tok = LaneTokenizer(max_lanes=3)
    lanes = np.stack([_line(d, -20, d, 20) for d in (40.0, 1.0, -30.0, 5.0, -2.0)])
    info = tok.encode_with_info(LaneGraph(lanes))
    assert info.dropped_lanes == 2
    assert sorted(info.order.tolist()) == [1, 3, 4]
    assert len(info.ids) == 2 + 5 * 3


def test_lanes_shorter_than_a_bin_are_left_out_and_counted():
    tok = LaneTokenizer(BEVGrid(n_bins_x=32, n_bins_y=32))
    lanes = np.stack([_line(0.1, 0.1, 0.4, 0.3), _line(-10, 0, 10, 0)])
    info = tok.encode_with_info(LaneGraph(lanes))
    assert info.collapsed_lanes == 1 and info.order.tolist() == [1]
    assert tok.decode(info.ids).num_lanes == 1


def test_clipped_control_points_are_counted():
    # A hairpin against the border: the fitted inner control points lie beyond y = 32.
    t = np.linspace(0, np.pi, 20)
    hairpin = np.stack([10 * np.cos(t), 31.9 - 0 * t + 0.0], -1)
    hairpin[:, 1] = 22 + 9.9 * np.sin(t)
    info = TOK.encode_with_info(LaneGraph(hairpin[None]))
    assert info.clipped_points > 0
    assert (TOK.decode(info.ids).lanes[..., 1] <= 32).all()


def test_encode_batch_pads_and_masks():
    gs = [LaneGraph(np.stack([_line(0, 0, 10, 0)])), LaneGraph.empty()]
    ids, mask = TOK.encode_batch(gs)
    assert ids.shape == (2, 7) and mask.sum(1).tolist() == [7, 2]
    assert (ids[1, 2:] == TOK.pad_id).all()
    with pytest.raises(ValueError, match="exceeds max_length"):
        TOK.encode_batch(gs, max_length=5)


@pytest.mark.parametrize(
    "ids, match",
    [
        ([2, 3], "must start with SOS"),
        ([1, 2, 10, 11, 12, 13], "truncated, no EOS"),
        ([1, 2, 10, 11, 12, 3], "breaks the period"),
        ([1, 2, 10, 11, 12, 99999, 3], "unknown id 99999 at position 5"),
        ([1, 10, 2, 11, 12, 13, 3], "lane group 0"),
        ([1, 2, 10, 11, 12, 13, 3, 5], "non-PAD tokens after EOS"),
    ],
)
def test_invalid_sequences_raise_clear_errors(ids, match):
    with pytest.raises(TokenizerError, match=match):
        TOK.decode(np.array(ids))


def test_lenient_decode_keeps_what_parses_and_counts_the_rest():
    good = TOK.encode(LaneGraph(np.stack([_line(-10, 0, 10, 0), _line(10, 0, 30, 5)])))
    broken = np.concatenate([good[:-1], [2, 50, 60, 1]])  # a truncated third lane, no EOS
    g = TOK.decode(broken, strict=False)
    assert g.num_lanes == 2 and g.skips["malformed_lanes"] == 1
    oov = good.copy()
    oov[3] = TOK.vocab_size + 7
    g = TOK.decode(oov, strict=False)
    assert g.num_lanes == 0 and g.skips["malformed_lanes"] == 2


def test_degenerate_decoded_lane_is_dropped_when_lenient():
    same = [1, 2, 100, 100, 100, 100, 3]
    with pytest.raises(TokenizerError, match="zero length"):
        TOK.decode(np.array(same))
    assert TOK.decode(np.array(same), strict=False).skips == {"degenerate_lanes": 1}


def test_bad_settings_rejected():
    with pytest.raises(ValueError, match="empty or malformed box"):
        LaneTokenizer(BEVGrid(x_range=(5, 5)))
    with pytest.raises(ValueError, match="field 'sort_key' must be one of"):
        LaneTokenizer(sort_key="xmin")
    with pytest.raises(ValueError, match="field 'point_param' must be one of"):
        LaneTokenizer(point_param="bezier")
    with pytest.raises(ValueError, match="field 'point_order' must be one of"):
        LaneTokenizer(point_order="end_first")
    with pytest.raises(ValueError, match="bins"):
        LaneTokenizer(BEVGrid(n_bins_x=1))


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_start_sort_key_orders_lanes_by_start_and_decodes_the_same_lanes(seed):
    """sort_key="start": the same lanes, each group's first token non-decreasing in bucketed start x."""
    g = inside_graph(seed, n_chains=6)
    by_start = LaneTokenizer(sort_key="start")
    info, ref = by_start.encode_with_info(g), TOK.encode_with_info(g)
    assert sorted(info.order.tolist()) == sorted(ref.order.tolist())
    start_x = g.lanes[info.order, 0, 0]
    assert (np.diff(np.floor(start_x / by_start.sort_tol)) >= 0).all()
    a, b = by_start.decode(info.ids), TOK.decode(ref.ids)
    key = lambda d: sorted(map(tuple, np.round(d.lanes.reshape(d.num_lanes, -1), 4).tolist()))  # noqa: E731
    assert key(a) == key(b)
    assert len(a.edges) == len(b.edges)
    assert by_start.options()["sort_key"] == "start"


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_on_curve_tokens_are_points_of_the_curve(seed):
    """point_param="on_curve": tokens quantise the fitted curve at t = 0, 1/3, 2/3, 1, and the decoded curve
    passes exactly through those bin centres; endpoints keep the half-bin bound and the lanes match the paper's."""
    from topogpt.data.scene.geometry import evaluate_bezier

    g = inside_graph(seed, n_chains=5)
    tok = LaneTokenizer(point_param="on_curve")
    info = tok.encode_with_info(g)
    groups = info.ids[1:-1].reshape(-1, 5)[:, 1:]  # (M, 4)
    on_curve = evaluate_bezier(info.control_points, np.array([0.0, 1 / 3, 2 / 3, 1.0]))  # (M, 4, 2)
    keep = ~(groups == groups[:, :1]).all(axis=1)
    q, _ = tok.bev.quantize(on_curve[keep])
    assert np.array_equal(tok.bev.bins_to_tokens(q), groups)
    dec = tok.decode(info.ids)
    centres = tok.bev.tokens_to_points(groups)  # (M, 4, 2)
    ctrl = np.einsum("ij,mjc->mic", tok.token_to_control, centres)
    through = evaluate_bezier(ctrl, np.array([0.0, 1 / 3, 2 / 3, 1.0]))
    assert np.allclose(through, centres, atol=1e-6)
    assert np.allclose(dec.lanes, evaluate_bezier(ctrl, tok.k), atol=1e-4)
    err = np.abs(dec.lanes[:, [0, -1]] - g.lanes[info.order][:, [0, -1]])
    assert (err <= tok.bev.bin_size / 2 + 1e-4).all()
    ref = TOK.decode(TOK.encode(g))
    assert dec.num_lanes == ref.num_lanes and len(dec.edges) == len(ref.edges)
    assert tok.options()["point_param"] == "on_curve"


@settings(max_examples=30, deadline=None)
@given(seeds, st.sampled_from(["control", "on_curve"]))
def test_ends_first_order_is_the_paper_tokens_permuted_and_decodes_the_same_lanes(seed, point_param):
    """point_order="ends_first": each lane's tokens are the paper order's p0 p3 p1 p2; same lanes, same edges."""
    g = inside_graph(seed, n_chains=5)
    paper = LaneTokenizer(point_param=point_param)
    ends = LaneTokenizer(point_param=point_param, point_order="ends_first")
    a, b = ends.encode(g), paper.encode(g)
    ga, gb = a[1:-1].reshape(-1, 5), b[1:-1].reshape(-1, 5)
    assert (ga[:, 0] == paper.sep_id).all()
    assert np.array_equal(ga[:, 1:], gb[:, [1, 4, 2, 3]])
    assert ends.end_slot == 1 and paper.end_slot == 3
    da, db = ends.decode(a), paper.decode(b)
    assert np.allclose(da.lanes, db.lanes, atol=1e-4)
    assert np.array_equal(da.edges, db.edges)
    assert np.allclose(ends.tokens_to_control(ga[:, 1:]), paper.tokens_to_control(gb[:, 1:]), atol=1e-9)
    assert ends.options()["point_order"] == "ends_first" and paper.options()["point_order"] == "paper"
