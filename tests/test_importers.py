"""Importers of the paper's released formats, on files this test writes in those formats, and the safe unpickler."""

from __future__ import annotations

import io
import json
import os
import pickle

import cv2
import numpy as np
import pytest
import torch

from grasping.data import (
    ImportFormatError,
    UnsafePickleError,
    import_pickles,
    import_triples,
    read_dataset,
    safe_load_pickle,
    write_dataset,
)
from grasping.geometry import Workspace

torch.set_num_threads(1)
H = 24


def scene(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    depth = np.zeros((H, H), np.float32)
    depth[5:12, 8:20] = rng.uniform(0.01, 0.05)
    rgb = rng.integers(0, 256, (H, H, 3), dtype=np.uint8)
    rgb[0, 0] = (255, 0, 0)  # pure red: catches a BGR/RGB swap
    return depth, rgb


def write_triple(folder, t, *, depth, rgb, row, col, angle_index, num_rotations, successful):
    cv2.imwrite(str(folder / f"img_{t}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.save(folder / f"depth_{t}.npy", depth)
    desc = {
        "grasping_index": {"row": row, "col": col, "angle_index": angle_index},
        "successful": successful,
        "num_rotations": num_rotations,
    }
    (folder / f"desc_{t}.json").write_text(json.dumps(desc))


def test_triples_import_rescales_and_wraps_angles_and_keeps_colour(tmp_path):
    d0, c0 = scene(0)
    d1, c1 = scene(1)
    write_triple(
        tmp_path,
        "01-03-2023_16-50-42",
        depth=d0,
        rgb=c0,
        row=7,
        col=10,
        angle_index=5,
        num_rotations=16,
        successful=True,
    )
    write_triple(
        tmp_path,
        "01-03-2023_16-50-43",
        depth=d1,
        rgb=c1,
        row=3,
        col=4,
        angle_index=16,
        num_rotations=16,
        successful=False,
    )
    attempts = import_triples(tmp_path, source="human")
    assert [a.scene_id for a in attempts] == [
        f"{tmp_path.name}/01-03-2023_16-50-42",
        f"{tmp_path.name}/01-03-2023_16-50-43",
    ]
    a, b = attempts
    assert (a.row, a.col, a.angle_index, a.n_angles, a.success) == (7, 10, 20, 64, True)  # 5 * 64 // 16
    assert b.angle_index == 0 and b.success is False  # the trackbar's k = num_rotations wraps to 0
    np.testing.assert_array_equal(a.depth_m, d0)
    np.testing.assert_array_equal(a.rgb, c0)
    assert tuple(a.rgb[0, 0]) == (255, 0, 0)
    # ... and they store and read back as a dataset
    write_dataset(tmp_path / "ds", attempts, workspace=Workspace(size_px=H), n_angles=64)
    table = read_dataset(tmp_path / "ds")
    assert table.angle_index.tolist() == [20, 0] and table.rgb is not None


def test_triples_bad_input_names_file_and_field(tmp_path):
    d, c = scene(2)
    write_triple(tmp_path, "x", depth=d, rgb=c, row=1, col=1, angle_index=1, num_rotations=16, successful=True)
    desc = json.loads((tmp_path / "desc_x.json").read_text())
    del desc["num_rotations"]
    (tmp_path / "desc_x.json").write_text(json.dumps(desc))
    with pytest.raises(ImportFormatError, match=r"desc_x\.json, field 'num_rotations': missing"):
        import_triples(tmp_path)
    desc["num_rotations"], desc["grasping_index"]["row"] = 16, 99
    (tmp_path / "desc_x.json").write_text(json.dumps(desc))
    with pytest.raises(ImportFormatError, match=r"desc_x\.json, field 'grasping_index': pixel \(99, 1\) outside"):
        import_triples(tmp_path)
    desc["grasping_index"]["row"] = 1
    (tmp_path / "desc_x.json").write_text(json.dumps(desc))
    d[3, 3] = np.nan
    np.save(tmp_path / "depth_x.npy", d)
    with pytest.raises(ImportFormatError, match=r"depth_x\.npy.*1 NaN"):
        import_triples(tmp_path)
    assert import_triples(tmp_path, fill_nan=0.0)[0].depth_m[3, 3] == 0.0
    (tmp_path / "img_x.png").unlink()
    with pytest.raises(ImportFormatError, match=r"img_x\.png: missing"):
        import_triples(tmp_path, fill_nan=0.0)
    assert import_triples(tmp_path, fill_nan=0.0, load_rgb=False)[0].rgb is None


def record(depth, rgb, *, row, col, angle_index, successful, num_rotations=16):
    """One dict as the authors' collect_dataset.py dictified their GraspAttempt."""
    heightmap = torch.cat([torch.from_numpy(rgb).permute(2, 0, 1).float() / 255, torch.from_numpy(depth)[None]])
    return {
        "heightmap": heightmap,
        "raw_heightmap": heightmap.clone(),
        "rgb": None,
        "depth": None,
        "segmentation": None,
        "grasping_index": {"angle_index": angle_index, "row": row, "col": col},
        "grasping_point": {"angle": angle_index * np.pi / num_rotations, "x": 0.1, "y": -0.05, "z": 0.02},
        "successful": successful,
        "camera_intrinsics": np.eye(3),
        "camera_extrinsics": np.eye(4, dtype=np.float32),
        "rgb_normalization": None,
        "depth_normalization": None,
        "num_rotations": num_rotations,
        "affordances": None,
        "epoch": 0,
        "iteration": 3,
    }


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_old_pickles_import_through_the_safe_unpickler(tmp_path, protocol):
    d0, c0 = scene(3)
    d1, c1 = scene(4)
    with open(tmp_path / "0.pkl", "wb") as f:
        pickle.dump([record(d0, c0, row=6, col=9, angle_index=3, successful=True)], f, protocol=protocol)
    reset_marker = record(d1, c1, row=0, col=0, angle_index=0, successful=None)
    reset_marker["grasping_index"] = None
    with open(
        tmp_path / "1.pkl", "wb"
    ) as f:  # a trajectory file: an attempt (angle 0.0 as the oracle gave it) and a bin reset
        pickle.dump(
            [record(d1, c1, row=2, col=3, angle_index=0.0, successful=False), reset_marker], f, protocol=protocol
        )
    torch.save([record(d0, c0, row=1, col=2, angle_index=15, successful=True, num_rotations=32)], tmp_path / "2.pt")
    attempts = import_pickles(tmp_path, source="robot", scene_prefix="old/")
    assert [a.scene_id for a in attempts] == ["old/0", "old/1/0", "old/2"]
    a, b, c = attempts
    assert (a.row, a.col, a.angle_index, a.success, a.source) == (6, 9, 12, True, "robot")
    assert (b.angle_index, b.success) == (0, False)
    assert c.angle_index == 30
    np.testing.assert_allclose(a.depth_m, d0)
    np.testing.assert_array_equal(a.rgb, c0)  # [0, 1] floats back to the same bytes
    loaded = safe_load_pickle(tmp_path / "0.pkl")[0]
    assert isinstance(loaded["heightmap"], torch.Tensor) and loaded["camera_intrinsics"].shape == (3, 3)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _HiddenInStorage:
    """A tensor-like reduce whose storage bytes are a legacy torch file that would run code if loaded unsafely."""

    def __init__(self, payload: bytes):
        self.payload = payload

    def __reduce__(self):
        return (torch.storage._load_from_bytes, (self.payload,))


def test_a_malicious_pickle_is_refused_and_nothing_runs(tmp_path):
    marker = tmp_path / "pwned"
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps([{"heightmap": _Evil(marker)}]))
    with pytest.raises(UnsafePickleError, match=r"evil\.pkl.*the global posix\.system") as info:
        import_pickles(tmp_path)
    assert info.value.forbidden == "the global posix.system" and info.value.file.endswith("evil.pkl")
    (tmp_path / "evil.pkl").unlink()

    (tmp_path / "eval.pkl").write_bytes(
        b"cbuiltins\neval\n(V__import__('os').system('touch " + str(marker).encode() + b"')\ntR."
    )
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        safe_load_pickle(tmp_path / "eval.pkl")

    buf = io.BytesIO()
    torch.save(_Evil(marker), buf, _use_new_zipfile_serialization=False)
    (tmp_path / "nested.pkl").write_bytes(pickle.dumps(_HiddenInStorage(buf.getvalue())))
    with pytest.raises(UnsafePickleError, match="posix.system"):
        safe_load_pickle(tmp_path / "nested.pkl")

    torch.save([_Evil(marker)], tmp_path / "evil.pt")
    with pytest.raises(UnsafePickleError, match=r"evil\.pt.*posix\.system"):
        safe_load_pickle(tmp_path / "evil.pt")
    assert not marker.exists()
    # the released loader's way would have run it: proof that the test's payload is live
    pickle.loads(pickle.dumps(_Evil(marker)))
    assert marker.exists()


def test_pickle_records_with_wrong_content_are_named(tmp_path):
    d, c = scene(5)
    rec = record(d, c, row=1, col=1, angle_index=1, successful=True)
    rec["heightmap"] = (rec["heightmap"] - 0.5) / 0.07  # a normalised heightmap, not the raw one
    (tmp_path / "n.pkl").write_bytes(pickle.dumps([rec]))
    with pytest.raises(ImportFormatError, match=r"n\.pkl, field 'heightmap'.*normalised"):
        import_pickles(tmp_path)
    rec = record(d, c, row=1, col=1, angle_index=1, successful=True)
    del rec["num_rotations"]
    (tmp_path / "n.pkl").write_bytes(pickle.dumps([rec]))
    with pytest.raises(ImportFormatError, match=r"field 'num_rotations'"):
        import_pickles(tmp_path)
    assert import_pickles(tmp_path, default_num_rotations=16)[0].angle_index == 4
