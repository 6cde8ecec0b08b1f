"""The Parquet tables' declared column types (docs/data-format.md): the index and the quarantine
table are typed by these, not by what the first row happens to hold, so an empty table, a column
that is null in every row and a GSD written as ``1`` keep the types readers expect."""

from __future__ import annotations

import pyarrow as pa

_STRING, _FLOAT, _INT = pa.string(), pa.float64(), pa.int64()

INDEX_TYPES: dict[str, pa.DataType] = {
    **dict.fromkeys(("key", "shard", "group", "city"), _STRING),
    **dict.fromkeys(("lat", "lon", "cam_x", "cam_y", "gsd", "yaw"), _FLOAT),
    **dict.fromkeys(("pano_name", "sat_name", "same_area", "cross_area"), _STRING),
    **dict.fromkeys(("sat_index", "pano_height", "pano_width", "sat_size"), _INT),
    **dict.fromkeys(("sat_valid_x0", "sat_valid_y0", "sat_valid_x1", "sat_valid_y1", "sat_real_fraction",
                     "src_cam_x", "src_cam_y", "src_gsd", "shift_x_px", "shift_y_px", "camera_height_m"), _FLOAT),
}
BASE_INDEX_COLUMNS = ("key", "shard", "group", "city", "lat", "lon", "cam_x", "cam_y", "gsd", "yaw")  # the contract's
QUARANTINE_TYPES: dict[str, pa.DataType] = dict.fromkeys(("key", "source", "reason", "detail", "stage"), _STRING)


def typed_table(rows: list[dict], types: dict[str, pa.DataType], empty_columns) -> pa.Table:
    """The rows as a table: declared columns get their declared type, others the type their values
    infer; without rows, ``empty_columns`` with their declared types."""
    columns = list(dict.fromkeys(key for row in rows for key in row)) or list(empty_columns)
    arrays = [pa.array([row.get(c) for row in rows], type=types.get(c)) for c in columns]
    return pa.Table.from_arrays(arrays, names=columns)
