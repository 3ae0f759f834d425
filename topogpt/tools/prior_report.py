"""The tables of `python -m topogpt.tools.prior`: reconstruction rows and the prior's value, x100 like the paper."""

from __future__ import annotations

from collections.abc import Sequence


def format_rows(rows: Sequence[dict[str, float]]) -> str:
    """Markdown table, x100 like the paper."""
    head = (
        "| raster lanes removed | lanes drawn % | M-P | M-R | M-T | R@1.0 | R@2.0 "
        "| recall of undrawn lanes (M-R / R@2.0) | GT / generated points within 1.5 m % "
        "| undrawn points covered: generated / drawn lanes % | lanes/scene "
        "| M-R of lanes cut at the border at both ends / with an end inside (share %) "
        "| perfect reader of the raster, no prior: M-P / M-R / M-T |"
    )
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        und = f"{100 * r['undrawn_recall']:.1f} / {100 * r['undrawn_R@2.0']:.1f}" if "undrawn_recall" in r else "-"
        cov = (
            f"{100 * r['undrawn_points_covered']:.1f} / {100 * r['undrawn_points_near_drawn']:.1f}"
            if "undrawn_points_covered" in r
            else "-"
        )
        lines.append(
            f"| {100 * r['drop']:.0f} % | {100 * r['drawn_share']:.1f} | {100 * r['M-P']:.1f} | {100 * r['M-R']:.1f} | "
            f"{100 * r['M-T']:.1f} | "
            f"{100 * r['R@1.0']:.1f} | {100 * r['R@2.0']:.1f} | {und} | "
            f"{100 * r['gt_points_covered']:.1f} / {100 * r['gen_points_on_gt']:.1f} | {cov} | "
            f"{r['gen_lanes_per_scene']:.1f} | {100 * r['border_recall']:.1f} / {100 * r['inner_recall']:.1f} "
            f"({100 * r['border_share']:.0f} / {100 - 100 * r['border_share']:.0f}) | "
            f"{100 * r['reader_precision']:.1f} / {100 * r['reader_recall']:.1f} / {100 * r['reader_topology']:.1f} |"
        )
    return "\n".join(lines)


def prior_value(rows: Sequence[dict[str, float]]) -> list[dict[str, float | None]]:
    """Per drop rate of `reconstruction_scores` rows: the recall of the removed lanes for the prior
    (`undrawn_recall`) and for the perfect reader of the raster with no prior (`reader_undrawn_recall`: the drawn
    lanes merged by `merge_graph`, scored against the removed lanes alone), their ratio (None where the reader finds
    none), and the whole-scene M-P / M-R of both for context."""
    out = []
    for r in rows:
        if "undrawn_recall" not in r:
            continue
        prior_r, reader_r = r["undrawn_recall"], r["reader_undrawn_recall"]
        out.append(
            {
                "drop": r["drop"],
                "drawn_share": r["drawn_share"],
                "prior_removed_recall": prior_r,
                "reader_removed_recall": reader_r,
                "ratio": prior_r / reader_r if reader_r > 0 else None,
                "prior_M-P": r["M-P"],
                "prior_M-R": r["M-R"],
                "prior_M-T": r["M-T"],
                "reader_M-P": r["reader_precision"],
                "reader_M-R": r["reader_recall"],
                "reader_M-T": r["reader_topology"],
                "gen_lanes_per_scene": r["gen_lanes_per_scene"],
            }
        )
    return out


def format_value(value: Sequence[dict[str, float | None]]) -> str:
    """Markdown table of `prior_value`, x100 like the paper."""
    lines = [
        "| raster lanes removed | lanes drawn % | recall of removed lanes: prior | no-prior reader | ratio "
        "| all lanes M-P / M-R / M-T: prior | no-prior reader | lanes/scene (prior) |",
        "|" + "---|" * 8,
    ]
    for v in value:
        ratio = "inf (reader 0)" if v["ratio"] is None else f"{v['ratio']:.2f}x"
        lines.append(
            f"| {100 * v['drop']:.0f} % | {100 * v['drawn_share']:.1f} | {100 * v['prior_removed_recall']:.1f} | "
            f"{100 * v['reader_removed_recall']:.1f} | {ratio} | "
            f"{100 * v['prior_M-P']:.1f} / {100 * v['prior_M-R']:.1f} / {100 * v['prior_M-T']:.1f} | "
            f"{100 * v['reader_M-P']:.1f} / {100 * v['reader_M-R']:.1f} / {100 * v['reader_M-T']:.1f} | "
            f"{v['gen_lanes_per_scene']:.1f} |"
        )
    return "\n".join(lines)
