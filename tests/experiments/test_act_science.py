"""The ACT science experiment (experiments/act_science.py) at its smoke size, and the world it writes.

* ``test_world_store_holds_the_simulated_episodes`` (seconds): the store the experiment writes holds the
  world's episodes as simulated: actions and states step for step, the MP4 frames within H.264's loss,
  every episode kept whole by the committed quality results, the registry's strides and rates.
* ``test_script_smoke_runs_every_condition`` (~45 s on 2 cores): ``--smoke`` runs the whole chain
  (store -> mixture -> LAM -> three label sets through the labelling stage -> ACT pretrain / finetune ->
  held-out L1) and prints the table with every control row, one HOLDS / does NOT hold line per claim
  and the CPU. At 4 training steps nothing is learnt, so which way a claim goes is not asserted.
"""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from experiments import act_science
from experiments.act.labels import LABEL_SETS
from experiments.act.report import ROW_NAMES
from experiments.act.world import CAMERA, _episode, write_world
from experiments.hardware import cpu_model
from experiments.lam.synthetic import EMBODIMENTS, GOAL_RGB
from pipeline import quality
from pipeline.frames import read_episode_frames
from pipeline.query import collect, open_label_codes
from pipeline.registry import load_registry
from pipeline.store import EpisodeStore

SMOKE_EPISODES = {"synth_arm_a": 3, "synth_arm_b": 3, "synth_human": 3, "synth_arm_c": 6}


def test_world_store_holds_the_simulated_episodes(tmp_path):
    root = str(tmp_path / "store")
    doc = write_world(root, {"synth_arm_b": 2, "synth_human": 1}, seed=3, frames=5, size=32, distractors=False)
    assert write_world(root, {"synth_arm_b": 2, "synth_human": 1}, 3, 5, 32, False) == doc  # once per settings
    store, reg = EpisodeStore(root), load_registry()
    eps = store.episodes("synth_arm_b").to_pylist()
    assert len(eps) == 2 and doc["datasets"]["synth_arm_b"] == {"episodes": 2, "steps": 2 * 4 * 4}
    spec, emb = reg.get("synth_arm_b"), EMBODIMENTS["synth_arm_b"]
    assert spec.frame_stride == emb.stride and spec.control_hz == emb.control_hz
    steps = store.steps("synth_arm_b")
    for ep in eps:
        assert ep["num_steps"] == 16 and ep["cameras"] == [CAMERA] and ep["dataset_index"] == spec.index
        raw = _episode("synth_arm_b", 3, int(ep["source_key"].split("-e")[1]), 5, 32, False, True)
        mine = steps.filter(np.asarray(steps["episode_id"].to_pylist()) == ep["episode_id"]).sort_by("step_index")
        np.testing.assert_allclose(np.asarray(mine["action"].to_pylist()), raw.actions, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(np.asarray(mine["state"].to_pylist()), raw.states, rtol=1e-6, atol=1e-6)
        frames = read_episode_frames(ep).astype(np.float32)
        assert frames.shape == raw.frames[CAMERA].shape
        assert np.abs(frames - raw.frames[CAMERA]).mean() < 6  # H.264 at crf 18
    # --distractors: the same episodes (actions, states) under a moving texture, shake and light
    moved = _episode("synth_arm_b", 3, 0, 5, 32, True, True)
    plain = _episode("synth_arm_b", 3, 0, 5, 32, False, True)
    assert np.array_equal(moved.actions, plain.actions) and np.array_equal(moved.states, plain.states)
    assert np.abs(moved.frames[CAMERA].astype(float) - plain.frames[CAMERA]).mean() > 10
    # the waypoint marker: the same episode, a few pixels of its colour more, where no body hides it
    hidden = _episode("synth_arm_b", 3, 0, 5, 32, False, False)
    assert np.array_equal(hidden.actions, plain.actions)
    marker = [np.all(np.abs(f.frames[CAMERA].astype(int) - GOAL_RGB) < 30, -1).sum(-1).sum(-1) for f in (plain, hidden)]
    assert marker[1].max() == 0 and (marker[0] > 0).mean() > 0.5, marker
    kept = quality.kept_segments(root, "synth_human").to_pylist()
    human = store.episodes("synth_human").to_pylist()[0]
    assert [(s["start_step"], s["end_step"]) for s in kept] == [(0, human["num_steps"])] and not human["has_action"]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, ray_cluster):
    tmp = tmp_path_factory.mktemp("act-smoke")
    out, printed = tmp / "results.json", io.StringIO()
    with contextlib.redirect_stdout(printed):
        results = act_science.main(["--out", str(tmp / "run"), "--smoke", "--json", str(out)])
    return tmp, results, json.loads(out.read_text()), printed.getvalue()


@pytest.mark.slow
def test_script_smoke_runs_every_condition(smoke_run):
    tmp, results, doc, printed = smoke_run
    assert "| predict the mean (zero_l1) |" in printed
    for name in ROW_NAMES.values():  # the controls (no pretraining; untrained LAM; no labels) and ours
        assert f"| {name} |" in printed, printed
    claims = [line for line in printed.splitlines() if line.startswith(("- HOLDS: ", "- does NOT hold: "))]
    assert len(claims) == 4 and all("1/1 seeds" in c or "0/1 seeds" in c for c in claims), printed
    assert "the finetune learns" in claims[0]  # the precondition comes first
    assert "(point estimate)" in printed and "(one draw)" in printed
    assert f"hardware: {cpu_model()}" in printed and "deterministic per CPU type only" in printed
    assert doc["hardware"]["cpu"] == cpu_model() and len(doc["claims"]) == 4
    run = results[0]
    for row in ROW_NAMES:
        r = run["conditions"][row]
        assert np.isfinite(r["action_l1"]) and r["zero_l1"] > 0 and r["eval_samples"] > 0, r
        assert np.isfinite(r["point_l1"]) and r["point_l1"] != r["action_l1"], r  # the mean of 2 draws
        assert r["finetune"]["datasets"] == {"synth_arm_c": r["finetune"]["train_samples"]}
        assert ("pretrain" in r) == row.startswith("pretrain"), row
    pre = run["conditions"]["pretrain_trained"]["pretrain"]
    assert pre["datasets"] == {"synth_arm_a": 72, "synth_arm_b": 144, "synth_human": 3 * 12 * 3 - 9}
    # the held-out split is the same for every row, and not the finetune's
    assert len({r["zero_l1"] for r in run["conditions"].values()}) == 1


@pytest.mark.slow
def test_table_from_saved_results_is_the_runs_table(smoke_run):
    tmp, results, _, printed = smoke_run
    again = io.StringIO()
    with contextlib.redirect_stdout(again):
        saved = act_science.main(["--out", str(tmp / "run"), "--smoke", "--from-results"])
    assert saved[0]["conditions"] == json.loads(json.dumps(results[0]["conditions"]))
    table = [line for line in printed.splitlines() if line.startswith(("|", "- HOLDS", "- does NOT"))]
    assert table and table == [
        line for line in again.getvalue().splitlines() if line.startswith(("|", "- HOLDS", "- does NOT"))
    ]
    with pytest.raises(FileNotFoundError, match="seed 5 has no saved result"):
        act_science.main(["--out", str(tmp / "run"), "--smoke", "--seeds", "5", "--from-results"])


@pytest.mark.slow
def test_smoke_label_sets_come_from_the_labelling_stage(smoke_run):
    tmp, results, _, _ = smoke_run
    root = str(tmp / "run" / "seed-0" / "store")
    labels = results[0]["labels"]
    assert labels["none"]["distinct_codes"] == 1  # constant latents: no information
    assert labels["trained"]["distinct_codes"] > 1 and labels["untrained"]["distinct_codes"] > 1
    for kind, name in LABEL_SETS.items():
        per_ds = collect(open_label_codes(root, name).select("dataset_id").unique(), root)["dataset_id"].to_list()
        assert sorted(per_ds) == sorted(SMOKE_EPISODES), (kind, per_ds)
        assert labels[kind]["rows"] > 0 and labels[kind]["quarantined"] == 0
