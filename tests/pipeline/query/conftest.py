from __future__ import annotations

import pytest

from tests.pipeline.query import factory as F


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The factory world with label set v1 (tiny LAM codebook, checkpoint named in the manifest, 2 parts
    per dataset) and the hand-written label set 'tiny' (see TINY)."""
    root = str(tmp_path_factory.mktemp("qworld"))
    w = F.make_world(root)
    ck, cb = F.make_checkpoint(root)
    rows = F.label_world(w, "v1", codebook=cb, checkpoint=ck, parts=2)
    write_tiny(w)
    return dict(world=w, root=root, codebook=cb, checkpoint=ck, rows=rows)


# dataset -> [(episode number, segment, t, codes)]; K from the registry (bridge 2, demo_ego 3)
TINY = {
    "bridge": [(0, 0, 0, [1, 2]), (0, 0, 1, [1, 3]), (1, 1, 5, [4, 2])],
    "demo_ego": [(0, 0, 0, [1, 2]), (1, 0, 4, [0, 0])],
}


def write_tiny(w: F.World) -> None:
    for ds, items in TINY.items():
        K = w.strides[ds]
        rows = [
            dict(
                label_set="tiny",
                dataset_id=ds,
                episode_id=w.ids[ds][ep],
                segment_index=seg,
                t=t,
                t_next=t + K,
                stride=K,
                phase=0,
                codes=codes,
                checkpoint_hash="h",
                unit="u",
            )
            for ep, seg, t, codes in items
        ]
        F.write_labels(w.root, "tiny", ds, rows)
    F.write_label_manifest(w.root, "tiny", F.make_codebook(k=5), {d: len(v) for d, v in TINY.items()})
