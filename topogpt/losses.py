"""Training losses of the pre-training stage: next-token cross-entropy (one-hot or with Gaussian point targets)
and the auxiliary endpoint loss of the point-heads variant.

Both take the point grid from the tokenizer's `BEVGrid` (`topogpt.data.scene.bev`): bins, cell <-> token ids and bin
sizes in metres, so a target spread over neighbouring cells is spread over metres, not cells.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from topogpt.data.scene.bev import LANE_TOKENS, NUM_SPECIAL, BEVGrid, lane_groups
from topogpt.data.scene.lane_graph import LaneGraph
from topogpt.data.scene.tokenizer import LaneTokenizer


def point_targets(target: torch.Tensor, sigma: float, bev: BEVGrid) -> tuple[torch.Tensor, torch.Tensor]:
    """(S,) target ids -> (S, K) neighbour ids and (S, K) weights summing to 1.

    Point tokens spread over the cells up to ceil(2 sigma / bin) away (clipped to the grid), with weights
    exp(-d^2 / 2 sigma^2) by the distance d between cell centres, metres; special tokens keep one-hot.
    """
    nx, ny = bev.point_grid
    bx, by = (float(b) for b in bev.bin_size)
    rx, ry = (math.ceil(2 * sigma / b) for b in (bx, by))  # neighbour radius in cells
    dev = target.device
    offsets_y, offsets_x = torch.arange(-ry, ry + 1, device=dev), torch.arange(-rx, rx + 1, device=dev)
    dy, dx = torch.meshgrid(offsets_y, offsets_x, indexing="ij")
    dx, dy = dx.flatten(), dy.flatten()  # (K,)
    w0 = torch.exp(-0.5 * ((dx * bx) ** 2 + (dy * by) ** 2) / sigma**2)  # (K,)
    cell, point = bev.token_cells(target)
    cx, cy = bev.cell_bins(cell)
    qx, qy = cx[:, None] + dx, cy[:, None] + dy  # (S, K)
    inside = (qx >= 0) & (qx < nx) & (qy >= 0) & (qy < ny) & point[:, None]
    centre = (dx == 0) & (dy == 0)  # (K,)
    ids = torch.where(inside, bev.bins_to_ids(qx, qy), target[:, None])  # (S, K)
    weight = torch.where(inside, w0, torch.zeros((), device=target.device))
    weight = torch.where(point[:, None], weight, centre.to(weight.dtype))  # specials: one-hot
    return ids, weight / weight.sum(1, keepdim=True)


def lane_ends(tokens: torch.Tensor, tokenizer: LaneTokenizer) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) token sequences -> ((B, M, 2) start and end token ids of each lane slot, (B, M) bool: the slot holds a
    lane, SEP then point tokens at both ends); the end is the tokenizer's `end_slot`-th point token after the start."""
    groups = lane_groups(tokens)  # (B, M, 5): SEP, then the point tokens
    ends = groups[:, :, [1, 1 + tokenizer.end_slot]]  # (B, M, [start, end])
    return ends, (groups[:, :, 0] == tokenizer.sep_id) & (ends >= NUM_SPECIAL).all(-1)


def joint_tokens(tokens: torch.Tensor, tokenizer: LaneTokenizer) -> torch.Tensor:
    """(B, T) token sequences -> (B, T) bool: the point tokens that are a joint of the scene's graph.

    A joint is a lane's start token that is another lane's end token of the same row (the lane has a predecessor
    there), or a lane's end token that is another lane's start (a successor). The tokenizer quantises a shared
    endpoint to one cell, so these are the tokens the 0.5 m endpoint rule needs copied exactly.
    """
    b, t = tokens.shape
    ends, lane = lane_ends(tokens, tokenizer)  # (B, M, 2), (B, M)
    m = lane.shape[1]
    out = torch.zeros(b, t, dtype=torch.bool, device=tokens.device)
    if m == 0:
        return out
    start, end = ends.unbind(-1)  # (B, M) each
    pair = lane[:, :, None] & lane[:, None, :] & ~torch.eye(m, dtype=torch.bool, device=tokens.device)  # (B, M, M)
    start_joint = ((start[:, :, None] == end[:, None, :]) & pair).any(2)  # lane i starts where lane j ends
    end_joint = ((end[:, :, None] == start[:, None, :]) & pair).any(2)  # lane i ends where lane j starts
    slots = torch.zeros(b, m, LANE_TOKENS, dtype=torch.bool, device=tokens.device)
    slots[:, :, 1], slots[:, :, 1 + tokenizer.end_slot] = start_joint, end_joint
    out[:, 1 : 1 + LANE_TOKENS * m] = slots.reshape(b, -1)
    return out


def token_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    bev: BEVGrid,
    sigma: float = 0.0,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean next-token cross-entropy of (S, V) logits against (S,) targets.

    Args:
        logits: (S, V) logits of the scored positions.
        target: (S,) target ids.
        bev: the point grid of the ids.
        sigma: metres; > 0 spreads every point target over its neighbouring cells (`point_targets`), so a
            prediction one bin off is a near miss rather than as wrong as any other cell; 0: one-hot (the paper).
        weight: optional (S,) position weights; the loss is then their weighted mean (None: the plain mean).

    Returns:
        The scalar loss; 0 (not NaN) when S = 0.
    """
    if logits.shape[0] == 0:  # nothing to score (all PAD / masked)
        return logits.float().sum() * 0.0
    if sigma <= 0:
        per = F.cross_entropy(logits.float(), target, reduction="none")  # (S,)
    else:
        ids, spread = point_targets(target, sigma, bev)  # (S, K), (S, K)
        per = -(spread * logits.float().log_softmax(-1).gather(1, ids)).sum(1)  # (S,)
    if weight is None:
        return per.mean()
    weight = weight.to(per.dtype)
    return (weight * per).sum() / weight.sum().clamp(min=1e-12)


class EndpointLoss:
    """Auxiliary start / end heat-map loss on the pointer cells of `ALSTWithPointHeads`.

    A linear head (`topogpt.models.point_heads.EndpointHead`, a layer of the model this loss only reads) scores
    every point cell as a lane start and as a lane end; the loss is the cross-entropy over
    the cells against each scene's start / end cells (each target spread like the token loss's `sigma`). Every
    lane in the scene supervises the cells at once, where the decoder learns one lane per token; starts and
    ends inside the box (forks, merges) are where the tiny prior fails. Null-condition rows are skipped.

    Args:
        head: (B, C, dp) pointer cells -> (B, C, 2) start / end logits.
        tokenizer: the lane tokenizer (its BEV grid, and the slot of a lane's end token).
        sigma: metres, as for `token_loss`.
    """

    def __init__(self, head: nn.Module, tokenizer: LaneTokenizer, sigma: float = 0.0) -> None:
        self.head, self.tokenizer, self.sigma = head, tokenizer, float(sigma)

    def __call__(
        self, cells: torch.Tensor, tokens: torch.Tensor, null_condition: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Mean over all start and end targets of -sum_k w_k log softmax_cells(logits)[cell_k] (0 if none).

        Args:
            cells: (B, C, dp) pointer cell features, C = ny * nx in token order.
            tokens: (B, T) full token sequences; a lane's start follows its SEP, its end is the tokenizer's
                `end_slot`-th point token after the start (the last one, before the next SEP, in the paper's order).
            null_condition: optional (B,) bool; those rows are not scored.
        """
        # B batch, C cells, M lanes per row, E endpoints in the batch, K neighbour cells per endpoint
        tok = self.tokenizer
        logp = self.head(cells).float().log_softmax(dim=1)  # (B, C, 2): over the cells, per kind
        ends, lanes = lane_ends(tokens, tok)  # (B, M, [start, end]), (B, M)
        if null_condition is not None:
            lanes = lanes & ~null_condition.to(torch.bool)[:, None]
        row, lane = lanes.nonzero(as_tuple=True)  # (E/2,) each
        rows = torch.cat([row, row])  # (E,)
        ids = ends[row, lane].T.reshape(-1)  # (E,) point token ids: all starts, then all ends
        kind = torch.repeat_interleave(torch.arange(2, device=rows.device), len(row))  # 0 start, 1 end
        if rows.numel() == 0:
            return logp.sum() * 0.0
        if self.sigma > 0:
            nbr, weight = point_targets(ids, self.sigma, tok.bev)  # (E, K), (E, K)
        else:
            nbr, weight = ids[:, None], torch.ones_like(ids, dtype=logp.dtype)[:, None]
        picked = logp[rows[:, None], nbr - NUM_SPECIAL, kind[:, None]]  # (E, K)
        return -(weight * picked).sum(1).mean()


def height_loss(
    head: nn.Module, bev: torch.Tensor, graphs: list[LaneGraph] | None, train: bool = False
) -> torch.Tensor | None:
    """L1 of a height head's map against the GT lanes' z at their points (`topogpt.models.height.HeightHead`).

    In training a batch must carry lane graphs with z (else the head could never learn: an error says so); a batch
    whose frames hold no lane points gives a zero loss that still reaches the head (DDP needs every gradient).
    Outside training, None when no frame has z.

    Args:
        head: (B, C, Y, X) BEV map, (B, P, 2) ego points -> (B, P) heights.
        bev: (B, C, Y, X) the BEV map of the batch.
        graphs: the batch's GT lane graphs (their `z`, (M, K), where they have it).
        train: whether the batch trains (see above).
    """
    with_z = [g for g in graphs or () if g.z is not None]
    if not with_z:
        if not train:
            return None
        lacking = "no lane graphs" if not graphs else "no graph with z"
        raise ValueError(
            f"FinetuneModule: height.mode 'head' trains on the GT lanes' z, but the training batch has {lacking} "
            "(OpenLaneV2DataModule frames have z; map-only DataModules with rendered cameras do not: use "
            "height.mode constant there)"
        )
    pts = [np.concatenate([g.lanes.reshape(-1, 2), g.z.reshape(-1, 1)], 1) if g.z is not None else None for g in graphs]
    n = max(1, max((len(p) for p in pts if p is not None), default=0))
    arr = np.zeros((len(pts), n, 3), np.float32)
    mask = np.zeros((len(pts), n), np.float32)
    for i, p in enumerate(pts):
        if p is not None:
            arr[i, : len(p)], mask[i, : len(p)] = p, 1.0
    arr_t, mask_t = torch.from_numpy(arr).to(bev.device), torch.from_numpy(mask).to(bev.device)
    z = head(bev, arr_t[..., :2])  # (B, P)
    return ((z - arr_t[..., 2]).abs() * mask_t).sum() / mask_t.sum().clamp(min=1.0)
