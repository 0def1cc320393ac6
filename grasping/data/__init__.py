"""Grasp datasets: the on-disk Parquet format, importers of the paper's formats, splits, augmentation,
torch datasets."""

from grasping.data.augment import (
    AugmentConfig,
    GraspImage,
    add_depth_noise,
    augment,
    rigid_transform,
    rotate,
    translate,
)
from grasping.data.columns import SOURCES
from grasping.data.format import DatasetError, DatasetInfo, dataset_info, shard_paths, write_dataset
from grasping.data.importers import ImportFormatError, import_pickles, import_triples
from grasping.data.reader import iter_row_batches, read_dataset
from grasping.data.safe_pickle import UnreadablePickleError, UnsafePickleError, safe_load_pickle
from grasping.data.splits import label_subset, split_by_scene
from grasping.data.table import GraspTable, concat_tables

__all__ = [
    "SOURCES",
    "AugmentConfig",
    "DatasetError",
    "DatasetInfo",
    "GraspImage",
    "GraspTable",
    "ImportFormatError",
    "UnreadablePickleError",
    "UnsafePickleError",
    "add_depth_noise",
    "augment",
    "concat_tables",
    "dataset_info",
    "import_pickles",
    "import_triples",
    "iter_row_batches",
    "label_subset",
    "read_dataset",
    "rigid_transform",
    "rotate",
    "safe_load_pickle",
    "shard_paths",
    "split_by_scene",
    "translate",
    "write_dataset",
]


def __getattr__(name: str):  # noqa: ANN202 - module attribute hook
    # GraspDataset imports torch (seconds); load it only when asked for.
    if name == "GraspDataset":
        from grasping.data.torch_dataset import GraspDataset

        return GraspDataset
    raise AttributeError(f"module 'grasping.data' has no attribute {name!r}")
