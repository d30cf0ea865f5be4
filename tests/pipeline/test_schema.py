import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline import schema
from pipeline.errors import SchemaError

ALL = [
    "episode",
    "step",
    "quarantine",
    "quality",
    "segment",
    "shard_sample",
    "latent_label",
    "mixture_manifest",
    "run_record",
]


@pytest.mark.parametrize("sid", ALL)
def test_every_schema_loads_with_a_version(sid):
    s = schema.load(sid)
    assert s.id == sid and s.major >= 1 and len(s.arrow) > 3


def test_parse_nested_types():
    t = schema.parse_type("list<struct<camera: string, start_s: float64, n: list<int16>>>")
    assert t == pa.list_(pa.struct([("camera", pa.string()), ("start_s", pa.float64()), ("n", pa.list_(pa.int16()))]))
    with pytest.raises(ValueError, match="unknown type 'float128'"):
        schema.parse_type("float128")


def _step_rows():
    return [
        dict(
            dataset_id="d",
            episode_id="e",
            step_index=i,
            timestamp=i / 5,
            state=[1.0, 2.0],
            action=None,
            is_first=i == 0,
            is_last=i == 2,
            is_terminal=False,
        )
        for i in range(3)
    ]


def test_write_stamps_metadata_and_reads_back(tmp_path):
    uri = str(tmp_path / "s.parquet")
    schema.write(schema.table_from_rows(_step_rows(), "step", "test"), uri, "step")
    meta = pq.read_schema(uri).metadata
    assert meta[b"villax.schema"] == b"step" and meta[b"villax.schema_version"] == b"1.0"
    t = schema.read(uri, "step")
    assert t.column("step_index").to_pylist() == [0, 1, 2]
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_errors_name_source_column_and_problem(tmp_path):
    rows = _step_rows()
    rows[1]["step_index"] = "one"
    with pytest.raises(SchemaError, match=r"src: column 'step_index'"):
        schema.table_from_rows(rows, "step", "src")
    rows = _step_rows()
    rows[0]["typo_column"] = 1
    with pytest.raises(SchemaError, match="typo_column"):
        schema.table_from_rows(rows, "step", "src")
    t = schema.table_from_rows(_step_rows(), "step", "src").drop_columns(["timestamp"])
    with pytest.raises(SchemaError, match="column 'timestamp': missing"):
        schema.validate(t, "step", "f.parquet")
    t = schema.table_from_rows(_step_rows(), "step", "src")
    t = t.set_column(
        t.schema.get_field_index("dataset_id"), pa.field("dataset_id", pa.string()), pa.array([None, "d", "d"])
    )
    with pytest.raises(SchemaError, match="1 null value"):
        schema.validate(t, "step", "f.parquet")


def test_reader_accepts_older_minor_and_refuses_newer(tmp_path, monkeypatch):
    uri = str(tmp_path / "s.parquet")
    t = schema.table_from_rows(_step_rows(), "step", "x")
    pq.write_table(t.replace_schema_metadata({b"villax.schema": b"step", b"villax.schema_version": b"1.0"}), uri)
    # Pretend the code moved on to 1.1 with an added nullable column: the 1.0 file still reads.
    base = schema.load("step")
    speed = pa.field("speed", pa.float32(), nullable=True)
    newer = schema.VersionedSchema("step", "1.1", base.arrow.append(speed), {"speed": "1.1"})
    monkeypatch.setattr(schema, "load", lambda sid: newer if sid == "step" else base)
    got = schema.read(uri, "step")
    assert got.column("speed").null_count == 3
    pq.write_table(t.replace_schema_metadata({b"villax.schema": b"step", b"villax.schema_version": b"1.2"}), uri)
    with pytest.raises(SchemaError, match="version 1.2 is not readable"):
        schema.read(uri, "step")
    pq.write_table(t.replace_schema_metadata({b"villax.schema": b"episode", b"villax.schema_version": b"1.0"}), uri)
    with pytest.raises(SchemaError, match="holds schema 'episode'"):
        schema.read(uri, "step")


def test_validate_record_for_json_documents():
    rec = dict(
        sample_key="k",
        mixture="m",
        split="train",
        dataset_id="d",
        dataset_index=3,
        control_hz=5.0,
        stride=2,
        language="pick",
        has_proprio=True,
        episode_id="e",
        segment_index=0,
        frame_indices=[0, 2, 4],
        state_dim=7,
        action_dim=7,
    )
    assert schema.validate_record(rec, "shard_sample", "s.json")["frame_indices"] == [0, 2, 4]
    with pytest.raises(SchemaError, match="dataset_index"):
        schema.validate_record({**rec, "dataset_index": "three"}, "shard_sample", "s.json")
    json.dumps(rec)
