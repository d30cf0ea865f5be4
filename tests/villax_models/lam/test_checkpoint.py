"""Checkpoint layout, official key names, round trips and every kind of bad checkpoint (spec 3-4)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import load_file, load_model, save_file

from villax_models.lam import CheckpointError, LamConfig, LatentActionModel

from .factories import make_batch, make_model, make_video

TSV = Path(__file__).parent / "data" / "villax_lam_state_dict_default.tsv"


def _official_rows() -> list[tuple[str, tuple[int, ...]]]:
    lines = [ln.rstrip("\n").split("\t") for ln in TSV.read_text().splitlines() if not ln.startswith("#")]
    return [(key, tuple(int(s) for s in shape.split("x"))) for key, shape, *_ in lines[1:]]


def test_default_config_keys_and_shapes_equal_the_official_tsv():
    rows = _official_rows()
    assert len(rows) == 427
    with torch.device("meta"):
        official = LatentActionModel(LamConfig(use_proprio_fdm=False))
        extended = LatentActionModel(LamConfig())
    got = [(k, tuple(v.shape)) for k, v in official.state_dict().items()]
    assert got == rows  # same names, shapes and order
    assert sum(v.numel() for v in official.state_dict().values()) == 201_330_636
    ext = extended.state_dict()
    assert [(k, tuple(v.shape)) for k, v in ext.items() if not k.startswith(("proprio_fdm.", "embodiment."))] == rows
    frozen = {k for k, p in official.named_parameters() if not p.requires_grad}
    assert frozen == {"encoder.pe_spatial", "encoder.pe_temporal", "decoder.pe"}
    assert not list(official.buffers())  # the release has parameters only


def _save(tmp_path: Path, **overrides) -> tuple[LatentActionModel, Path]:
    model = make_model(seed=5, **overrides)
    return model, model.save_pretrained(tmp_path / "ckpt", version=3, description="test")


def test_layout_and_round_trip(tmp_path):
    model, path = _save(tmp_path)
    assert sorted(p.name for p in path.iterdir()) == [
        "extensions.safetensors",
        "model.safetensors",
        "model_config.json",
    ]
    meta = json.loads((path / "model_config.json").read_text())
    assert (meta["architecture"], meta["version"], meta["description"]) == ("IgorModel", 3, "test")
    assert meta["config"]["grid_size"] == 4 and meta["config"]["embed_tokens"] == 16
    assert set(LamConfig.model_fields) <= set(meta["config"])
    assert (path / "model_config.json").read_text().startswith('{\n    "architecture"')  # indent 4
    with safe_open(str(path / "model.safetensors"), "pt") as fh:
        assert fh.metadata() is None and not any(k.startswith(("proprio", "embodiment")) for k in fh.keys())
    assert all(k.startswith(("proprio_fdm.", "embodiment.")) for k in load_file(path / "extensions.safetensors"))

    loaded = LatentActionModel.from_pretrained(path)
    assert loaded.config == model.config and loaded.has_proprio_fdm and not loaded.training
    for (k, a), b in zip(model.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k
    video = make_video(1, 6, 32, 32, 3)
    assert torch.equal(model.idm(video), loaded.idm(video))
    la = model.idm(video)[0, 0]
    assert torch.equal(model.apply_latent_action(video[0, 0], la), loaded.apply_latent_action(video[0, 0], la))
    batch = make_batch(model.config)
    with torch.no_grad():
        a, b = model.training_losses(batch), loaded.training_losses(batch)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not list(path.glob("*.tmp")) and not list(path.glob(".*.tmp"))  # atomic writes cleaned up


def test_stays_loadable_without_extensions_like_the_official_loader(tmp_path):
    model, path = _save(tmp_path)
    # What the official loader does: build from config, then safetensors.load_model(strict=True).
    official = LatentActionModel(
        LamConfig.model_validate(
            {**json.loads((path / "model_config.json").read_text())["config"], "use_proprio_fdm": False}
        )
    )
    load_model(official, str(path / "model.safetensors"), strict=True)
    (path / "extensions.safetensors").unlink()
    loaded = LatentActionModel.from_pretrained(path)
    assert not loaded.has_proprio_fdm and loaded.proprio_fdm is None
    video = make_video(1, 5, 32, 32, 3)
    assert torch.equal(loaded.idm(video), model.idm(video)) and torch.equal(official.idm(video), model.idm(video))
    assert loaded.apply_latent_action(video[0, 0], loaded.idm(video)[0, 0]).shape == (3, 32, 32)
    assert loaded.training_losses({"video": video[:, :4].expand(2, -1, -1, -1, -1)})["proprio_loss"] == 0
    # Saving a model without extensions removes a stale extensions file.
    (path / "extensions.safetensors").write_bytes(b"stale")
    loaded.save_pretrained(path)
    assert not (path / "extensions.safetensors").exists()
    assert json.loads((path / "model_config.json").read_text())["config"]["use_proprio_fdm"] is False


def test_hub_layout_and_stored_config_not_defaults(tmp_path):
    model = make_model(seed=2)
    model.save_pretrained(tmp_path / "hub" / "lam")
    loaded = LatentActionModel.from_pretrained(tmp_path / "hub")
    assert loaded.config.resolution == 32 and loaded.config.encoder_embed_dim == 64


def test_hub_root_holding_another_models_config_falls_back_to_lam(tmp_path):
    make_model(seed=2).save_pretrained(tmp_path / "hub" / "lam")
    (tmp_path / "hub" / "model_config.json").write_text(json.dumps({"architecture": "ActPolicy", "config": {}}))
    assert LatentActionModel.from_pretrained(tmp_path / "hub").config.resolution == 32
    with pytest.raises(CheckpointError, match="architecture"):  # no lam/ beside it: the root's own error
        (tmp_path / "hub" / "lam" / "model_config.json").unlink()
        LatentActionModel.from_pretrained(tmp_path / "hub")


def test_from_pretrained_accepts_the_releases_strict_flag(tmp_path):
    path = make_model(seed=2).save_pretrained(tmp_path / "m")
    assert LatentActionModel.from_pretrained(path, strict=True).config.resolution == 32
    with pytest.raises(ValueError, match="strict=True"):
        LatentActionModel.from_pretrained(path, strict=False)


def test_in_channels_changes_only_the_pred_head_as_released():
    cfg = LamConfig.preset("tiny", in_channels=1, use_proprio_fdm=False)
    shapes = {k: tuple(v.shape) for k, v in LatentActionModel(cfg).state_dict().items()}
    assert shapes["encoder.embed.proj.weight"][1] == 3 and shapes["decoder.embed.proj.weight"][1] == 3
    assert shapes["decoder.pred_head.weight"][0] == 8 * 8 * 1


OFFICIAL_FIELDS = (
    "resolution patch_size in_channels d_t augment_type augment_level random_crop_scale "
    "random_crop_ratio mlp_ratio use_xformers encoder_depth encoder_embed_dim encoder_n_heads "
    "action_latent_dim st_use_qk_norm num_learned_tokens map_heads decoder_depth "
    "decoder_embed_dim decoder_n_heads use_qk_norm n_codes grid_size embed_tokens"
).split()


def test_checkpoint_as_the_release_writes_it(tmp_path):
    """Only IgorConfig fields (derived ones stale), no extensions file: loads, proprio reported absent."""
    model = make_model(seed=2)
    path = model.save_pretrained(tmp_path / "official")
    meta = json.loads((path / "model_config.json").read_text())
    meta["config"] = {k: meta["config"][k] for k in OFFICIAL_FIELDS} | {"grid_size": 99, "embed_tokens": None}
    (path / "model_config.json").write_text(json.dumps(meta, indent=4))
    (path / "extensions.safetensors").unlink()
    loaded = LatentActionModel.from_pretrained(path)
    assert not loaded.has_proprio_fdm and loaded.config.grid_size == 4 and loaded.config.embed_tokens == 16
    video = make_video(1, 6, 32, 32, 3)
    assert torch.equal(loaded.idm(video), model.idm(video))


def _expect(path, *fragments):
    with pytest.raises(CheckpointError) as info:
        LatentActionModel.from_pretrained(path)
    msg = str(info.value)
    assert all(f in msg for f in fragments), msg
    assert isinstance(info.value, ValueError)


def test_bad_checkpoints_raise_checkpoint_error_naming_file_and_key(tmp_path):
    _expect(tmp_path / "nope", "no such checkpoint directory")
    empty = tmp_path / "empty"
    empty.mkdir()
    torch.save({"w": torch.zeros(1)}, empty / "pytorch_model.bin")
    _expect(empty, "model_config.json", "pytorch_model.bin")

    _, path = _save(tmp_path)
    cfg_file, weights = path / "model_config.json", path / "model.safetensors"
    meta = json.loads(cfg_file.read_text())
    good_weights = weights.read_bytes()

    def with_meta(**changes):
        cfg_file.write_text(json.dumps({**meta, **changes}))

    with_meta(architecture="IgorPretrainedModel")
    _expect(path, "model_config.json", "'architecture'", "IgorPretrainedModel")
    with_meta(config=None)
    _expect(path, "model_config.json", "'config'")
    with_meta(config={**meta["config"], "resolution": 30})
    _expect(path, "model_config.json", "'config'", "resolution", "divisible")
    with_meta(config={**meta["config"], "encoder_depth": "deep"})
    _expect(path, "model_config.json", "config.encoder_depth")
    cfg_file.write_text("{not json")
    _expect(path, "model_config.json", "JSON")
    with_meta()

    weights.unlink()
    _expect(path, "model.safetensors", "missing")
    torch.save({"encoder.norm.g": torch.ones(64)}, path / "model.pth")
    _expect(path, "model.safetensors", "missing", "model.pth", "never loaded")
    (path / "model.pth").unlink()
    torch.save({"encoder.norm.g": torch.ones(64)}, weights)  # a pickle named model.safetensors
    _expect(path, "model.safetensors", "pickle")
    weights.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00garbage-not-json-bytes")
    _expect(path, "model.safetensors", "not a safetensors file")

    tensors = load_file(path / "extensions.safetensors")
    weights.write_bytes(good_weights)
    state = load_file(weights)
    save_file({k: v for k, v in state.items() if k != "encoder.norm.g"}, weights)
    _expect(path, "model.safetensors", "missing key", "encoder.norm.g")
    save_file({**state, "encoder.extra": torch.zeros(1)}, weights)
    _expect(path, "model.safetensors", "unexpected key", "encoder.extra")
    save_file({**state, "vq.embedding.weight": torch.zeros(8, 16)}, weights)
    _expect(path, "model.safetensors", "'vq.embedding.weight'", "(8, 16)", "(16, 16)")
    save_file({**state, "proprio_fdm.mlp.0.bias": torch.zeros(64)}, weights)  # extension key in main file
    _expect(path, "model.safetensors", "unexpected key", "proprio_fdm.mlp.0.bias")
    weights.write_bytes(good_weights)

    ext = path / "extensions.safetensors"
    save_file({**tensors, "proprio_fdm.bogus": torch.zeros(1)}, ext)
    _expect(path, "extensions.safetensors", "unexpected key", "proprio_fdm.bogus")
    save_file({**tensors, "proprio_fdm.state_head.bias": torch.zeros(3)}, ext)
    _expect(path, "extensions.safetensors", "'proprio_fdm.state_head.bias'")
    save_file(tensors, ext)
    assert LatentActionModel.from_pretrained(path).has_proprio_fdm  # repaired -> loads again
