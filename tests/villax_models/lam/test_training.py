"""Training losses: learning on a fixed batch, proprio target slicing and masking, presets, init."""

from __future__ import annotations

import time

import pytest
import torch

from villax_models.lam import LamConfig, LatentActionModel
from villax_models.lam.layers import spatial_pe, temporal_pe
from villax_models.lam.proprio import proprio_targets

from .factories import make_batch, make_model

SCALARS = (
    "loss",
    "image_loss",
    "proprio_loss",
    "proprio_state_loss",
    "proprio_action_loss",
    "vq_loss",
    "perplexity",
    "codes_used",
)


def test_tiny_training_reduces_loss_on_a_fixed_batch():
    model = make_model(seed=0, augment_type="no").train()
    batch = make_batch(model.config)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    history = []
    start = time.perf_counter()
    for _ in range(30):
        out = model.training_losses(batch)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        history.append({k: out[k].item() for k in SCALARS})
    per_step = (time.perf_counter() - start) / 30
    assert per_step < 1.0  # "well under a second" (about 20 ms here)
    first, last = history[0], history[-1]
    assert last["loss"] < 0.6 * first["loss"]
    assert last["image_loss"] < first["image_loss"] and last["proprio_loss"] < first["proprio_loss"]
    cfg = model.config
    out = model.training_losses(batch)
    total = (
        cfg.loss_weight_image * out["image_loss"]
        + cfg.loss_weight_proprio * out["proprio_loss"]
        + cfg.loss_weight_vq * out["vq_loss"]
    )
    assert torch.allclose(out["loss"], total)
    assert out["code_counts"].shape == (cfg.n_codes,) and out["code_counts"].sum() == 3 * 3 * 2
    assert out["latents"].shape == (3 * 3 * 2, cfg.action_latent_dim) and not out["latents"].requires_grad


def test_proprio_targets_slice_by_true_stride():
    cfg = LamConfig.preset("tiny")
    batch = make_batch(cfg)
    s = batch["states"].shape[1]
    steps = torch.arange(s, dtype=torch.float32)[None, :, None]  # value = native step index
    batch["states"] = steps.expand(3, s, cfg.proprio_state_dim)
    batch["actions"] = 100 + steps[:, :-1].expand(3, s - 1, cfg.proprio_action_dim)
    t = proprio_targets(batch, cfg.d_t - 1, cfg.max_stride)
    k = cfg.max_stride  # sample 1 has stride K_max and all state dims
    for j in range(cfg.d_t - 1):
        assert t["q"][1, j, 0] == j * k
        assert t["states"][1, j, :, 0].tolist() == [j * k + 1 + i for i in range(k)]
        assert t["actions"][1, j, :, 0].tolist() == [100 + j * k + i for i in range(k)]
    # Sample 0: stride 1 -> one step valid, 3 state dims, 2 action dims.
    assert t["state_mask"][0, 2].sum() == 3 and t["action_mask"][0, 2].sum() == 2
    assert t["states"][0, 2, 0, :3].tolist() == [3.0] * 3 and t["q"][0, 2, 0] == 2
    assert not t["state_mask"][2].any() and not t["q_mask"][2].any()  # no proprio at all


def _proprio_grads(model, batch):
    model.zero_grad()
    out = model.training_losses(batch)
    out["proprio_loss"].backward()
    grads = [p.grad.clone() for p in model.proprio_fdm.parameters()]
    return out["proprio_loss"].detach(), grads


def test_padding_beyond_stride_and_no_proprio_samples_do_not_matter():
    model = make_model(seed=1)  # eval mode: no augmentation, deterministic
    batch = make_batch(model.config)
    base_loss, base_grads = _proprio_grads(model, batch)
    junk = {k: v.clone() for k, v in batch.items()}
    junk["states"][0, :, 3:] = float("nan")  # padded state dims of sample 0 (state_dim 3)
    junk["actions"][0, :, 2:] = 1e6  # padded action dims
    junk["states"][0, (model.config.d_t - 1) * 1 + 1 :] = float("nan")  # beyond K=1 coverage
    junk["states"][2] = float("nan")  # sample without proprio
    junk["actions"][2] = float("nan")
    junk["stride"][2] = 0
    loss, grads = _proprio_grads(model, junk)
    assert torch.equal(loss, base_loss)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(grads, base_grads, strict=True))
    assert all(torch.isfinite(g).all() for g in grads)
    real = {k: v.clone() for k, v in batch.items()}
    real["states"][0, 1, 0] += 1.0  # a real target of sample 0 (transition 0, step 1)
    assert not torch.equal(_proprio_grads(model, real)[0], base_loss)


def test_no_proprio_anywhere_gives_exact_zero_and_video_only_batches_work():
    model = make_model(seed=1).train()
    batch = make_batch(model.config)
    batch["has_proprio"][:] = False
    out = model.training_losses(batch)
    assert out["proprio_loss"].item() == 0.0
    out["loss"].backward()  # still differentiable end to end
    assert model.encoder.embed.proj.weight.grad.abs().sum() > 0  # through the straight-through VQ
    video_only = model.training_losses({"video": batch["video"]})
    assert video_only["proprio_loss"].item() == 0.0 and torch.isfinite(video_only["loss"])


def test_batch_contract_errors_name_the_key():
    model = make_model()
    cfg = model.config
    short = {"states": torch.zeros(3, 5, cfg.proprio_state_dim), "actions": torch.zeros(3, 4, cfg.proprio_action_dim)}
    for change, fragment in (
        ({"stride": torch.tensor([1, cfg.max_stride + 1, 2])}, "'stride'"),
        (short, "'states' has S=5"),
        ({"actions": torch.zeros(3, 2, cfg.proprio_action_dim)}, "'actions'"),
        ({"dataset_index": torch.tensor([0, cfg.num_datasets, 1])}, "dataset_index"),
        ({"control_hz": torch.zeros(2)}, "'control_hz'"),
        ({"video": torch.zeros(3, cfg.d_t + 1, 8, 8, 3, dtype=torch.uint8)}, "'video'"),
    ):
        batch = {**make_batch(cfg), **change}
        with pytest.raises(ValueError, match=fragment):
            model.training_losses(batch)
    batch = make_batch(cfg)
    del batch["actions"]
    with pytest.raises(ValueError, match="actions"):
        model.training_losses(batch)


def test_presets_and_paper_size():
    with pytest.raises(ValueError, match="preset"):
        LamConfig.preset("huge")
    paper = LamConfig.preset("paper")
    assert (paper.resolution, paper.patch_size, paper.encoder_depth, paper.encoder_embed_dim) == (224, 14, 12, 768)
    assert (paper.encoder_n_heads, paper.n_codes, paper.num_learned_tokens, paper.action_latent_dim) == (32, 32, 4, 128)
    assert (paper.decoder_depth, paper.d_t, paper.grid_size) == (12, 8, 16)
    small = LamConfig.preset("small", d_t=6)
    assert small.resolution == 64 and small.d_t == 6 and small.proprio_steps == 5 * 16 + 1
    with pytest.raises(ValueError, match="num_learned_tokens"):
        LamConfig(num_learned_tokens=1)
    with pytest.raises(ValueError, match="divisible"):
        LamConfig(resolution=225)


def test_initialisation_follows_the_release():
    torch.manual_seed(0)
    cfg = LamConfig.preset("tiny", encoder_embed_dim=128, encoder_n_heads=4, map_heads=4)
    model = LatentActionModel(cfg)
    w = model.vq.embedding.weight
    assert w.abs().max() <= 1 / cfg.n_codes and w.std() > 0
    assert torch.equal(model.encoder.pe_spatial, spatial_pe(128, cfg.grid_size))
    assert torch.equal(model.encoder.pe_temporal, temporal_pe(128, cfg.d_t))
    assert torch.equal(model.decoder.pe, spatial_pe(cfg.decoder_embed_dim, cfg.grid_size))
    blk = model.encoder.layers[0]
    assert torch.all(blk.attn.qkv.bias == 0) and torch.all(blk.attn.q_norm.weight == 1)
    assert abs(blk.scale_shift_table.std().item() - 128**-0.5) < 0.2 * 128**-0.5
    assert abs(model.encoder.map_block.latents.std().item() - 0.02) < 0.006
    assert torch.all(model.decoder.layers[0].layer_scale_mlp.gamma == 0.1)
    assert torch.all(model.encoder.norm.g == 1)
    conv = model.encoder.embed.proj.weight  # Xavier on the [D, C*p*p] view
    bound = (6 / (conv.shape[0] + conv[0].numel())) ** 0.5
    assert conv.abs().max() <= bound and conv.abs().max() > 0.9 * bound
    assert model.encoder.embed.proj.bias.abs().sum() > 0  # conv bias left at PyTorch default


def test_restart_dead_codes_from_accumulated_usage():
    model = make_model(seed=0).train()
    batch = make_batch(model.config)
    with torch.no_grad():
        out = model.training_losses(batch)
        out2 = model.training_losses(batch, generator=torch.Generator().manual_seed(1))
    usage = out["code_counts"] + out2["code_counts"]
    before = model.vq.embedding.weight.clone()
    n = model.restart_dead_codes(generator=torch.Generator().manual_seed(0))
    dead = usage == 0
    assert n == int(dead.sum()) > 0
    after = model.vq.embedding.weight
    assert torch.equal(after[~dead], before[~dead]) and not torch.equal(after[dead], before[dead])
    rows = torch.cat([out["latents"], out2["latents"]])
    assert all(any(torch.equal(after[i], r) for r in rows) for i in dead.nonzero().flatten())
    assert model.restart_dead_codes() == 0  # usage was cleared by the restart
    assert "_usage" not in "".join(model.state_dict())  # bookkeeping never reaches the checkpoint
