"""index.parquet and quarantine.parquet carry declared types (pipeline.storage.tables), whatever the rows hold."""

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.prepare.job import write_table
from pipeline.storage.tables import BASE_INDEX_COLUMNS, INDEX_TYPES, QUARANTINE_TYPES
from tests.conftest import run_prepare, small_config


def test_an_empty_index_and_quarantine_keep_their_types(tmp_path):
    write_table(tmp_path / "index.parquet", [], INDEX_TYPES, BASE_INDEX_COLUMNS)
    write_table(tmp_path / "quarantine.parquet", [], QUARANTINE_TYPES, QUARANTINE_TYPES)
    index = pq.read_schema(tmp_path / "index.parquet")
    assert index.names == list(BASE_INDEX_COLUMNS)
    assert index.field("lat").type == pa.float64() and index.field("key").type == pa.string()
    assert pq.read_schema(tmp_path / "quarantine.parquet").names == ["key", "source", "reason", "detail", "stage"]


def test_a_whole_number_setting_and_a_null_column_keep_the_declared_types(tmp_path):
    rows = [{"key": "a", "gsd": 1, "sat_size": 630, "camera_height_m": None, "extra": 2.5}]
    write_table(tmp_path / "index.parquet", rows, INDEX_TYPES, BASE_INDEX_COLUMNS)
    schema = pq.read_schema(tmp_path / "index.parquet")
    assert schema.field("gsd").type == pa.float64()  # written as 1, read as a float, as every other row
    assert schema.field("camera_height_m").type == pa.float64()  # all null, still a float column
    assert schema.field("sat_size").type == pa.int64() and schema.field("extra").type == pa.float64()


def test_a_prepared_index_has_the_declared_types(vigor_world, tmp_path):
    run_prepare(vigor_world, tmp_path / "out", small_config())
    schema = pq.read_schema(tmp_path / "out" / "index.parquet")
    for name in schema.names:
        if name in INDEX_TYPES:
            assert schema.field(name).type == INDEX_TYPES[name], name
