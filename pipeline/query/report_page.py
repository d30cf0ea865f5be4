"""What every section of the label QA report shares (pipeline/query/report.py): its inputs, HTML tables,
PNG figures and the frames of stored episodes."""

from __future__ import annotations

import base64
import html
import io
from dataclasses import dataclass, field
from typing import Any

import duckdb
import numpy as np
from matplotlib.figure import Figure

from pipeline.frames import read_episode_frames
from pipeline.query import stats as qstats
from pipeline.store import EpisodeStore


@dataclass
class ReportInputs:
    """What every section reads: the label set, its statistics, the connection; ``summary`` collects the numbers."""

    root: str
    label_set: str
    con: duckdb.DuckDBPyConnection
    manifest: dict[str, Any]
    codebook: np.ndarray | None
    st: qstats.CodeStats
    emb: dict[str, str]  # dataset -> embodiment
    seed: int
    summary: dict[str, Any] = field(default_factory=dict)
    episodes: dict[str, dict[str, dict]] = field(default_factory=dict)  # dataset -> episode id -> row

    @property
    def where(self) -> str:
        """The SQL condition selecting this label set."""
        return f"label_set = {sql_str(self.label_set)}"

    def frames(self, dataset_id: str, episode_id: str, ts: list[int]) -> np.ndarray:
        return episode_frames(self.root, dataset_id, episode_id, ts, self.episodes)


def sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


def png(fig: Figure) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def img(src: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="{src}">'


def html_table(header: list[str], rows: list[list[Any]]) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{fmt(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def fmt(v: Any) -> str:
    if isinstance(v, float):
        return "–" if not np.isfinite(v) else (f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}")
    if isinstance(v, int) and not isinstance(v, bool):
        return f"{v:,}"
    return html.escape(str(v))


def episode_frames(root: str, dataset_id: str, episode_id: str, ts: list[int], cache: dict) -> np.ndarray:
    """Frames ``ts`` of one stored episode (the dataset's episode rows read once into ``cache``)."""
    if dataset_id not in cache:
        t = EpisodeStore(root).episodes(dataset_id)
        cache[dataset_id] = {r["episode_id"]: r for r in t.to_pylist()}
    return read_episode_frames(cache[dataset_id][episode_id], ts)
