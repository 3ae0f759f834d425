"""Two small prepared splits per pre-training source (AV2, nuPlan, Waymo), made by the shipped prepare configs.

The inputs are the reader tests' fixtures in each source's real format (map archives, GeoPackage + log databases,
Scenario TFRecords), two logs / scenarios per source, so the configs' `share:` validation hold-out puts one in
`validation` and one in `train`: the layout `configs/data/mixture.yaml` reads.
"""

from __future__ import annotations

from pathlib import Path

from tests.unit.data.sources.test_av2 import fixture_segments, write_av2
from tests.unit.data.sources.test_nuplan import write_gpkg, write_log_db
from tests.unit.data.sources.test_waymo import fixture_scenario, tfrecord
from topogpt.data.prepare import parse_config, prepare

ROOT = Path(__file__).resolve().parents[2]


def _shift(segments: list[dict], dx: float) -> list[dict]:
    """The AV2 fixture moved by dx metres (a second log of other coordinates)."""
    out = []
    for s in segments:
        s = dict(s)
        for side in ("left_lane_boundary", "right_lane_boundary"):
            s[side] = [{**p, "x": p["x"] + dx} for p in s[side]]
        out.append(s)
    return out


def prepare_sources(root: Path) -> dict[str, Path]:
    """Write the fixtures under `root/raw` and prepare `root/<source>` with `configs/prepare/<source>.yaml`."""
    raw = root / "raw"
    raw.mkdir(parents=True)
    for i, log in enumerate(("0a1b2c3d", "9f8e7d6c")):
        write_av2(raw / f"log_map_archive_{log}.json", _shift(fixture_segments(), 100.0 * i))
    write_gpkg(raw / "map.gpkg")
    write_log_db(raw / "2021.05.12.log.db")
    write_log_db(raw / "2021.06.01.log.db", n=40)
    scenarios = tfrecord([fixture_scenario("scn-a"), fixture_scenario("scn-b")])
    (raw / "training.tfrecord-00000-of-00001").write_bytes(scenarios)
    inputs = {
        "av2": ["--paths", str([str(raw / "log_map_archive_*.json")])],
        "nuplan": ["--paths", str([str(raw / "map.gpkg")]), "--log_paths", str([str(raw / "*.log.db")])],
        "waymo": ["--paths", str([str(raw / "training.tfrecord-*")])],
    }
    out = {}
    for source, args in inputs.items():
        out[source] = root / source
        cfg = parse_config(
            ["--config", str(ROOT / "configs" / "prepare" / f"{source}.yaml"), *args, "--output_dir", str(out[source]),
             "--num_workers", "1", "--scene.pose_spacing", "2.0", "--scene.min_pose_distance", "2.0"]
        )  # fmt: skip
        stats = prepare(cfg)
        for split in ("train", "validation"):
            assert stats["splits"][split]["scenes"] > 0, (source, stats["splits"])
    return out


if __name__ == "__main__":
    import json
    import sys
    import tempfile

    d = Path(sys.argv[1] if len(sys.argv) > 1 else tempfile.mkdtemp())
    for s, p in prepare_sources(d).items():
        print(s, json.dumps({k: v["scenes"] for k, v in json.loads((p / "stats.json").read_text())["splits"].items()}))
