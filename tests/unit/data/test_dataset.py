import json
import shutil

import numpy as np
import pytest
import torch

from topogpt.data.batches.dataset import LaneGraphDataset, ShardError, collate_graphs
from topogpt.data.maps.prepare import PrepareConfig, prepare
from topogpt.data.maps.scenes import RetrievalConfig
from topogpt.data.maps.shards import record_boundaries
from topogpt.data.scene.lane_graph import LaneGraph


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    cfg = PrepareConfig(
        source="carla",
        towns=["Town02"],
        output_dir=str(out),
        splits={},
        scene=RetrievalConfig(pose_spacing=10.0, min_pose_distance=10.0, with_boundaries=True),
        num_workers=1,
        poses_per_unit=32,
        chunk_size=8,  # several chunks so that ranks get different ones
    )
    stats = prepare(cfg)
    return out / "train", stats["splits"]["train"]["scenes"]


def test_yields_lane_graphs(split_dir):
    d, n = split_dir
    ds = LaneGraphDataset(d)
    assert len(ds) == n
    g = ds[0]
    assert isinstance(g, LaneGraph) and g.num_points == 20 and g.name.startswith("carla_Town02/")
    names = [g.name for g in ds]
    assert len(set(names)) == n
    rec = LaneGraphDataset(d, as_graph=False)[0]
    parts = record_boundaries(rec, "left") + record_boundaries(rec, "right")
    assert parts and all(p.shape[1] == 2 and len(p) >= 2 for _, _, p in parts)
    assert {i for i, _, _ in parts} <= set(rec["ids"].tolist())
    assert all(np.abs(p).max() <= 52 + 1e-3 for _, _, p in parts)
    loader = torch.utils.data.DataLoader(ds, batch_size=4, collate_fn=collate_graphs, num_workers=0)
    batch = next(iter(loader))
    assert len(batch) == 4 and all(isinstance(b, LaneGraph) for b in batch)


@pytest.mark.ddp
def test_two_ranks_disjoint_and_complete(split_dir, monkeypatch):
    d, n = split_dir
    seen = []
    for rank in (0, 1):
        monkeypatch.setenv("WORLD_SIZE", "2")
        monkeypatch.setenv("GLOBAL_RANK", str(rank))
        ds = LaneGraphDataset(d, drop_last=False, shuffle=True, seed=3)
        seen.append([g.name for g in ds])
    a, b = set(seen[0]), set(seen[1])
    assert len(seen[0]) == len(a) and len(seen[1]) == len(b)
    assert not (a & b)
    assert len(a | b) == n
    assert abs(len(a) - len(b)) <= 8  # balanced to within a chunk


def _rank_main(rank: int, world: int, split: str, tmp: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{tmp}/pg", rank=rank, world_size=world)
    ds = LaneGraphDataset(split, drop_last=False)
    names = [g.name for g in ds]
    with open(f"{tmp}/rank{rank}.txt", "w") as f:
        f.write("\n".join(names))
    dist.barrier()
    dist.destroy_process_group()


@pytest.mark.ddp
def test_two_gloo_ranks_disjoint_and_complete(split_dir, tmp_path):
    d, n = split_dir
    torch.multiprocessing.spawn(_rank_main, args=(2, str(d), str(tmp_path)), nprocs=2, join=True)
    seen = [(tmp_path / f"rank{r}.txt").read_text().split("\n") for r in (0, 1)]
    a, b = set(seen[0]), set(seen[1])
    assert len(a) == len(seen[0]) and len(b) == len(seen[1])
    assert not (a & b) and len(a | b) == n


def _copy_with_a_chunk(split_dir, tmp_path):
    """A copy of the prepared dataset; (its split, the path and index.json size of its second chunk)."""
    d, _ = split_dir
    root = tmp_path / "ds"
    shutil.copytree(d.parent, root)
    split = root / d.name
    entry = json.loads((split / "index.json").read_text())["chunks"][1]
    return split, split / entry["filename"], entry["chunk_bytes"]


def test_truncated_chunk_is_refused_at_open_naming_it(split_dir, tmp_path):
    split, chunk, size = _copy_with_a_chunk(split_dir, tmp_path)
    chunk.write_bytes(chunk.read_bytes()[: size // 2])
    with pytest.raises(ShardError) as err:
        LaneGraphDataset(split)
    msg = str(err.value)
    assert msg.startswith(f"{chunk}: chunk is {size // 2} bytes but {split / 'index.json'} says {size}")
    assert (
        "python -m topogpt.data.maps.prepare --config <its prepare config> "
        f"--output_dir {split.parent} --overwrite true" in msg
    )


def test_missing_chunk_is_refused_at_open_naming_it(split_dir, tmp_path):
    split, chunk, _ = _copy_with_a_chunk(split_dir, tmp_path)
    chunk.unlink()
    with pytest.raises(ShardError, match=rf"{chunk}: chunk missing \(listed in {split / 'index.json'}\)"):
        LaneGraphDataset(split)


def test_chunk_damaged_after_open_names_it_on_read(split_dir, tmp_path):
    split, chunk, size = _copy_with_a_chunk(split_dir, tmp_path)
    ds = LaneGraphDataset(split)
    chunk.write_bytes(chunk.read_bytes()[: size // 2])
    with pytest.raises(ShardError, match=rf"{chunk}: chunk is {size // 2} bytes .*--overwrite true"):
        [g.name for g in ds]


def test_damaged_chunk_contents_name_the_chunk(split_dir, tmp_path):
    split, chunk, size = _copy_with_a_chunk(split_dir, tmp_path)
    chunk.write_bytes(b"\xff" * size)  # the right size, nothing readable in it
    with pytest.raises(ShardError, match=rf"{split}: opening its chunks failed .*{chunk}.*--overwrite true"):
        [g.name for g in LaneGraphDataset(split)]


def test_a_split_never_prepared_says_how_to_prepare_it(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no prepared split at .*carla/train \(index.json missing\)") as e:
        LaneGraphDataset(tmp_path / "carla" / "train")
    assert (
        f"python -m topogpt.data.maps.prepare --config <its prepare config> --output_dir {tmp_path / 'carla'}"
        in str(e.value)
    )
