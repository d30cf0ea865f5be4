import pytest

from pipeline.errors import ConfigError
from pipeline.mixture.spec import load_spec, parse_spec
from pipeline.registry import load_registry

REG = load_registry()

# villa-X Table 5 (percent), registry ids
TABLE5 = {
    "fractal20220817_data": 9.70,
    "agibot_world_beta": 20.0,
    "kuka": 1.97,
    "bridge": 5.47,
    "taco_play": 0.76,
    "jaco_play": 0.12,
    "berkeley_autolab_ur5": 0.31,
    "language_table": 0.11,
    "stanford_hydra_dataset_converted_externally_to_rlds": 1.61,
    "nyu_franka_play_dataset_converted_externally_to_rlds": 0.22,
    "furniture_bench_dataset_converted_externally_to_rlds": 0.63,
    "austin_sailor_dataset_converted_externally_to_rlds": 0.57,
    "austin_sirius_dataset_converted_externally_to_rlds": 0.45,
    "bc_z": 3.47,
    "dlr_edan_shared_control_converted_externally_to_rlds": 0.01,
    "cmu_stretch": 0.04,
    "fmb": 0.73,
    "dobbe": 0.37,
    "droid": 3.46,
    "ego4d": 21.46,
    "egopat3d": 0.94,
    "egtea_gaze_plus": 0.89,
    "epic_kitchens_100": 6.95,
    "ho_cap": 0.63,
    "hoi4d": 1.99,
    "holoassist": 4.77,
    "rh20t": 5.56,
    "something_something_v2": 6.82,
}


def test_shipped_pretrain_mixture_is_the_papers_table():
    s = load_spec("builtin:villax_pretrain", REG)
    assert {e.dataset_id: e.weight for e in s.datasets} == TABLE5
    assert s.clip_frames == 8 and s.image.size == (224, 224) and s.weights_sum == 100
    shares = s.shares()
    assert abs(shares["ego4d"] - 21.46 / 100.01) < 1e-12


def test_shipped_ablation_mixture():
    s = load_spec("builtin:villax_ablation", REG)
    assert [(e.dataset_id, e.fraction) for e in s.datasets] == [
        ("fractal20220817_data", 0.1),
        ("bridge", 0.1),
        ("something_something_v2", 1.0),
    ]
    assert s.weighting == "by_size"


@pytest.mark.parametrize("name", ["villax_pretrain", "villax_ablation", "quickstart"])
def test_shipped_mixtures_validate_against_registry(name):
    s = load_spec(f"builtin:{name}", REG)
    for e in s.datasets:
        assert e.dataset_id in REG


BASE = "name: m\n"


@pytest.mark.parametrize(
    "text,field,words",
    [
        (
            BASE + "datasets: [{dataset_id: kuka, weight: -1}]",
            "datasets[0] (kuka).weight",
            "greater than or equal to 0",
        ),
        (BASE + "datasets: [{dataset_id: kukaa, weight: 1}]", "datasets[0].dataset_id", "unknown dataset 'kukaa'"),
        (
            BASE + "weights_sum: 100\ndatasets: [{dataset_id: kuka, weight: 60}, {dataset_id: bc_z, weight: 30}]",
            "weights_sum",
            "weights sum to 90, declared 100",
        ),
        (
            BASE + "datasets: [{dataset_id: kuka, weight: 1}, {dataset_id: kuka, weight: 2}]",
            "datasets[1] (kuka).dataset_id",
            "twice",
        ),
        (BASE + "image: {encoding: webp}\ndatasets: [{dataset_id: kuka, weight: 1}]", "image.encoding", "jpeg"),
        (
            BASE + "datasets: [{dataset_id: kuka, weight: 1, fraction: 0}]",
            "datasets[0] (kuka).fraction",
            "greater than 0",
        ),
        (BASE + "datasets: [{dataset_id: kuka, weight: 1, strid: 2}]", "datasets[0] (kuka).strid", "Extra inputs"),
        (
            BASE + "total_clips: lots\ndatasets: [{dataset_id: kuka, weight: 1}]",
            "total_clips",
            "'auto' or a positive integer",
        ),
        (BASE + "split: {train: 0.9, val: 0.2}\ndatasets: [{dataset_id: kuka, weight: 1}]", "split", "must be 1"),
        (BASE + "datasets: [{dataset_id: kuka, weight: 0}]", "datasets[].weight", "all weights are 0"),
        (BASE + "datasets: []", "datasets", "non-empty"),
        (
            BASE + "datasets: [{dataset_id: jaco_play, weight: 1, cameras: [wrist]}]",
            "datasets[0] (jaco_play).cameras",
            "none of",
        ),
    ],
)
def test_validation_errors_name_the_field(text, field, words):
    with pytest.raises(ConfigError) as e:
        parse_spec(text, "my.yaml", REG)
    assert e.value.path == "my.yaml" and e.value.field == field, str(e.value)
    assert words in e.value.problem, str(e.value)


def test_tolerance_and_unknown_builtin():
    text = BASE + "weights_sum: 100\nweights_tolerance: 0.02\ndatasets: [{dataset_id: kuka, weight: 100.01}]"
    assert parse_spec(text, "m.yaml", REG).weights_sum == 100
    with pytest.raises(ConfigError, match="no builtin mixture 'nope'"):
        load_spec("builtin:nope", REG)
