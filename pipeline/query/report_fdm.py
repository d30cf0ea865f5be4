"""Section 6 of the label QA report: FDM reconstructions from stored labels.

When the label manifest's checkpoint (or the one given) loads, the visual FDM is applied to frame t with
the stored latent action (``code_vectors``, else the codebook vectors of the codes) and shown next to the
true frame t_next, with the MSE of the prediction and of copying frame t. A checkpoint on an object store
is copied to a local folder to load it.
"""

from __future__ import annotations

import html
from typing import Any

import cv2
import numpy as np
import torch
from matplotlib.figure import Figure

from pipeline import storage
from pipeline.query.manifests import manifest_checkpoint
from pipeline.query.report_page import ReportInputs, html_table, img, png
from pipeline.query.views import to_arrow
from pipeline.storage import StorageError
from villax_models.lam import LatentActionModel


def _checkpoint_uri(root: str, ckpt: str) -> str:
    """A checkpoint as the manifest names it: a relative path is tried under the root, then as given."""
    if storage.is_remote(ckpt) or ckpt.startswith("/") or storage.exists(ckpt):
        return ckpt
    cand = storage.join(root, ckpt)
    return cand if storage.exists(cand) else ckpt


def _load_model(ckpt: str) -> LatentActionModel:
    with storage.local_tree(ckpt) as local:
        return LatentActionModel.from_pretrained(local).eval()


def _fdm_rows(r: ReportInputs, n_samples: int) -> list[dict]:
    n = max(1, n_samples)
    order = f"row_number() OVER (PARTITION BY dataset_id ORDER BY hash(episode_id, t, {r.seed}))"
    rows = to_arrow(
        r.con.sql(f"""SELECT dataset_id, episode_id, t, t_next, codes, code_vectors FROM labels
                                  WHERE {r.where} QUALIFY {order} <= {n} ORDER BY {order}, dataset_id""")
    ).to_pylist()
    return rows[: n * 4]


def _fdm_samples(
    r: ReportInputs, model: LatentActionModel, n_samples: int, notes: list[str]
) -> tuple[list, list[dict]]:
    """(items for the figure, metrics) of up to ``n_samples`` reconstructions from stored labels."""
    res = model.config.resolution
    cb_model = model.vq.embedding.weight.detach().cpu().numpy()
    items, metrics = [], []
    for row in _fdm_rows(r, n_samples)[: n_samples * 2]:
        la = (
            np.asarray(row["code_vectors"], np.float32)
            if row["code_vectors"] is not None
            else cb_model[np.asarray(row["codes"])].ravel().astype(np.float32)
        )
        if la.size != model.config.latent_dim:
            notes.append(
                f"{row['dataset_id']}: latent of {la.size} values, the checkpoint wants {model.config.latent_dim}"
            )
            continue
        try:
            a, b = r.frames(row["dataset_id"], row["episode_id"], [int(row["t"]), int(row["t_next"])])
        except StorageError:
            raise
        except Exception as exc:  # noqa: BLE001 - a frame that cannot be shown is noted in the page
            notes.append(f"{row['dataset_id']}/{row['episode_id']}: frames not readable ({exc})")
            continue
        pred = model.apply_latent_action(a, torch.from_numpy(la).reshape(1, -1)).permute(1, 2, 0).cpu().numpy()
        a_r = cv2.resize(a, (res, res), interpolation=cv2.INTER_AREA)
        b_r = cv2.resize(b, (res, res), interpolation=cv2.INTER_AREA)
        mse = float(((pred.astype(np.float64) - b_r) ** 2).mean())
        copy = float(((a_r.astype(np.float64) - b_r) ** 2).mean())
        items.append((row, a_r, pred, b_r, mse, copy))
        metrics.append(
            dict(dataset_id=row["dataset_id"], episode_id=row["episode_id"], t=int(row["t"]), mse=mse, copy_mse=copy)
        )
        if len(items) >= n_samples:
            break
    return items, metrics


def _fdm_figure(items: list) -> Figure:
    fig = Figure(figsize=(8, 2.1 * len(items)))
    axes = fig.subplots(len(items), 4, squeeze=False)
    for i, (row, a, p, b, mse, _) in enumerate(items):
        err = np.abs(p.astype(np.int16) - b.astype(np.int16)).mean(-1)
        for j, (pic, ttl) in enumerate(
            (
                (a, f"t={row['t']}"),
                (p, "FDM(t, z)"),
                (b, f"t_next={row['t_next']}"),
                (err, f"|pred - true| mse {mse:.0f}"),
            )
        ):
            ax = axes[i][j]
            ax.imshow(pic, cmap="magma" if pic.ndim == 2 else None, vmin=0, vmax=255 if pic.ndim == 3 else 64)
            ax.set_title(ttl, fontsize=7)
            ax.axis("off")
        axes[i][0].text(
            -0.05,
            0.5,
            f"{row['dataset_id']}\ncodes {list(row['codes'])}",
            transform=axes[i][0].transAxes,
            ha="right",
            va="center",
            fontsize=7,
        )
    return fig


def fdm_section(r: ReportInputs, checkpoint: str | None, n_samples: int) -> tuple[str, dict[str, Any]]:
    ckpt = checkpoint or manifest_checkpoint(r.manifest)
    if not ckpt:
        return "<p>No checkpoint named in the label manifest (and none given): FDM reconstructions skipped.</p>", dict(
            status="no_checkpoint"
        )
    ckpt = _checkpoint_uri(r.root, ckpt)
    try:
        model = _load_model(ckpt)
    except StorageError:
        raise
    except Exception as exc:  # noqa: BLE001 - any other load failure is reported, not raised
        return (
            f"<p>Checkpoint <code>{html.escape(str(ckpt))}</code> could not be loaded "
            f"({html.escape(type(exc).__name__)}: {html.escape(str(exc))[:300]}): FDM reconstructions skipped.</p>",
            dict(status="load_failed", checkpoint=str(ckpt), error=str(exc)[:300]),
        )
    if getattr(model, "decoder", None) is None:
        return "<p>The checkpoint has no visual FDM: reconstructions skipped.</p>", dict(status="no_fdm")
    cb_model = model.vq.embedding.weight.detach().cpu().numpy()
    cb, notes = r.codebook, []
    if cb is not None and cb.shape == cb_model.shape and np.abs(cb - cb_model).max() > 1e-4:
        notes.append(
            f"the manifest's codebook differs from the checkpoint's (max |diff| "
            f"{np.abs(cb - cb_model).max():.3g}): the labels may come from another checkpoint"
        )
    items, metrics = _fdm_samples(r, model, n_samples, notes)
    if not items:
        return "<p>No label could be reconstructed. " + " ".join(html.escape(n) for n in notes) + "</p>", dict(
            status="no_samples", notes=notes
        )
    tbl = html_table(
        ["dataset", "episode", "t", "MSE FDM vs t_next", "MSE copy t vs t_next"],
        [[m["dataset_id"], m["episode_id"], m["t"], m["mse"], m["copy_mse"]] for m in metrics],
    )
    mean = {k: float(np.mean([m[k] for m in metrics])) for k in ("mse", "copy_mse")}
    txt = (
        f"<p>Checkpoint <code>{html.escape(str(ckpt))}</code> (resolution {model.config.resolution}); mean MSE of "
        f"the FDM's prediction {mean['mse']:.1f} vs {mean['copy_mse']:.1f} for copying frame t "
        f"(uint8 units, squared).</p>"
    )
    if notes:
        txt += "<ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>"
    return txt + img(png(_fdm_figure(items)), "FDM reconstructions") + tbl, dict(
        status="ok", checkpoint=str(ckpt), samples=metrics, **mean, notes=notes
    )
