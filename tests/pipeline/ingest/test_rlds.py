"""RLDS reader: round trips through real TFRecord fixtures of 9 OXE layouts + the demo, the real Bridge
sample, reading with TensorFlow hidden, and the failure modes (corrupt / truncated / empty / missing
shards, NaN, length mismatch, bad options).

Expected canonical values are computed here from the raw values the fixture wrote (scipy for the
quaternion -> Euler conversion), independently of ``pipeline.ingest.rlds_standardize``.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.errors import BadInput, ConfigError
from pipeline.fixtures.rlds import corrupt_tfrecord, record_offsets, write_rlds
from pipeline.fixtures.rlds_episodes import fixture_episodes
from pipeline.ingest.base import RawEpisode
from pipeline.ingest.rlds import RldsReader
from pipeline.ingest.rlds_standardize import decode_zlib_float32
from pipeline.ingest.tfrecord import _crc_reg_py, crc32c, masked_crc32c
from pipeline.ingest.writer import check_timing
from pipeline.registry import DatasetSpec, load_registry

REAL_BRIDGE = Path(__file__).resolve().parents[3].parent / "shared/data/rlds/bridge_dataset/1.0.0"
if not REAL_BRIDGE.is_dir():
    REAL_BRIDGE = Path("/work/shared/data/rlds/bridge_dataset/1.0.0")
NINE = [
    "fractal20220817_data",
    "kuka",
    "bridge",
    "bridge_dataset",
    "taco_play",
    "jaco_play",
    "berkeley_autolab_ur5",
    "language_table",
    "stanford_hydra_dataset_converted_externally_to_rlds",
    "droid",
]
LENGTHS = [4, 6, 5, 3]
SIZE = (16, 20)
SPLITS = {"bridge_dataset": {"train": 3, "val": 1}}
SHARDED = {"bridge_dataset": 2}  # episodes per shard -> train has 2 shards


@pytest.fixture(scope="module")
def registry():
    return load_registry()


@pytest.fixture(scope="module")
def fixtures(tmp_path_factory):
    out = tmp_path_factory.mktemp("rlds")
    return {
        ds: write_rlds(
            ds, out, 4, LENGTHS, image_size=SIZE, seed=7, split_sizes=SPLITS.get(ds), episodes_per_shard=SHARDED.get(ds)
        )
        for ds in NINE + ["demo_rlds"]
    }


def read_all(reader: RldsReader, source) -> list:
    return [item for unit in reader.list_units(str(source)) for item in reader.read_unit(unit)]


# --- independent expectations ----------------------------------------------------------------------


def stack(steps, *path):
    vals = []
    for s in steps:
        v = s
        for p in path:
            v = v[p]
        vals.append(np.asarray(v, dtype=np.float64).reshape(-1))
    return np.stack(vals)


def euler(q):
    """Quaternion x, y, z, w -> roll, pitch, yaw (scipy: extrinsic xyz)."""
    return Rotation.from_quat(q).as_euler("xyz")


def rel2abs(cmd):
    """+1 close / -1 open / 0 hold -> 1 open / 0 closed; before the first command: the opposite of it."""
    c = np.asarray(cmd).reshape(-1)
    nz = [v for v in c if abs(v) > 0.1]
    state = 1.0 if not nz else (1.0 if nz[0] > 0 else 0.0)
    out = []
    for v in c:
        if v > 0.1:
            state = 0.0
        elif v < -0.1:
            state = 1.0
        out.append(state)
    return np.array(out)[:, None]


def binarize(g):
    g = np.asarray(g).reshape(-1)
    out, nxt = np.zeros_like(g), (1.0 if g[-1] > 0.95 else 0.0)
    for t in range(len(g) - 1, -1, -1):
        nxt = 1.0 if g[t] > 0.95 else 0.0 if g[t] < 0.05 else nxt
        out[t] = nxt
    return out[:, None]


def expected(ds: str, ep: dict) -> dict:
    steps = ep["steps"]
    task = steps[0]["observation"].get("natural_language_instruction", steps[0].get("language_instruction"))
    keep = np.arange(len(steps))
    if ds in ("bridge", "bridge_dataset", "demo_rlds"):
        keep = keep[1:]
        steps = steps[1:]
    o = lambda *p: stack(steps, "observation", *p)  # noqa: E731
    a = lambda *p: stack(steps, "action", *p)  # noqa: E731
    if ds in ("fractal20220817_data", "kuka"):
        pose = o("clip_function_input/base_pose_tool_reached" if ds == "kuka" else "base_pose_tool_reached")
        s = np.hstack([pose[:, :3], euler(pose[:, 3:7]), 1 - o("gripper_closed")])
        act = np.hstack([a("world_vector"), a("rotation_delta"), rel2abs(a("gripper_closedness_action"))])
        task = "" if ds == "kuka" else task
    elif ds == "bridge":
        s, act = o("state"), np.hstack([a("world_vector"), a("rotation_delta"), a("open_gripper")])
    elif ds in ("bridge_dataset", "demo_rlds"):
        raw = stack(steps, "action")
        s, act = o("state"), np.hstack([raw[:, :6], binarize(raw[:, 6])])
    elif ds == "taco_play":
        ro, raw = o("robot_obs"), a("rel_actions_world")
        s = np.hstack([ro[:, :6], np.clip(ro[:, 6:7] / 0.08, 0, 1)])
        act = np.hstack([raw[:, :6], np.clip(raw[:, 6:7], 0, 1)])
    elif ds == "jaco_play":
        pos = o("end_effector_cartesian_pos")
        s = np.hstack([pos[:, :3], euler(pos[:, 3:7]), o("joint_pos")[:, 6:8]])
        act = np.hstack([a("world_vector"), np.zeros((len(steps), 3)), rel2abs(a("gripper_closedness_action"))])
    elif ds == "berkeley_autolab_ur5":
        rs = o("robot_state")
        s = np.hstack([rs[:, 6:9], euler(rs[:, 9:13]), 1 - rs[:, 13:14]])
        act = np.hstack([a("world_vector"), a("rotation_delta"), rel2abs(a("gripper_closedness_action"))])
    elif ds == "language_table":
        codes = [int(c) for c in steps[0]["observation"]["instruction"]]
        task = "".join(chr(c) for c in codes[: codes.index(0)])
        s, act = o("effector_translation"), stack(steps, "action")
    elif ds == "stanford_hydra_dataset_converted_externally_to_rlds":
        st, raw = o("state"), stack(steps, "action")
        s, act, task = np.hstack([st[:, 0:3], st[:, 7:10], st[:, 24:25]]), np.hstack([raw[:, :6], 1 - raw[:, 6:7]]), ""
    elif ds == "droid":
        vel = stack(steps, "action_dict", "cartesian_velocity")
        s = np.hstack([o("cartesian_position"), 1 - o("gripper_position")])
        act = np.hstack([vel, 1 - stack(steps, "action_dict", "gripper_position")])
        moving = np.any(vel != 0, axis=1)
        s, act, keep = s[moving], act[moving], keep[moving]
    else:
        raise AssertionError(ds)
    return {"states": s, "actions": act, "language": task, "keep": keep}


# --- round trips -----------------------------------------------------------------------------------


@pytest.mark.parametrize("ds", NINE + ["demo_rlds"])
def test_round_trip(ds, fixtures, registry):
    spec = registry.get(ds)
    reader = RldsReader(spec)
    units = reader.list_units(str(fixtures[ds]))
    assert units == sorted(units) and all(Path(u).is_absolute() for u in units)
    got = read_all(reader, fixtures[ds])
    truth = fixture_episodes(ds, 4, LENGTHS, image_size=SIZE, seed=7, split_sizes=SPLITS.get(ds))
    want = [(split, i, ep) for split, eps in truth.items() for i, ep in enumerate(eps)]
    assert all(isinstance(e, RawEpisode) for e in got), [e for e in got if isinstance(e, BadInput)]
    assert len(got) == len(want) == sum((SPLITS.get(ds) or {"x": 4}).values())
    got_by_split = {}
    for e in got:
        got_by_split.setdefault(e.split, []).append(e)
    per_shard = SHARDED.get(ds, 10**6)
    for split, i, raw in want:
        e = got_by_split[split][i]
        exp = expected(ds, raw)
        shard = Path(e.source_uri.split("#")[0]).name
        assert e.source_key == f"{split}/{shard}#{i % per_shard}" and e.source_uri.endswith(f"#{i % per_shard}")
        assert f"-{split}." in shard
        n = len(exp["keep"])
        assert e.num_steps == n and e.states.shape[0] == e.actions.shape[0] == n
        assert e.states.dtype == e.actions.dtype == np.float32
        np.testing.assert_allclose(e.states, exp["states"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(e.actions, exp["actions"], atol=1e-5, rtol=0)
        assert e.language == exp["language"]
        np.testing.assert_allclose(e.timestamps, (exp["keep"] - exp["keep"][0]) / spec.control_hz)
        assert e.is_terminal is True
        assert e.extra["rlds"]["raw_num_steps"] == len(raw["steps"])
        json.dumps(e.extra)  # JSON-serialisable metadata
        assert e.extra["rlds"]["dropped_steps"] == len(raw["steps"]) - n
        assert list(e.frames) == spec.cameras
        png = ds == "stanford_hydra_dataset_converted_externally_to_rlds"
        for cam, frames in e.frames.items():
            ref = np.stack([raw["steps"][k]["observation"][cam] for k in exp["keep"]])
            assert frames.dtype == np.uint8 and frames.shape == ref.shape == (n, *SIZE, 3)
            diff = np.abs(frames.astype(int) - ref.astype(int))
            if png:
                assert diff.max() == 0
            else:
                psnr = 10 * np.log10(255.0**2 / max(np.mean(diff.astype(float) ** 2), 1e-9))
                assert diff.mean() < 6.0 and psnr > 24.0, (cam, diff.mean(), psnr)  # JPEG of 16x20 frames
    if ds in ("bridge_dataset", "demo_rlds", "stanford_hydra_dataset_converted_externally_to_rlds", "droid"):
        assert got[0].extra["file_path"].startswith(f"/fixtures/{ds}/")
    if ds == "language_table":
        assert got[3].language == "place the crème brûlée near the bowl"


def test_bridge_gripper_and_drops_exercised(fixtures, registry):
    """The fixture really contains what the standardisation must fix: a zero first step, an in-between
    gripper value, relative gripper commands, idle DROID frames."""
    raw = fixture_episodes("bridge_dataset", 4, LENGTHS, image_size=SIZE, seed=7, split_sizes=SPLITS["bridge_dataset"])
    a = stack(raw["train"][1]["steps"], "action")
    assert not a[0, :6].any() and np.any((a[:, 6] > 0.05) & (a[:, 6] < 0.95))
    frac = fixture_episodes("fractal20220817_data", 4, LENGTHS, image_size=SIZE, seed=7)["train"][1]["steps"]
    assert set(stack(frac, "action", "gripper_closedness_action").ravel()) == {-1.0, 0.0, 1.0}
    droid = RldsReader(registry.get("droid"))
    eps = read_all(droid, fixtures["droid"])
    assert [e.extra["rlds"]["dropped_steps"] for e in eps] == [2, 2, 2, 2]
    e = read_all(RldsReader(registry.get("bridge_dataset")), fixtures["bridge_dataset"])[1]
    assert set(np.unique(e.actions[:, 6])) == {0.0, 1.0}


# --- the real Bridge sample ------------------------------------------------------------------------


def test_real_bridge_sample_read_completely(registry):
    if not REAL_BRIDGE.is_dir():
        pytest.skip(f"real Bridge sample not found at {REAL_BRIDGE}")
    spec = registry.get("bridge_dataset")
    reader = RldsReader(spec)
    units = reader.list_units(str(REAL_BRIDGE.parent))  # a parent holding exactly one version dir
    assert [Path(u).name for u in units] == [
        "bridge_dataset-train.tfrecord-00000-of-00001",
        "bridge_dataset-val.tfrecord-00000-of-00001",
    ]
    eps = [e for u in units for e in reader.read_unit(u)]
    assert all(isinstance(e, RawEpisode) for e in eps), [e for e in eps if isinstance(e, BadInput)]
    assert len(eps) == 50 and sorted({e.split for e in eps}) == ["train", "val"]
    assert len({e.source_key for e in eps}) == 50
    raw_steps = sum(e.extra["rlds"]["raw_num_steps"] for e in eps)
    assert raw_steps == sum(e.num_steps + e.extra["rlds"]["dropped_steps"] for e in eps) == 500
    for e in eps:
        assert e.extra["rlds"]["dropped_steps"] == 1  # only the all-zero first step
        assert e.states.shape == (e.num_steps, 7) and e.actions.shape == (e.num_steps, 7)
        for cam in spec.cameras:
            assert e.frames[cam].shape == (e.num_steps, 64, 64, 3) and e.frames[cam].dtype == np.uint8
        assert e.language and e.extra["file_path"].endswith("out.npy")
        assert set(np.unique(e.actions[:, 6])) <= {0.0, 1.0}
    assert eps[0].language == "put cup from counter or drying rack into sink"
    # cross-check against an independent parse of the first record with TensorFlow's protobuf
    tf = pytest.importorskip("tensorflow")
    data = next(_records(units[0]))
    ex = tf.train.Example.FromString(data)
    state = np.array(ex.features.feature["steps/observation/state"].float_list.value, np.float32).reshape(-1, 7)
    np.testing.assert_array_equal(eps[0].states, state[1:])


def _records(path):
    with open(path, "rb") as f:
        while hdr := f.read(12):
            (n,) = struct.unpack("<Q", hdr[:8])
            yield f.read(n)
            f.read(4)


_HIDE_TF = {
    # reading RLDS needs no TensorFlow: TensorFlow blocked through sys.modules (tfds/etils would misread this entry as
    # "TF loaded"; the reader sets it aside while tfds builds its feature objects)
    "sys_modules_none": 'sys.modules["tensorflow"] = None',
    # TF installed but unimportable (as in a venv without it): an import hook that fails every tensorflow import
    "import_error": """
import importlib.abc, importlib.machinery
class Block(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        if name == "tensorflow" or name.startswith("tensorflow."):
            return importlib.machinery.ModuleSpec(name, self)
    def create_module(self, spec):
        raise ImportError("tensorflow is hidden in this test")
    def exec_module(self, module):
        raise ImportError("tensorflow is hidden in this test")
sys.meta_path.insert(0, Block())
""",
}


@pytest.mark.parametrize("mode", sorted(_HIDE_TF))
def test_reads_without_tensorflow(mode, fixtures):
    """A subprocess with TensorFlow hidden reads every fixture layout (and the real sample) completely."""
    sources = [(ds, str(v)) for ds, v in fixtures.items()]
    if REAL_BRIDGE.is_dir():
        sources.append(("bridge_dataset", str(REAL_BRIDGE)))
    code = (
        "import sys\n"
        + _HIDE_TF[mode]
        + textwrap.dedent(f"""
        from pipeline.ingest.rlds import RldsReader
        from pipeline.registry import load_registry
        reg, n = load_registry(), 0
        for ds, src in {sources!r}:
            r = RldsReader(reg.get(ds))
            for u in r.list_units(src):
                for e in r.read_unit(u):
                    assert not hasattr(e, "reason"), e
                    assert all(f.ndim == 4 for f in e.frames.values())
                    n += 1
        assert sys.modules.get("tensorflow") is None, "tensorflow got imported"
        print("episodes", n)
    """)
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=Path(__file__).resolve().parents[3],
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert int(res.stdout.split()[-1]) == 4 * len(fixtures) + (50 if REAL_BRIDGE.is_dir() else 0)


# --- failure modes ---------------------------------------------------------------------------------


def _copy_version_dir(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / src.parent.name / src.name
    shutil.copytree(src, dst)
    return dst


def test_corrupt_record_keeps_good_episodes(fixtures, registry, tmp_path):
    vdir = _copy_version_dir(fixtures["fractal20220817_data"], tmp_path)
    reader = RldsReader(registry.get("fractal20220817_data"))
    (shard,) = reader.list_units(str(vdir))
    offsets = record_offsets(shard)
    assert len(offsets) == 4
    corrupt_tfrecord(shard, offsets[2][0] + 12 + offsets[2][1] // 2)  # a byte in record 2's data
    items = list(reader.read_unit(shard))
    assert [type(i).__name__ for i in items] == ["RawEpisode", "RawEpisode", "BadInput", "BadInput"]
    bad, lost = items[2], items[3]
    assert bad.reason == lost.reason == "corrupt_tfrecord" and Path(shard).name in bad.message
    assert f"byte offset {offsets[2][0]}" in bad.message and "data CRC32C" in bad.message
    assert bad.episode == f"train/{Path(shard).name}#2" and bad.path == shard
    assert lost.episode == f"train/{Path(shard).name}#3" and f"byte offset {offsets[2][0]}" in lost.message
    # a broken length field is caught by the length CRC; every later episode of the shard is accounted for
    corrupt_tfrecord(shard, offsets[1][0] + 3)
    items = list(reader.read_unit(shard))
    assert [getattr(i, "reason", "ok") for i in items] == ["ok"] + ["corrupt_tfrecord"] * 3
    assert "length CRC32C" in items[1].message and [i.episode[-2:] for i in items[1:]] == ["#1", "#2", "#3"]


def test_truncated_shard(fixtures, registry, tmp_path):
    vdir = _copy_version_dir(fixtures["jaco_play"], tmp_path)
    reader = RldsReader(registry.get("jaco_play"))
    (shard,) = reader.list_units(str(vdir))
    offsets = record_offsets(shard)
    os.truncate(shard, offsets[3][0] + 40)  # mid-record
    items = list(reader.read_unit(shard))
    assert [type(i).__name__ for i in items] == ["RawEpisode"] * 3 + ["BadInput"]
    assert items[-1].reason == "corrupt_tfrecord" and "truncated" in items[-1].message
    assert f"byte offset {offsets[3][0]}" in items[-1].message
    os.truncate(shard, offsets[3][0])  # on a record boundary
    items = list(reader.read_unit(shard))
    assert len(items) == 4 and items[-1].reason == "corrupt_tfrecord" and "3 of 4 episodes" in items[-1].message


def test_zero_byte_and_missing_shard(fixtures, registry, tmp_path):
    vdir = _copy_version_dir(fixtures["bridge_dataset"], tmp_path)
    reader = RldsReader(registry.get("bridge_dataset"))
    units = reader.list_units(str(vdir))
    assert len(units) == 3  # train 2 shards + val 1
    open(units[0], "wb").close()
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(units[0]))
    assert exc.value.reason == "zero_byte" and Path(units[0]).name in exc.value.message
    os.remove(units[1])
    assert reader.list_units(str(vdir)) == units  # still listed: dataset_info names it
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(units[1]))
    assert exc.value.reason == "missing_file" and Path(units[1]).name in exc.value.message


def _rewrite_record(shard: str, index: int, edit) -> None:
    """Apply ``edit(tf.train.Example)`` to one record and write it back with valid TFRecord CRCs."""
    tf = pytest.importorskip("tensorflow")
    recs = list(_records(shard))
    ex = tf.train.Example.FromString(recs[index])
    edit(ex)
    recs[index] = ex.SerializeToString()
    with open(shard, "wb") as f:
        for data in recs:
            hdr = struct.pack("<Q", len(data))
            f.write(hdr + struct.pack("<I", masked_crc32c(hdr)) + data + struct.pack("<I", masked_crc32c(data)))


def test_nan_state_and_length_mismatch(fixtures, registry, tmp_path):
    vdir = _copy_version_dir(fixtures["stanford_hydra_dataset_converted_externally_to_rlds"], tmp_path)
    reader = RldsReader(registry.get("stanford_hydra_dataset_converted_externally_to_rlds"))
    (shard,) = reader.list_units(str(vdir))

    def nan_state(ex):
        ex.features.feature["steps/observation/state"].float_list.value[27 + 1] = float("nan")  # step 1, y

    def drop_frame(ex):
        del ex.features.feature["steps/observation/wrist_image"].bytes_list.value[-1]

    _rewrite_record(shard, 0, nan_state)
    _rewrite_record(shard, 2, drop_frame)
    items = list(reader.read_unit(shard))
    assert [getattr(i, "reason", "ok") for i in items] == ["non_finite", "ok", "length_mismatch", "ok"]
    assert "step 1" in items[0].message and items[0].episode == f"train/{Path(shard).name}#0"
    assert "wrist_image" in items[2].message


def test_dropped_idle_steps_are_no_time_jump(registry, tmp_path):
    """RLDS steps carry no clock (step time = index / control_hz): the holes drop_zero_action_steps leaves
    are this reader's own doing, so the store writer's jump check must not quarantine them."""
    spec = registry.get("droid")
    vdir = write_rlds("droid", tmp_path, 1, 16, image_size=SIZE, seed=7)
    (shard,) = RldsReader(spec).list_units(str(vdir))

    def idle(ex):  # steps 3..9 stand still (velocity 0): dropped, as OpenVLA drops DROID's idle frames
        v = ex.features.feature["steps/action_dict/cartesian_velocity"].float_list.value
        for i in range(3 * 6, 10 * 6):
            v[i] = 0.0

    _rewrite_record(shard, 0, idle)
    (ep,) = list(RldsReader(spec).read_unit(shard))
    assert np.diff(ep.timestamps).max() * spec.control_hz == pytest.approx(8.0)  # step 2 -> step 10
    assert 8.0 > spec.timing.max_gap_periods
    check_timing(ep, spec, spec.control_hz, spec.control_hz)  # accepted: no clock to have jumped
    ep.measured_time = True  # the same times read from a source's clock are a jump
    with pytest.raises(BadInput) as exc:
        check_timing(ep, spec, spec.control_hz, spec.control_hz)
    assert exc.value.reason == "time_gap" and str(shard) in exc.value.message


def test_missing_camera_key_fails_the_unit(fixtures, registry):
    spec = registry.get("jaco_play").model_copy(update={"cameras": ["image", "no_such_camera"]})
    reader = RldsReader(spec)
    with pytest.raises(BadInput) as exc:
        list(reader.read_unit(reader.list_units(str(fixtures["jaco_play"]))[0]))
    assert exc.value.reason == "missing_key" and "no_such_camera" in exc.value.message


# --- options, listing, CRC -------------------------------------------------------------------------


def _spec(reader: dict) -> DatasetSpec:
    return DatasetSpec(
        dataset_id="my_rlds",
        index=999,
        kind="robot",
        source_format="rlds",
        control_hz=10,
        embodiment="x",
        cameras=["image"],
        reader=reader,
    )


@pytest.mark.parametrize(
    "reader, field",
    [
        ({"stat": []}, "my_rlds.reader.stat"),
        ({"state": [{"key": "observation/state", "slice": [3, 1]}]}, "my_rlds.reader.state.0"),
        ({"state": [{"key": "observation/x", "const": 1.0}]}, "my_rlds.reader.state.0"),
        ({"language": "obs:foo"}, "my_rlds.reader"),
        ({"action": [{"key": "action", "gripper": {"open_value": 1, "closed_value": 1}}]}, "my_rlds.reader.action"),
        ({"image_keys": {"wrist": "wrist_image"}}, "my_rlds.reader.image_keys"),
    ],
)
def test_options_are_validated(reader, field):
    with pytest.raises(ConfigError) as exc:
        RldsReader(_spec(reader))
    assert exc.value.field.startswith(field) and "my_rlds" in str(exc.value)


def test_every_registry_rlds_entry_has_valid_options(registry):
    rlds = [d for d in registry.datasets.values() if d.source_format == "rlds"]
    assert len(rlds) >= 20
    for spec in rlds:
        RldsReader(spec)


def test_list_units_source_forms(fixtures, registry, tmp_path):
    reader = RldsReader(registry.get("bridge_dataset"))
    vdir = fixtures["bridge_dataset"]
    units = reader.list_units(str(vdir))
    assert reader.list_units(str(vdir.parent)) == units == reader.list_units(str(vdir.parent.parent / "bridge_dataset"))
    assert [Path(u).name for u in units] == [
        "bridge_dataset-train.tfrecord-00000",
        "bridge_dataset-train.tfrecord-00001",
        "bridge_dataset-val.tfrecord-00000",
    ]
    with pytest.raises(ConfigError):
        reader.list_units(str(vdir.parent.parent))  # holds many version dirs
    with pytest.raises(BadInput):
        reader.list_units(str(tmp_path / "nope"))
    clone = pickle.loads(pickle.dumps(reader))  # Ray ships readers to workers
    assert len(list(clone.read_unit(units[-1]))) == 1


def test_crc32c():
    assert crc32c(b"123456789") == 0xE3069283
    rng = np.random.default_rng(0)
    for n in (0, 1, 5, 4095, 4096, 70001):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert crc32c(data) == _crc_reg_py(data, 0xFFFFFFFF) ^ 0xFFFFFFFF
    # the masked CRC of a real TFRecord header matches the stored one
    shard = next(REAL_BRIDGE.glob("*.tfrecord*"), None)
    if shard is not None:
        hdr = shard.read_bytes()[:12]
        assert masked_crc32c(hdr[:8]) == struct.unpack("<I", hdr[8:])[0]


def test_zlib_float32_decode():
    raw = np.array([zlib.compress(np.arange(7, dtype=np.float32).tobytes())] * 2, dtype=object)
    np.testing.assert_array_equal(decode_zlib_float32(raw, 2), np.tile(np.arange(7, dtype=np.float32), (2, 1)))
    floats = np.ones((2, 7), np.float32)
    assert decode_zlib_float32(floats, 2) is floats


def test_fixture_writer_is_deterministic(tmp_path):
    a = write_rlds("demo_rlds", tmp_path / "a", 2, 5, image_size=16, seed=3)
    b = write_rlds("demo_rlds", tmp_path / "b", 2, 5, image_size=16, seed=3)
    c = write_rlds("demo_rlds", tmp_path / "c", 2, 5, image_size=16, seed=4)
    name = "demo_rlds-train.tfrecord-00000"
    assert (a / name).read_bytes() == (b / name).read_bytes() != (c / name).read_bytes()
    assert (a / "features.json").read_text() == (c / "features.json").read_text()
