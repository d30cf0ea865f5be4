"""``villax mixture ...``: validate, inspect, edit and build mixture specs.

Examples:
    villax mixture validate pipeline/data/mixtures/villax_pretrain.yaml
    villax mixture show builtin:quickstart --root demo-workdir/root
    villax mixture diff builtin:villax_pretrain my_mix.yaml
    villax mixture set-weight my_mix.yaml ego4d 25 --renormalize
    villax mixture add my_mix.yaml hoi4d 2.5 --fraction 0.5 --renormalize
    villax mixture remove my_mix.yaml rh20t --renormalize
    villax mixture build --spec my_mix.yaml --root /data/store

``build`` runs the ``mixture`` stage; its options are the stage's settings.
"""
# ``build`` is added to this app by pipeline.stages.mixture (which is what ``villax`` mounts), so that this
# package never imports the stage registry.
from __future__ import annotations

import json
from typing import Optional

import typer

from pipeline.errors import VillaxError
from pipeline.mixture import edit as spec_edit
from pipeline.mixture.build import mixture_layout
from pipeline.mixture.draws import plan_mixture
from pipeline.mixture.prepare import prepare_in_memory
from pipeline.mixture.spec import load_spec
from pipeline.registry import load_registry

mixture_app = typer.Typer(help=__doc__, no_args_is_help=True, add_completion=False, rich_markup_mode=None)

RegistryOpt = typer.Option(None, "--registry", help="extra dataset registry YAML file(s)")


def _registry(files: Optional[list[str]]):
    return load_registry(list(files or []))


def _run(fn):
    """Report a VillaxError as one line and exit 1 (also when the sub-app runs outside ``villax``)."""
    try:
        return fn()
    except VillaxError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None


def _table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    right = {i for i, h in enumerate(headers) if h not in ("dataset", "kind", "status")}

    def fmt(r: list[str]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    return "\n".join([fmt(headers), "  ".join("-" * w for w in widths)] + [fmt(r) for r in rows])


@mixture_app.command()
def validate(specs: list[str] = typer.Argument(..., help="mixture spec file(s) or builtin:<name>"),
             registry: Optional[list[str]] = RegistryOpt):
    """Check specs against the schema and the registry; one line per spec."""
    def go():
        reg = _registry(registry)
        for p in specs:
            s = load_spec(p, reg)
            total = sum(e.weight for e in s.datasets)
            typer.echo(f"ok: {p}: mixture '{s.name}', {len(s.datasets)} datasets, weights sum {total:g}"
                       + (f" (declared {s.weights_sum:g})" if s.weights_sum is not None else ""))
    _run(go)


@mixture_app.command()
def show(spec: str = typer.Argument(..., help="mixture spec file or builtin:<name>"),
         root: Optional[str] = typer.Option(None, help="episode store root: adds clips available / to draw"),
         as_json: bool = typer.Option(False, "--json", help="machine-readable output"),
         registry: Optional[list[str]] = RegistryOpt):
    """The resolved table: weight, share, clips available, clips to draw, Hz, stride, and every note.

    Without --root only the spec side is shown. With --root the clip indices are computed in memory
    (cached ones under <root>/mixtures/<name>/clip_index are reused); nothing is written.
    """
    def go():
        reg = _registry(registry)
        s = load_spec(spec, reg)
        rows, notes, totals = [], [], None
        if root:
            prepared = prepare_in_memory(s, reg, root, mixture_layout(s, root).dir)
            plan = plan_mixture(s, reg, {k: p.inputs() for k, p in prepared.items()})
            totals = plan.totals
            notes = [n for d in plan.datasets for n in d.notes] + plan.notes
            for d in plan.datasets:
                rows.append(dict(dataset=d.dataset_id, index=d.index, kind=d.kind, hz=d.control_hz,
                                 stride=d.params.stride, weight=d.entry.weight, share=d.share,
                                 fraction=d.entry.fraction, episodes=d.episodes, clips_available=d.clips_available,
                                 draw_train=d.draws["train"], draw_val=d.draws["val"],
                                 realised_share=plan.realised_share(d), status=d.status))
        else:
            shares = s.shares()
            for e in s.datasets:
                r = reg.get(e.dataset_id)
                rows.append(dict(dataset=e.dataset_id, index=r.index, kind=r.kind, hz=r.control_hz,
                                 stride=e.stride or r.frame_stride, weight=e.weight,
                                 share=shares[e.dataset_id] if s.weighting == "explicit" else None,
                                 fraction=e.fraction))
        if as_json:
            typer.echo(json.dumps(dict(name=s.name, rows=rows, totals=totals, notes=notes), indent=1))
            return
        head = ["dataset", "index", "kind", "Hz", "K", "weight", "share", "fraction"]
        if root:
            head += ["episodes", "clips avail", "draw train", "draw val", "real. share", "status"]
        out = []
        for r in rows:
            share = "by size" if r["share"] is None else f"{100 * r['share']:.2f}%"
            line = [r["dataset"], str(r["index"]), r["kind"], f"{r['hz']:g}", str(r["stride"]), f"{r['weight']:g}",
                    share, f"{r['fraction']:g}"]
            if root:
                line += [str(r["episodes"]), str(r["clips_available"]), str(r["draw_train"]), str(r["draw_val"]),
                         f"{100 * r['realised_share']:.2f}%", r["status"]]
            out.append(line)
        typer.echo(f"mixture {s.name}: {len(rows)} datasets, seed {s.seed}, d_t={s.clip_frames}, "
                   f"{s.image.size[0]}x{s.image.size[1]} {s.image.encoding}, split train {s.split.train:g} / val "
                   f"{s.split.val:g}, weighting {s.weighting}, total_clips {s.total_clips}")
        typer.echo(_table(head, out))
        if totals:
            typer.echo(f"draws: train {totals['train']}, val {totals['val']}")
        for n in notes:
            typer.echo(f"note: {n}")
    _run(go)


@mixture_app.command()
def diff(a: str = typer.Argument(..., help="spec A"), b: str = typer.Argument(..., help="spec B"),
         registry: Optional[list[str]] = RegistryOpt):
    """What changes from A to B: settings, datasets added/removed, weights, shares and overrides."""
    def go():
        reg = _registry(registry)
        sa, sb = load_spec(a, reg), load_spec(b, reg)
        da, db = sa.to_json_dict(), sb.to_json_dict()
        lines = []
        for k in sorted(set(da) | set(db)):
            if k != "datasets" and da.get(k) != db.get(k):
                lines.append(f"~ {k}: {json.dumps(da.get(k))} -> {json.dumps(db.get(k))}")
        ea = {e["dataset_id"]: e for e in da["datasets"]}
        eb = {e["dataset_id"]: e for e in db["datasets"]}
        sha, shb = sa.shares(), sb.shares()
        for d in [x for x in ea if x not in eb]:
            lines.append(f"- {d}: weight {ea[d]['weight']:g} ({100 * sha[d]:.2f}%)")
        for d in [x for x in eb if x not in ea]:
            lines.append(f"+ {d}: weight {eb[d]['weight']:g} ({100 * shb[d]:.2f}%)")
        for d in [x for x in ea if x in eb]:
            ch = [f"{k} {json.dumps(ea[d][k])} -> {json.dumps(eb[d][k])}" for k in ea[d] if ea[d][k] != eb[d][k]]
            if abs(sha[d] - shb[d]) > 1e-12:
                ch.append(f"share {100 * sha[d]:.2f}% -> {100 * shb[d]:.2f}%")
            if ch:
                lines.append(f"~ {d}: " + ", ".join(ch))
        typer.echo("\n".join(lines) if lines else "no differences")
        if "by_size" in (sa.weighting, sb.weighting):
            typer.echo("note: by_size weighting: real shares also depend on clips available (show --root)")
    _run(go)


@mixture_app.command("set-weight")
def set_weight(spec: str = typer.Argument(..., help="spec file to edit in place"),
               dataset: str = typer.Argument(..., help="registry dataset_id in the mixture"),
               weight: float = typer.Argument(..., help="new weight (>= 0)"),
               renormalize: bool = typer.Option(False, help="rescale the other weights to keep weights_sum"),
               dry_run: bool = typer.Option(False, help="print the edited file instead of writing it"),
               registry: Optional[list[str]] = RegistryOpt):
    """Change one dataset's weight (comments and formatting are kept). Example: set-weight m.yaml kuka 2.5"""
    _edit(spec, spec_edit.set_weight, registry, dry_run, dataset_id=dataset, weight=weight, renormalize=renormalize)


@mixture_app.command()
def add(spec: str = typer.Argument(..., help="spec file to edit in place"),
        dataset: str = typer.Argument(..., help="registry dataset_id"),
        weight: float = typer.Argument(..., help="its weight"),
        fraction: Optional[float] = typer.Option(None, help="fraction of its episodes to use"),
        stride: Optional[int] = typer.Option(None, help="frame stride K override"),
        max_clips: Optional[int] = typer.Option(None, help="cap on its clips"),
        camera: Optional[list[str]] = typer.Option(None, help="camera preference (repeatable)"),
        renormalize: bool = typer.Option(False, help="rescale the other weights to keep weights_sum"),
        dry_run: bool = typer.Option(False, help="print the edited file instead of writing it"),
        registry: Optional[list[str]] = RegistryOpt):
    """Add a dataset at the end of the list. Example: add m.yaml hoi4d 2 --fraction 0.5"""
    _edit(spec, spec_edit.add_dataset, registry, dry_run, dataset_id=dataset, weight=weight, renormalize=renormalize,
          fraction=fraction, stride=stride, max_clips=max_clips, cameras=list(camera) if camera else None)


@mixture_app.command()
def remove(spec: str = typer.Argument(..., help="spec file to edit in place"),
           dataset: str = typer.Argument(..., help="dataset_id to remove"),
           renormalize: bool = typer.Option(False, help="rescale the remaining weights to keep weights_sum"),
           dry_run: bool = typer.Option(False, help="print the edited file instead of writing it"),
           registry: Optional[list[str]] = RegistryOpt):
    """Remove a dataset from the mixture. Example: remove m.yaml rh20t --renormalize"""
    _edit(spec, spec_edit.remove_dataset, registry, dry_run, dataset_id=dataset, renormalize=renormalize)


def _edit(spec, fn, registry, dry_run, **kwargs) -> None:
    def go():
        new = spec_edit.edit_file(spec, fn, _registry(registry), dry_run=dry_run, **kwargs)
        typer.echo(new if dry_run else f"ok: {spec} updated")
    _run(go)
