"""Section 5 of the label QA report: frame pairs (t, t_next) that share a latent action across embodiments.

Identical code sequences found in datasets of different embodiments (the registry's ``embodiment``; datasets
of one embodiment count once), one seeded example label of each, its frames decoded from the store; without
any identical sequence, the nearest codebook-vector pairs between embodiments, labelled as such.
"""

from __future__ import annotations

import html

import numpy as np
from matplotlib.figure import Figure

from pipeline.query.report_page import ReportInputs, img, png, sql_str
from pipeline.query.views import to_arrow
from pipeline.storage import StorageError

SAMPLE_ROWS = 2_000_000  # the search runs on a reservoir sample beyond this many labels


def _pad_h(pic: np.ndarray, h: int) -> np.ndarray:
    if pic.shape[0] == h:
        return pic
    return np.concatenate([pic, np.full((h - pic.shape[0], *pic.shape[1:]), 255, np.uint8)])


def _shared_latents(r: ReportInputs, n_pairs: int) -> tuple[list, str]:
    """Identical code sequences seen in >= 2 embodiments: [(codes, [(dataset, count), ...])]."""
    total = r.summary["labels"]
    src = f"(SELECT * FROM labels WHERE {r.where})"
    note = ""
    if total > SAMPLE_ROWS:
        src = f"(SELECT * FROM labels WHERE {r.where} USING SAMPLE reservoir({SAMPLE_ROWS} ROWS) REPEATABLE ({r.seed}))"
        note = f"searched a reservoir sample of {SAMPLE_ROWS:,} of {total:,} labels"
    rows = r.con.sql(f"""SELECT codes, list(dataset_id ORDER BY n DESC) AS ds, list(n ORDER BY n DESC) AS ns
                         FROM (SELECT codes, dataset_id, count(*) AS n FROM {src} GROUP BY ALL)
                         GROUP BY codes HAVING count(*) >= 2""").fetchall()
    scored = []
    for codes, ds, ns in rows:
        by_emb: dict[str, tuple[str, int]] = {}
        for d, n in zip(ds, ns):
            e = r.emb.get(d, d)
            if e not in by_emb:
                by_emb[e] = (d, int(n))
        if len(by_emb) >= 2:
            picks = sorted(by_emb.values(), key=lambda x: -x[1])
            scored.append((len(by_emb), min(n for _, n in picks[:2]), [int(c) for c in codes], picks))
    scored.sort(key=lambda x: (-x[0], -x[1], x[2]))
    return [(c, p) for _, _, c, p in scored[:n_pairs]], note


def _examples(r: ReportInputs, wanted: list[tuple[list[int], str]]) -> dict[tuple, dict]:
    """One label (episode, t, t_next) per (codes, dataset), chosen by a seeded hash."""
    if not wanted:
        return {}
    vals = ", ".join(f"({list(c)}::SMALLINT[], {sql_str(d)})" for c, d in wanted)
    q = f"""WITH w(codes, dataset_id) AS (VALUES {vals})
            SELECT l.codes, l.dataset_id,
                   min_by({{'episode_id': l.episode_id, 't': l.t, 't_next': l.t_next}},
                          hash(l.episode_id, l.t, {r.seed})) AS ex
            FROM labels l JOIN w ON l.codes = w.codes AND l.dataset_id = w.dataset_id
            WHERE l.{r.where} GROUP BY ALL"""
    return {(tuple(int(c) for c in codes), d): ex for codes, d, ex in r.con.sql(q).fetchall()}


def _nearest_pairs(r: ReportInputs, n_pairs: int) -> list:
    """Fallback: closest latent vectors between datasets of different embodiments (sampled labels)."""
    order = f"row_number() OVER (PARTITION BY dataset_id ORDER BY hash(episode_id, t, {r.seed}))"
    per = to_arrow(
        r.con.sql(f"""SELECT dataset_id, episode_id, t, t_next, codes FROM labels WHERE {r.where}
                                 QUALIFY {order} <= 400""")
    ).to_pylist()
    cb = r.codebook
    if cb is None or not per:
        return []
    X = np.stack([cb[np.asarray(x["codes"])].ravel() for x in per])
    e = np.array([r.emb.get(x["dataset_id"], x["dataset_id"]) for x in per])
    d2 = ((X[:, None, :] - X[None, :, :]) ** 2).sum(-1)
    d2[e[:, None] == e[None, :]] = np.inf
    out, used = [], set()
    for flat in np.argsort(d2, axis=None):
        i, j = divmod(int(flat), len(per))
        if not np.isfinite(d2[i, j]) or len(out) >= n_pairs:
            break
        if i >= j or i in used or j in used:
            continue
        used.update((i, j))
        out.append((float(np.sqrt(d2[i, j])), per[i], per[j]))
    return out


def _pair_figure(rows: list[tuple[str, list[tuple[str, np.ndarray, np.ndarray, str]]]]) -> Figure:
    """rows: (title, [(dataset label, frame t, frame t_next, caption)]) -> one figure."""
    ncol = max(len(row[1]) for row in rows)
    h0, w0 = rows[0][1][0][1].shape[:2]
    row_h = 3.6 * h0 / (2 * w0 + 3) + 0.45  # image height at 3.6 in per cell, plus the titles
    fig = Figure(figsize=(3.6 * ncol, row_h * len(rows) + 0.3))
    axes = fig.subplots(len(rows), ncol, squeeze=False)
    for i, (title, cells) in enumerate(rows):
        for j in range(ncol):
            ax = axes[i][j]
            ax.axis("off")
            if j >= len(cells):
                continue
            name, a, b, cap = cells[j]
            h = max(a.shape[0], b.shape[0])
            sep = np.full((h, 3, 3), 255, np.uint8)
            ax.imshow(np.concatenate([_pad_h(a, h), sep, _pad_h(b, h)], axis=1))
            ax.set_title(f"{name}\n{cap}", fontsize=7)
        axes[i][0].text(-0.04, 0.5, title, transform=axes[i][0].transAxes, ha="right", va="center", fontsize=8)
    fig.suptitle("frame t | frame t_next", fontsize=9)
    return fig


def _shared_rows(r: ReportInputs, shared: list, sec: list[str]) -> tuple[list, list[dict]]:
    """Figure rows for identical code sequences (up to 3 datasets each), and the examples shown."""
    ex = _examples(r, [(c, d) for c, picks in shared for d, _ in picks[:3]])
    fig_rows, shown = [], []
    for codes, picks in shared:
        cells = []
        for d, n in picks[:3]:
            e = ex.get((tuple(codes), d))
            if e is None:
                continue
            try:
                a, b = r.frames(d, e["episode_id"], [int(e["t"]), int(e["t_next"])])
            except StorageError:
                raise  # the store failing is not a property of the frames: fail loudly
            except Exception as exc:  # noqa: BLE001 - a frame that cannot be shown is reported in the page
                sec.append(f"<p class=warn>{html.escape(d)}: frames not readable ({html.escape(str(exc))[:200]})</p>")
                continue
            cells.append((f"{d} ({r.emb[d]})", a, b, f"{n:,} labels · ep {e['episode_id'][:8]} t={e['t']}"))
            shown.append(
                dict(
                    codes=codes,
                    dataset_id=d,
                    episode_id=e["episode_id"],
                    t=int(e["t"]),
                    t_next=int(e["t_next"]),
                    labels=int(n),
                )
            )
        if len(cells) >= 2:
            fig_rows.append((f"codes {codes}", cells))
    return fig_rows, shown


def _nearest_rows(r: ReportInputs, n_pairs: int) -> list:
    fig_rows = []
    for dist, r1, r2 in _nearest_pairs(r, n_pairs):
        cells = []
        for x in (r1, r2):
            try:
                a, b = r.frames(x["dataset_id"], x["episode_id"], [int(x["t"]), int(x["t_next"])])
            except StorageError:
                raise
            except Exception:  # noqa: BLE001 - a pair that cannot be shown is left out
                continue
            name = f"{x['dataset_id']} ({r.emb[x['dataset_id']]})"
            cells.append((name, a, b, f"codes {list(x['codes'])} t={x['t']}"))
        if len(cells) == 2:
            fig_rows.append((f"distance {dist:.2f}", cells))
    return fig_rows


def shared_section(r: ReportInputs, n_pairs: int) -> str:
    shared, note = _shared_latents(r, n_pairs)
    sec = ["<h2>5. Frame pairs sharing a latent action across embodiments</h2>"]
    shown: list[dict] = []
    if shared:
        fig_rows, shown = _shared_rows(r, shared, sec)
        sec.append(
            f"<p>Identical code sequences found in datasets of different embodiments "
            f"(datasets of one embodiment count once). {html.escape(note)}</p>"
        )
    else:
        fig_rows = _nearest_rows(r, n_pairs)
        sec.append(
            "<p>No code sequence occurs in two embodiments; shown instead: the nearest latent actions "
            "(codebook vectors, 400 sampled labels per dataset) between datasets of different embodiments.</p>"
        )
    if fig_rows:
        sec.append(img(png(_pair_figure(fig_rows)), "shared latent actions"))
    else:
        sec.append("<p>No pair to show (one embodiment only, or frames not readable).</p>")
    r.summary["shared_pairs"] = len(fig_rows)
    r.summary["shared_examples"] = shown
    return "".join(sec)
