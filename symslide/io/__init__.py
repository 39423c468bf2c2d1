"""Input and output: the symslide log format, and ROS bags converted to it."""

from symslide.io.log import (
    FORMAT,
    OPTIONAL_COLUMN_PATTERNS,
    QUATERNION_TOLERANCE,
    REQUIRED_COLUMNS,
    WHEEL_COLUMN_PREFIXES,
    Log,
    LogError,
    optional_columns,
    read_log,
    write_log,
)
from symslide.io.rosbag import BagError, default_mapping, export_bag, import_bag, load_mapping

__all__ = [
    "BagError",
    "FORMAT",
    "OPTIONAL_COLUMN_PATTERNS",
    "QUATERNION_TOLERANCE",
    "REQUIRED_COLUMNS",
    "WHEEL_COLUMN_PREFIXES",
    "Log",
    "LogError",
    "default_mapping",
    "export_bag",
    "import_bag",
    "load_mapping",
    "optional_columns",
    "read_log",
    "write_log",
]
