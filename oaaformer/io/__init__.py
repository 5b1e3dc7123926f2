"""File I/O: point clouds (:mod:`.points`), self-describing checkpoints (:mod:`.checkpoint`), the
restricted unpickler both read through (:mod:`.safe_pickle`), importing official GeoTransformer
weights (:mod:`.geotransformer_weights`) and exporting compact inference weights (:mod:`.export`)."""

from .checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    UnsafeCheckpointError,
    load_checkpoint,
    load_state_checked,
    save_checkpoint,
)
from .export import ExportError, export_weights, join_parts
from .geotransformer_weights import GeoTransformerWeightsError, convert_state_dict, import_geotransformer_weights
from .points import (
    READ_EXTENSIONS,
    WRITE_EXTENSIONS,
    PointCloudError,
    PointCloudFileError,
    UnsafePointCloudFileError,
    check_points,
    read_points,
    write_points,
)
from .safe_pickle import UnsafeFileError

__all__ = [
    "read_points",
    "write_points",
    "check_points",
    "PointCloudError",
    "PointCloudFileError",
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "save_checkpoint",
    "load_checkpoint",
    "load_state_checked",
    "CheckpointError",
    "CheckpointMismatchError",
    "UnsafeFileError",
    "UnsafeCheckpointError",
    "UnsafePointCloudFileError",
    "import_geotransformer_weights",
    "convert_state_dict",
    "GeoTransformerWeightsError",
    "export_weights",
    "join_parts",
    "ExportError",
]
