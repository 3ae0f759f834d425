"""Cost of the lane-level decoding constraints (`topogpt.generate.LaneConstraints`) in the decoding loop.

The loop runs on constant logits with a large SEP bias, so every row decodes the full 120 lanes (602 tokens)
and the time is that of the masks alone (grammar, order, distinct), without a model. Compare with the model's
step time from `bench_decode.py`. Numbers only, no assertions.

    python benchmarks/bench_constraints.py
"""

from __future__ import annotations

import argparse
import time

import torch

from topogpt.data.scene.tokenizer import LaneTokenizer
from topogpt.generate import SEP, LaneConstraints, constrained_decode


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[1, 16])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    tok = LaneTokenizer()
    variants = {
        "grammar only": None,
        "distinct 0": LaneConstraints(tok, None, 0),
        "order 1.5 m + distinct 0": LaneConstraints(tok, 1.5, 0),
    }
    for b in args.batch:
        logits = torch.randn(b, tok.vocab_size, generator=torch.Generator().manual_seed(0))
        logits[:, SEP] += 1e4  # never EOS before the cap: full-length decodes

        def step(tokens, pos, logits=logits):
            return logits

        for name, c in variants.items():
            best = float("inf")
            for _ in range(args.repeats):
                t = time.perf_counter()
                ids, _ = constrained_decode(step, b, tok.vocab_size, tok.max_lanes, constraints=c)
                best = min(best, time.perf_counter() - t)
            print(f"batch {b:3d}  {name:26s} {ids.shape[1]} tokens  {1e3 * best:7.1f} ms per decode")


if __name__ == "__main__":
    main()
