import pytest

from pipeline.errors import ConfigError
from pipeline.registry import load_registry

PAPER_TABLE = [
    "fractal20220817_data",
    "agibot_world_beta",
    "kuka",
    "bridge",
    "taco_play",
    "jaco_play",
    "berkeley_autolab_ur5",
    "language_table",
    "stanford_hydra_dataset_converted_externally_to_rlds",
    "nyu_franka_play_dataset_converted_externally_to_rlds",
    "furniture_bench_dataset_converted_externally_to_rlds",
    "austin_sailor_dataset_converted_externally_to_rlds",
    "austin_sirius_dataset_converted_externally_to_rlds",
    "bc_z",
    "dlr_edan_shared_control_converted_externally_to_rlds",
    "cmu_stretch",
    "fmb",
    "dobbe",
    "droid",
    "ego4d",
    "egopat3d",
    "egtea_gaze_plus",
    "epic_kitchens_100",
    "ho_cap",
    "hoi4d",
    "holoassist",
    "rh20t",
    "something_something_v2",
]


def test_packaged_registry_covers_the_paper_mixture_with_unique_indices():
    reg = load_registry()
    for d in PAPER_TABLE:
        assert d in reg, d
    idx = [s.index for s in reg.datasets.values()]
    assert len(idx) == len(set(idx))


@pytest.mark.parametrize(
    "dataset,hz,k",
    [
        ("fractal20220817_data", 3, 1),
        ("bridge", 5, 2),
        ("kuka", 10, 3),
        ("taco_play", 15, 5),
        ("agibot_world_beta", 30, 10),
    ],
)
def test_control_hz_and_derived_stride(dataset, hz, k):
    spec = load_registry().get(dataset)
    assert spec.control_hz == hz and spec.frame_stride == k


def test_user_registry_adds_datasets_and_errors_name_file_and_field(tmp_path):
    f = tmp_path / "mine.yaml"
    arm = "dataset_id: my_arm, kind: robot, source_format: mcap, embodiment: x"
    f.write_text(f"datasets:\n  - {{{arm}, index: 5000, control_hz: 20, stride: 4}}\n")
    reg = load_registry([f])
    assert reg.get("my_arm").frame_stride == 4
    f.write_text(f"datasets:\n  - {{{arm}, index: 0, control_hz: 20}}\n")
    with pytest.raises(
        ConfigError, match=r"mine.yaml: field 'my_arm.index': index 0 is already used by 'fractal20220817_data'"
    ):
        load_registry([f])
    f.write_text(f"datasets:\n  - {{{arm}, index: 5001, control_hz: -1}}\n")
    with pytest.raises(ConfigError, match=r"datasets\[0\] \(my_arm\).control_hz"):
        load_registry([f])
    f.write_text("datasets: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_registry([f])
    with pytest.raises(ConfigError, match="unknown dataset 'fractal'.*fractal20220817_data"):
        load_registry().get("fractal")
