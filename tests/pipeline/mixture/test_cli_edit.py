import yaml
from typer.testing import CliRunner

from pipeline.cli.mixture import app as mixture_app
from pipeline.mixture.spec import load_spec
from pipeline.registry import load_registry

runner = CliRunner()
REG = load_registry()

SPEC = """\
# my mixture: comments must survive edits
name: mine
weights_sum: 100   # percent
seed: 3
datasets:
  # robots
  - {dataset_id: kuka, weight: 40}   # QT-Opt
  - dataset_id: bridge
    weight: 35
    fraction: 0.5   # half of it
  # humans
  - {dataset_id: ego4d, weight: 25}
image: {size: [64, 64], encoding: png}
"""


def _write(tmp_path, text=SPEC):
    p = tmp_path / "mine.yaml"
    p.write_text(text)
    return p


def _run(*args):
    return runner.invoke(mixture_app, [str(a) for a in args])


def test_set_weight_keeps_comments_and_refuses_a_broken_sum(tmp_path):
    p = _write(tmp_path)
    r = _run("set-weight", p, "kuka", 30)
    assert r.exit_code == 1 and "weights sum to 90, declared 100" in r.output
    assert p.read_text() == SPEC  # nothing written
    r = _run("set-weight", p, "kuka", 30, "--renormalize")
    assert r.exit_code == 0, r.output
    new = p.read_text()
    for line in (
        "# my mixture: comments must survive edits",
        "weights_sum: 100   # percent",
        "  # robots",
        "  - {dataset_id: kuka, weight: 30}   # QT-Opt",
        "    fraction: 0.5   # half of it",
        "  # humans",
        "image: {size: [64, 64], encoding: png}",
    ):
        assert line in new.splitlines(), line
    s = load_spec(p, REG)
    w = {e.dataset_id: e.weight for e in s.datasets}
    assert w["kuka"] == 30 and abs(sum(w.values()) - 100) < 1e-4
    assert abs(w["bridge"] / w["ego4d"] - 35 / 25) < 1e-5  # others scaled together
    assert len(new.splitlines()) == len(SPEC.splitlines())


def test_add_and_remove_round_trip(tmp_path):
    p = _write(tmp_path)
    r = _run("add", p, "hoi4d", 10, "--fraction", 0.5, "--camera", "ego", "--renormalize")
    assert r.exit_code == 0, r.output
    s = load_spec(p, REG)
    assert [e.dataset_id for e in s.datasets] == ["kuka", "bridge", "ego4d", "hoi4d"]
    assert s.entry("hoi4d").fraction == 0.5 and s.entry("hoi4d").cameras == ["ego"]
    assert "  - {dataset_id: hoi4d, weight: 10, fraction: 0.5, cameras: [ego]}" in p.read_text().splitlines()
    r = _run("remove", p, "hoi4d", "--renormalize")
    assert r.exit_code == 0, r.output
    s = load_spec(p, REG)
    assert [e.dataset_id for e in s.datasets] == ["kuka", "bridge", "ego4d"]
    assert abs(sum(e.weight for e in s.datasets) - 100) < 1e-4
    assert "  # humans" in p.read_text() and "hoi4d" not in p.read_text()


def test_add_block_style_and_errors(tmp_path):
    p = _write(tmp_path, yaml.safe_dump(dict(name="b", datasets=[dict(dataset_id="kuka", weight=1)]), sort_keys=False))
    assert _run("add", p, "bc_z", 2, "--stride", 3).exit_code == 0
    assert yaml.safe_load(p.read_text())["datasets"][1] == dict(dataset_id="bc_z", weight=2, stride=3)
    r = _run("add", p, "not_a_dataset", 1)
    assert r.exit_code == 1 and "unknown dataset 'not_a_dataset'" in r.output
    r = _run("remove", p, "ego4d")
    assert r.exit_code == 1 and "no dataset 'ego4d'" in r.output
    r = _run("set-weight", "builtin:quickstart", "demo_ego", 1)
    assert r.exit_code == 1 and "read-only" in r.output


def test_validate_show_diff(tmp_path):
    p = _write(tmp_path)
    r = _run("validate", "builtin:villax_pretrain", "builtin:villax_ablation", p)
    assert r.exit_code == 0 and r.output.count("ok:") == 3, r.output
    r = _run("show", "builtin:villax_pretrain")
    assert r.exit_code == 0
    row = next(line for line in r.output.splitlines() if line.startswith("ego4d "))
    assert "21.46" in row and "30" in row and " 10 " in row  # weight, Hz, K
    q = tmp_path / "other.yaml"
    q.write_text(
        SPEC.replace("weight: 40", "weight: 30").replace("weight: 25", "weight: 35").replace("seed: 3", "seed: 4")
    )
    r = _run("diff", p, q)
    assert r.exit_code == 0
    assert "~ seed: 3 -> 4" in r.output and "~ kuka: weight 40.0 -> 30.0, share 40.00% -> 30.00%" in r.output
    assert "bridge" not in r.output
    r = _run("show", p, "--json")
    assert r.exit_code == 0 and '"dataset": "kuka"' in r.output
