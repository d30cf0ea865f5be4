"""``villax lam train``: the ``lam_train`` stage, its options generated from
:class:`pipeline.stages.lam_train.LamTrainConfig` (every training setting, declared once)."""

from __future__ import annotations

from pipeline.cli.options import command_group, config_command
from pipeline.stages.lam_train import LamTrainConfig, LamTrainStage

app = command_group("Latent action model commands.")


@app.callback()
def _group() -> None:
    """Latent action model commands (a group even with one command, so `villax lam train` is stable)."""


app.command("train")(
    config_command(
        LamTrainConfig,
        LamTrainStage().run,
        name="lam train",
        summary="Train (or resume) the LAM on a built mixture's train shards with Ray Train; prints the result.",
        example="villax lam train --root demo-workdir/root --mixture quickstart --preset tiny --out runs/lam-tiny",
    )
)
