"""Input and output: the symslide log format."""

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

__all__ = [
    "FORMAT",
    "OPTIONAL_COLUMN_PATTERNS",
    "QUATERNION_TOLERANCE",
    "REQUIRED_COLUMNS",
    "WHEEL_COLUMN_PREFIXES",
    "Log",
    "LogError",
    "optional_columns",
    "read_log",
    "write_log",
]
