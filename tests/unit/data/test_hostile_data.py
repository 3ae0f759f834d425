"""A data folder is user input: reading one never runs code from it.

Each test builds a hostile file, a pickle whose unpickling creates a marker file (`TouchOnLoad`), puts it where
topogpt reads (prepare's work units, a litdata split) and shows that the marker is not created and that the error
or the log names the file. Each also checks that the file is really hostile: unpickled, it creates the marker.
"""

from __future__ import annotations

import json
import logging
import pickle
import re
from pathlib import Path

import numpy as np
import pytest

from tests.unit.data.sources.map_fixtures import chain_map, write_lanelet2_osm
from tests.unit.data.test_prepare import _l2_cfg
from topogpt.data.batches.dataset import LaneGraphDataset, ShardError
from topogpt.data.maps.cache import CacheError
from topogpt.data.maps.prepare import PrepareConfig, file_key, prepare


class TouchOnLoad:
    """Unpickling this creates `marker` (it could as well run any command)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def hostile_pickle(marker: Path) -> bytes:
    data = pickle.dumps({"entries": [TouchOnLoad(marker)], "records": [TouchOnLoad(marker)]})
    pickle.loads(data)  # really hostile: unpickled, it runs
    assert marker.exists()
    marker.unlink()
    return data


def l2_cfg(tmp_path: Path, osm: Path) -> PrepareConfig:
    return _l2_cfg(tmp_path, osm, poses_per_unit=4)  # test_prepare's Lanelet2 run, in several units


# ------------------------------------------------------------------ prepare's resume cache
def test_an_old_pickle_unit_is_never_read(tmp_path, caplog):
    """A `.work/maps/<key>.pkl` (the old cache format) where a rerun would have read it: logged, made again."""
    marker = tmp_path / "ran"
    osm = write_lanelet2_osm(tmp_path / "maps" / "chain.osm", chain_map())
    work = tmp_path / "out" / ".work"
    (work / "maps").mkdir(parents=True)
    (work / "scenes").mkdir()
    key = file_key(str(osm))
    old_map, old_scenes = work / "maps" / f"{key}.pkl", work / "scenes" / f"{key}_000000.pkl"
    old_map.write_bytes(hostile_pickle(marker))
    old_scenes.write_bytes(old_map.read_bytes())
    with caplog.at_level(logging.WARNING, logger="topogpt.data.maps.prepare"):
        stats = prepare(l2_cfg(tmp_path, osm))
    assert not marker.exists()
    assert stats["scenes"] > 0 and (work / "maps" / f"{key}.npz").exists()
    said = rf"2 work unit\(s\) in the old pickle format under {re.escape(str(work))} are not read"
    assert re.search(said, caplog.text)
    assert old_map.name in caplog.text
    again = prepare(l2_cfg(tmp_path, osm))  # a rerun reads the new units only
    assert not marker.exists() and again["scenes"] == stats["scenes"]


@pytest.mark.parametrize("how", ["pickle renamed", "object array"])
def test_a_unit_that_is_not_ours_is_refused_by_name(tmp_path, how):
    """A hostile file at the name of a work unit (`.npz`): an error naming it, nothing unpickled."""
    marker = tmp_path / "ran"
    osm = write_lanelet2_osm(tmp_path / "maps" / "chain.osm", chain_map())
    unit = tmp_path / "out" / ".work" / "maps" / f"{file_key(str(osm))}.npz"
    unit.parent.mkdir(parents=True)
    if how == "pickle renamed":
        unit.write_bytes(hostile_pickle(marker))
    else:  # a real npz whose member is an object array: numpy would unpickle it with allow_pickle=True
        hostile_pickle(marker)
        with open(unit, "wb") as f:
            np.savez(f, meta=np.array([TouchOnLoad(marker)], dtype=object))
        with np.load(unit, allow_pickle=True) as z:  # really hostile
            z["meta"]
        assert marker.exists()
        marker.unlink()
    said = rf"{re.escape(str(unit))}: not a readable work unit .*(pickled|allow_pickle=False)"
    with pytest.raises(CacheError, match=said):
        prepare(l2_cfg(tmp_path, osm))
    assert not marker.exists()


# ------------------------------------------------------------------ litdata shards
def hostile_split(split: Path, marker: Path) -> Path:
    """A litdata split written with litdata's own BinaryWriter whose one record holds a TouchOnLoad."""
    from litdata import StreamingDataset
    from litdata.streaming.writer import BinaryWriter

    split.mkdir(parents=True)
    w = BinaryWriter(str(split), chunk_size=4)
    w[0] = {"lanes": TouchOnLoad(marker), "scene_id": "m/000000"}
    w.done()
    w.merge()
    StreamingDataset(str(split))[0]  # really hostile: litdata unpickles it
    assert marker.exists()
    marker.unlink()
    return split


def test_a_split_with_a_pickle_serializer_is_refused_by_name(tmp_path):
    marker = tmp_path / "ran"
    split = hostile_split(tmp_path / "data" / "train", marker)
    for as_graph in (True, False):
        said = rf"{re.escape(str(split / 'index.json'))}: config.data_format\[0\] is 'pickle'"
        with pytest.raises(ShardError, match=said):
            LaneGraphDataset(split, as_graph=as_graph)[0]
        assert not marker.exists()


def test_a_data_spec_that_names_a_module_is_refused_by_name(tmp_path):
    """litdata's pytree spec of a defaultdict imports the module it names: refused before litdata reads it."""
    marker = tmp_path / "ran"
    split = hostile_split(tmp_path / "data" / "train", marker)
    index = split / "index.json"
    meta = json.loads(index.read_text())
    meta["config"]["data_format"] = ["str", "str"]
    spec = {"default_factory_module": "os", "default_factory_name": "system", "dict_context": ["a", "b"]}
    leaf = {"type": None, "context": None, "children_spec": []}
    root = {"type": "collections.defaultdict", "context": json.dumps(spec), "children_spec": [leaf, leaf]}
    meta["config"]["data_spec"] = json.dumps([1, root])
    index.write_text(json.dumps(meta))
    said = rf"{re.escape(str(index))}: config.data_spec is .*not the spec of a flat dict"
    with pytest.raises(ShardError, match=said):
        LaneGraphDataset(split)
    assert not marker.exists()
