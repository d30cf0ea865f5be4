"""``villax label``: the labelling stage, its options generated from :class:`pipeline.stages.label.LabelConfig`."""

from __future__ import annotations

import typer

from pipeline.cli.options import config_command, print_result
from pipeline.engine import StageResult
from pipeline.stages.label import LabelConfig, LabelStage


def _report(result: StageResult) -> None:
    """One summary line on stderr, the result as JSON on stdout."""
    d = result.details
    typer.echo(
        f"label {d['label_set']}: eligible {result.count_in}, labeled {result.count_out}, quarantined "
        f"{result.count_quarantined}; {d['units_run']}/{d['units']} units run, "
        f"{d['rows_per_s'] or 0:.1f} rows/s -> {d['output']}",
        err=True,
    )
    print_result(result)


command = config_command(
    LabelConfig,
    LabelStage().run,
    name="label",
    report=_report,
    summary="Label every kept frame with the LAM's latent actions (IDM) into <root>/labels/<label-set>/.",
    example="villax label --checkpoint root/lam/quickstart/final --root root --label-set quickstart --mode exact",
)
