"""The Parquet dataset: round trip, appends that never rewrite, refusal of bad files, table ops, splits, ray."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from grasping.data import (
    DatasetError,
    GraspTable,
    dataset_info,
    label_subset,
    read_dataset,
    shard_paths,
    split_by_scene,
    write_dataset,
)
from grasping.geometry import Workspace
from grasping.types import Attempt

WS = Workspace(size_px=16)


def make_attempts(
    n: int, *, seed: int = 0, rgb: bool = True, per_scene: int = 2, source: str = "human"
) -> list[Attempt]:
    rng = np.random.default_rng(seed)
    return [
        Attempt(
            scene_id=f"scene-{seed}-{i // per_scene}",
            depth_m=rng.uniform(0, 0.05, (16, 16)).astype(np.float32),
            row=int(rng.integers(16)),
            col=int(rng.integers(16)),
            angle_index=int(rng.integers(64)),
            n_angles=64,
            success=bool(rng.integers(2)),
            source=source,
            rgb=rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) if rgb else None,
        )
        for i in range(n)
    ]


def digest(paths):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_round_trip_in_shards_with_metadata(tmp_path):
    attempts = make_attempts(11)
    written = write_dataset(tmp_path / "ds", attempts, workspace=WS, n_angles=64, shard_size=4)
    assert [p.name for p in written] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert dataset_info(tmp_path / "ds").workspace == WS
    meta = json.loads(pq.read_schema(written[1]).metadata[b"grasping.dataset"])
    assert meta["n_angles"] == 64 and meta["height"] == meta["width"] == 16 and meta["has_rgb"]
    table = read_dataset(tmp_path / "ds")
    assert len(table) == 11 and table.n_angles == 64 and table.workspace == WS
    assert table.depth.dtype == np.float32 and table.rgb.dtype == np.uint8
    np.testing.assert_array_equal(table.depth, np.stack([a.depth_m for a in attempts]))
    np.testing.assert_array_equal(table.rgb, np.stack([a.rgb for a in attempts]))
    assert table.row.tolist() == [a.row for a in attempts]
    assert table.angle_index.tolist() == [a.angle_index for a in attempts]
    assert table.success.tolist() == [a.success for a in attempts]
    assert table.scene_id.tolist() == [a.scene_id for a in attempts]
    back = table[3]
    assert isinstance(back, Attempt) and back.scene_id == attempts[3].scene_id and back.n_angles == 64
    assert read_dataset(tmp_path / "ds", load_rgb=False).rgb is None


def test_coarser_grids_are_rescaled_exactly_finer_refused(tmp_path):
    a = make_attempts(2, rgb=False)
    a[0].n_angles, a[0].angle_index = 16, 5
    write_dataset(tmp_path / "ds", a, workspace=WS, n_angles=64)
    assert read_dataset(tmp_path / "ds").angle_index[0] == 20
    b = make_attempts(1, rgb=False)
    b[0].n_angles, b[0].angle_index = 128, 3
    with pytest.raises(ValueError, match=r"attempt #0.*n_angles.*128"):
        write_dataset(tmp_path / "ds2", b, workspace=WS, n_angles=64)


def test_append_adds_shards_and_never_rewrites_existing(tmp_path):
    path = tmp_path / "ds"
    write_dataset(path, make_attempts(6, seed=1), workspace=WS, n_angles=64, shard_size=4)
    before = digest(shard_paths(path))
    mtimes = {p.name: p.stat().st_mtime_ns for p in shard_paths(path)}
    new = write_dataset(path, make_attempts(3, seed=2), workspace=WS, n_angles=64, shard_size=4, append=True)
    assert [p.name for p in new] == ["part-00002.parquet"]
    after = digest(shard_paths(path))
    assert {k: after[k] for k in before} == before
    assert all(p.stat().st_mtime_ns == mtimes[p.name] for p in shard_paths(path) if p.name in mtimes)
    assert len(read_dataset(path)) == 9

    with pytest.raises(FileExistsError, match="append=True"):
        write_dataset(path, make_attempts(1), workspace=WS, n_angles=64)
    with pytest.raises(DatasetError, match="n_angles=16"):
        write_dataset(path, make_attempts(1), workspace=WS, n_angles=16, append=True)
    with pytest.raises(ValueError, match="lack rgb"):
        write_dataset(path, make_attempts(1, rgb=False), workspace=WS, n_angles=64, append=True)
    assert digest(shard_paths(path)) == after


def test_a_bad_attempt_refuses_the_whole_write_and_leaves_no_trace(tmp_path):
    path = tmp_path / "ds"
    write_dataset(path, make_attempts(4), workspace=WS, n_angles=64)
    before = sorted(os.listdir(path)), digest(shard_paths(path))
    batch = make_attempts(10, seed=3)
    batch[9].angle_index = 64  # in the third shard of this call: two shards were already staged
    with pytest.raises(ValueError, match=r"attempt #9 \(scene 'scene-3-4'\), field 'angle_index'.*\[0, 63\]"):
        write_dataset(path, batch, workspace=WS, n_angles=64, shard_size=4, append=True)
    assert (sorted(os.listdir(path)), digest(shard_paths(path))) == before
    batch[9].angle_index, batch[9].source = 3, "oracle"
    with pytest.raises(ValueError, match=r"attempt #9.*field 'source'.*'oracle'"):
        write_dataset(path, batch, workspace=WS, n_angles=64, shard_size=4, append=True)
    batch[9].source, batch[9].depth_m = "human", np.full((16, 16), np.nan, np.float32)
    with pytest.raises(ValueError, match=r"attempt #9.*field 'depth'.*NaN"):
        write_dataset(path, batch, workspace=WS, n_angles=64, shard_size=4, append=True)
    assert (sorted(os.listdir(path)), digest(shard_paths(path))) == before
    assert len(read_dataset(path)) == 4


def _corrupt_second_shard(path, change):
    """Write part-00001 as a copy of part-00000 with ``change`` applied to its arrow table."""
    good = pq.read_table(shard_paths(path)[0])
    bad = change(good)
    pq.write_table(bad.replace_schema_metadata(good.schema.metadata), path / "part-00001.parquet")
    return path / "part-00001.parquet"


def _set_column(table, name, values, typ):
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values, typ))


@pytest.mark.parametrize(
    "case, row, field",
    [
        ("missing column", None, "success"),
        ("short depth", 2, "depth"),
        ("nan depth", 1, "depth"),
        ("angle outside grid", 3, "angle_index"),
        ("row outside image", 2, "row"),
        ("null scene", 0, "scene_id"),
    ],
)
def test_bad_files_are_refused_naming_file_row_and_field(tmp_path, case, row, field):
    path = tmp_path / "ds"
    write_dataset(path, make_attempts(5), workspace=WS, n_angles=64)
    depth = np.stack([np.frombuffer(b, "<f4") for b in pq.read_table(shard_paths(path)[0]).column("depth").to_pylist()])

    def change(t):
        if case == "missing column":
            return t.drop_columns(["success"])
        if case == "short depth":
            blobs = [d.tobytes() for d in depth]
            blobs[2] = blobs[2][:-4]
            return _set_column(t, "depth", blobs, pa.binary())
        if case == "nan depth":
            d = depth.copy()
            d[1, 7] = np.nan
            return _set_column(t, "depth", [x.tobytes() for x in d], pa.binary())
        if case == "angle outside grid":
            return _set_column(t, "angle_index", [0, 1, 2, 64, 4], pa.int32())
        if case == "row outside image":
            return _set_column(t, "row", [0, 1, 16, 3, 4], pa.int32())
        return _set_column(t, "scene_id", [None, "a", "b", "c", "d"], pa.string())

    bad_file = _corrupt_second_shard(path, change)
    with pytest.raises(DatasetError) as info:
        read_dataset(path)
    err = info.value
    assert (err.file, err.row, err.field) == (str(bad_file), row, field)
    assert str(bad_file) in str(err) and f"'{field}'" in str(err)
    if row is not None:
        assert f"row {row}" in str(err)


def test_table_subset_select_relabel_concat():
    table = GraspTable.from_attempts(make_attempts(6, per_scene=3), workspace=WS, n_angles=64)
    robot = GraspTable.from_attempts(make_attempts(4, seed=9, source="robot"), workspace=WS, n_angles=64)
    both = GraspTable.concat([table, robot])
    assert len(both) == 10 and len(both.select(source="robot")) == 4
    assert both.select(source=("human", "robot"), success=True).success.all()
    with pytest.raises(ValueError, match="one of human, robot, teacher"):
        both.select(source="oracle")
    sub = both.subset([9, 0])
    assert sub.scene_id.tolist() == [both.scene_id[9], both.scene_id[0]]
    assert len(both[2:5]) == 3 and len(both[both.success]) == int(both.success.sum())
    n = len(table)
    pseudo = table.with_labels(
        rows=np.arange(n), cols=np.arange(n), angles=np.arange(n) % 16, success=True, source="teacher", n_angles=16
    )
    assert pseudo.n_angles == 16 and (pseudo.source == "teacher").all() and pseudo.success.all()
    assert pseudo.depth is table.depth or np.shares_memory(pseudo.depth, table.depth)
    assert table.source[0] == "human" and table.n_angles == 64  # the original is untouched
    with pytest.raises(ValueError, match="angle_index.*16.*\\[0, 15\\]"):
        table.with_labels(
            rows=np.zeros(n), cols=np.zeros(n), angles=np.full(n, 16), success=True, source="teacher", n_angles=16
        )
    with pytest.raises(ValueError, match="n_angles=16"):
        GraspTable.concat([table, pseudo])
    with pytest.raises(ValueError):
        table.depth[0, 0, 0] = 1.0  # shared arrays are read-only


def test_split_by_scene_is_seeded_disjoint_and_order_independent():
    table = GraspTable.from_attempts(make_attempts(60, per_scene=3), workspace=WS, n_angles=64)  # 20 scenes
    parts = split_by_scene(table, fractions={"train": 0.7, "val": 0.2, "test": 0.1}, seed=4)
    scenes = {k: set(v.scene_id) for k, v in parts.items()}
    assert [len(s) for s in scenes.values()] == [14, 4, 2]
    assert (
        not (scenes["train"] & scenes["val"])
        and not (scenes["train"] & scenes["test"])
        and not (scenes["val"] & scenes["test"])
    )
    assert sum(len(p) for p in parts.values()) == 60
    shuffled = table.subset(np.random.default_rng(1).permutation(60))
    again = split_by_scene(shuffled, fractions={"train": 0.7, "val": 0.2, "test": 0.1}, seed=4)
    assert {k: set(v.scene_id) for k, v in again.items()} == scenes
    other = split_by_scene(table, fractions={"train": 0.7, "val": 0.2, "test": 0.1}, seed=5)
    assert {k: set(v.scene_id) for k, v in other.items()} != scenes
    tiny = split_by_scene(table.subset(np.arange(6)), fractions={"train": 0.95, "val": 0.05}, seed=0)
    assert len(set(tiny["val"].scene_id)) == 1  # a positive fraction always gets a scene
    with pytest.raises(ValueError, match="sum to 0.9"):
        split_by_scene(table, fractions={"train": 0.7, "val": 0.2}, seed=0)
    with pytest.raises(ValueError, match="fewer than the 3 splits"):
        split_by_scene(table.subset([0, 1]), fractions={"a": 0.5, "b": 0.25, "c": 0.25}, seed=0)


def test_label_subsets_are_nested_and_seeded():
    table = GraspTable.from_attempts(make_attempts(40, per_scene=1), workspace=WS, n_angles=64)
    small, large = label_subset(table, 0.1, seed=3), label_subset(table, 0.5, seed=3)
    assert (len(small), len(large)) == (4, 20)
    assert set(small.scene_id) <= set(large.scene_id)
    assert set(label_subset(table, 0.5, seed=4).scene_id) != set(large.scene_id)
    with pytest.raises(ValueError, match="fraction=0"):
        label_subset(table, 0, seed=0)


def test_ray_data_reads_a_dataset_directory(tmp_path, ray_session):
    import ray  # the session's one local Ray (tests/conftest.py)

    attempts = make_attempts(5)
    write_dataset(tmp_path / "ds", attempts, workspace=WS, n_angles=64, shard_size=2)
    ds = ray.data.read_parquet(str(tmp_path / "ds"))
    rows = ds.take_all()
    assert len(rows) == 5
    by_key = {(a.scene_id, a.angle_index, a.row, a.col): a for a in attempts}
    for r in rows:
        a = by_key[(r["scene_id"], r["angle_index"], r["row"], r["col"])]
        np.testing.assert_array_equal(np.frombuffer(r["depth"], "<f4").reshape(16, 16), a.depth_m)
