"""Two small prepared splits per pre-training source (AV2, nuPlan, Waymo), made by the shipped prepare configs.

The inputs are the reader tests' fixtures in each source's real format (AV2 scenario directories: map archive +
scenario parquet, so the scenes lie along the ego track; GeoPackage + log databases; Scenario TFRecords), two logs /
scenarios per source, so the configs' `share:` validation hold-out puts one in `validation` and one in `train`: the
layout `configs/data/mixture.yaml` reads.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.unit.data.sources.av2_fixtures import default_tracks, write_av2_scenario
from tests.unit.data.sources.test_nuplan import write_gpkg, write_log_db
from tests.unit.data.sources.test_waymo import fixture_scenario, tfrecord
from topogpt.data.maps.prepare import parse_config, prepare

ROOT = Path(__file__).resolve().parents[2]
#: the AV's path in the AV2 scenarios: along lane 10, then into lane 12's turn (see av2_fixtures.EGO_WAYPOINTS)
AV2_EGO = np.array([[1.0, 0.0], [10.0, 0.0], [16.0, 4.5], [20.0, 7.7]])


def prepare_sources(root: Path) -> dict[str, Path]:
    """Write the fixtures under `root/raw` and prepare `root/<source>` with `configs/prepare/<source>.yaml`."""
    raw = root / "raw"
    raw.mkdir(parents=True)
    for i, log in enumerate(("0a1b2c3d", "9f8e7d6c")):  # AV2 motion-forecasting scenario directories
        # map archive + scenario parquet; the AV drives 21.6 m: 11 scenes at 2 m, as many as the map-only poses gave,
        # so the mixture's epoch length (and where its quarter-epoch validations fall) stays as it was
        tracks = default_tracks(100.0 * i, ego_waypoints=AV2_EGO)
        write_av2_scenario(raw / "av2", log, dx=100.0 * i, tracks=tracks)
    write_gpkg(raw / "map.gpkg")
    write_log_db(raw / "2021.05.12.log.db")
    write_log_db(raw / "2021.06.01.log.db", n=40)
    scenarios = tfrecord([fixture_scenario("scn-a"), fixture_scenario("scn-b")])
    (raw / "training.tfrecord-00000-of-00001").write_bytes(scenarios)
    inputs = {
        "av2": ["--paths", str([str(raw / "av2" / "*" / "log_map_archive_*.json")])],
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
        if source == "av2":  # the scenarios' ego tracks, not poses sampled along the lanes
            assert {m["pose_source"] for m in stats["maps"]} == {"logs"}, stats["maps"]
    return out


if __name__ == "__main__":
    import json
    import sys
    import tempfile

    d = Path(sys.argv[1] if len(sys.argv) > 1 else tempfile.mkdtemp())
    for s, p in prepare_sources(d).items():
        print(s, json.dumps({k: v["scenes"] for k, v in json.loads((p / "stats.json").read_text())["splits"].items()}))
