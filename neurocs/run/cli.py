"""``neurocs-pipeline``: the command line of the whole pipeline.

Stages may contribute commands (e.g. stage 2's ``inspect``) through the ``neurocs.commands`` entry
point group, so the core imports no stage.
"""
from __future__ import annotations

import json
import os
import sys
from importlib import metadata
from pathlib import Path

import click

from neurocs.run.config import ConfigError, PipelineConfig, describe_fields, dump_config, load_config
from neurocs.utils.errors import DamagedFileError, OutputExistsError, os_error_message
from neurocs.run.paths import UserPath, claim_output


def _default_config() -> str | None:
    p = Path("pipeline.yaml")
    return str(p) if p.exists() else None


class _Ctx:
    def __init__(self, config_path, overrides, debug=False):
        self.config_path = config_path
        self.overrides = list(overrides)
        self.debug = debug

    def load(self, extra=()) -> PipelineConfig:
        return load_config(self.config_path, self.overrides + list(extra))


_set_option_only = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                                help="override a config value, e.g. --set stage3.epochs=2 (repeatable)")


def _sub_config(ctx, param, value):
    """``--config`` after the subcommand: replaces the one given before it (or the default)."""
    if value is not None:
        ctx.ensure_object(_Ctx).config_path = value


def _sub_debug(ctx, param, value):
    if value:
        ctx.ensure_object(_Ctx).debug = True


_config_option = click.option("--config", type=UserPath(dir_okay=False), default=None, expose_value=False,
                              callback=_sub_config, help="pipeline config (also accepted before the command)")
_debug_option = click.option("--debug", is_flag=True, expose_value=False, callback=_sub_debug,
                             help="show the traceback of an error (also accepted before the command)")


def _set_option(f):
    """--set, --config and --debug: accepted after the subcommand as well as before it."""
    return _set_option_only(_config_option(_debug_option(f)))


def _user_error_types() -> tuple[type, ...]:
    """The project's own error types (a user mistake: message, no traceback), plus OSError (a path that
    cannot be read or written). Only modules already imported can have raised theirs."""
    found: list[type] = [ConfigError, OSError, DamagedFileError, OutputExistsError]
    for mod, names in (("neurocs.data.kitti", ("KittiFormatError",)), ("neurocs.run.pipeline", ("PipelineError",)),
                       ("neurocs.data.labels_h5", ("LabelFileError",)),
                       ("neurocs.synth.world", ("SynthConfigError", "WorldPathError"))):
        m = sys.modules.get(mod)
        found += [getattr(m, n) for n in names if m is not None and hasattr(m, n)]
    return tuple(found)


def _user_message(e: BaseException) -> str:
    if isinstance(e, OSError) and (getattr(e, "filename", None) or e.strerror):
        return os_error_message(e)
    return str(e)


def _output_path(path: str, option: str, force: bool = False) -> Path:
    """Check (before any work) that an output file can be written: its folder exists or is created, and it
    replaces no existing file (unless ``force``)."""
    p = Path(path).expanduser()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise click.ClickException(f"{p}: cannot create the folder of {option} ({e.strerror or e})") from None
    if p.is_dir():
        raise click.ClickException(f"{p}: {option} names a folder, expected a file")
    if not os.access(p.parent, os.W_OK):
        raise click.ClickException(f"{p}: the folder of {option} is not writable")
    return claim_output(p, force, what=option)


class _Group(click.Group):
    def invoke(self, ctx):
        """The one place where the project's errors become ``Error: <file>[:<line>]: <what>`` (exit 1)."""
        try:
            return super().invoke(ctx)
        except _user_error_types() as e:
            obj = ctx.find_object(_Ctx)
            if obj is not None and obj.debug:
                raise
            raise click.ClickException(_user_message(e) + "  (--debug shows the traceback)") from None

    def list_commands(self, ctx):
        self._load_plugins()
        return super().list_commands(ctx)

    def get_command(self, ctx, name):
        self._load_plugins()
        return super().get_command(ctx, name)

    def _load_plugins(self):
        if getattr(self, "_plugins_loaded", False):
            return
        self._plugins_loaded = True
        for ep in metadata.entry_points(group="neurocs.commands"):
            if ep.name in self.commands:
                continue
            try:
                self.add_command(ep.load(), ep.name)
            except ImportError as e:  # a stage not installed: its command is absent, say why on use
                @click.command(ep.name, help=f"(unavailable: {e})")
                def _missing(_e=e):
                    raise click.ClickException(f"command unavailable: {_e}")
                self.add_command(_missing, ep.name)


@click.group(cls=_Group)
@click.option("--config", "config_path", type=UserPath(dir_okay=False), default=_default_config,
              help="pipeline config (default: ./pipeline.yaml if present, else built-in defaults)")
@_set_option_only
@click.option("--debug", is_flag=True, help="show the traceback of an error instead of one line")
@click.pass_context
def main(ctx, config_path, overrides, debug):
    """NeurOCS: neural NOCS supervision for monocular 3D car localization."""
    ctx.obj = _Ctx(config_path, overrides, debug)


@main.command()
@click.option("--stages", default="all", show_default=True, help="all | 1 | 2-4 | 1,3")
@click.option("--force", is_flag=True, help="re-run the named stages even if fresh")
@click.option("--nproc", type=int, default=1, show_default=True,
              help="processes per node: N > 1 launches the run under torchrun (DDP for stages 1 and 3, frame shards for 2 and 4)")
@click.option("--nnodes", type=int, default=1, show_default=True, help="nodes for --nproc (several: torchrun c10d rendezvous)")
@click.option("--rdzv-endpoint", default="", help="host:port of the rendezvous when --nnodes > 1")
@click.option("--print-command", is_flag=True, help="print the torchrun command for --nproc / --nnodes instead of running it")
@click.option("--shard", "shard_text", default="", metavar="I/N",
              help="run only part I of N of the frame-sharded stages (2) into the shared runs folder; a run without --shard merges")
@_set_option
@click.pass_obj
def run(obj: _Ctx, stages, force, nproc, nnodes, rdzv_endpoint, print_command, shard_text, overrides):
    """Run the pipeline: skip fresh stages, run stale or missing ones."""
    from neurocs.train import collective as D
    from neurocs.run import launch as L
    from neurocs.run.pipeline import run_pipeline
    cfg = obj.load(overrides)
    if nproc > 1 or nnodes > 1 or print_command:
        if shard_text:
            raise click.ClickException("--shard and --nproc exclude each other (torchrun ranks are the shards)")
        sub = ["run", "--stages", stages] + (["--force"] if force else [])
        for ov in overrides:
            sub += ["--set", ov]
        args = L.cli_args_for(obj.config_path, obj.overrides, sub)
        try:
            shown = L.torchrun_command(nproc, args, nnodes=nnodes, rdzv_endpoint=rdzv_endpoint)
            launch = L.torchrun_command(nproc, args, nnodes=nnodes, rdzv_endpoint=rdzv_endpoint, launcher="python")
        except ValueError as e:
            raise click.ClickException(str(e)) from None
        if print_command:
            click.echo(L.format_command(shown))
            return
        import subprocess
        click.echo(f"launching: {L.format_command(shown)}", err=True)
        rc = subprocess.call(launch)
        if rc != 0:
            raise click.ClickException(f"torchrun exited with status {rc}")
        return
    shard = D.current_shard()
    if shard_text:
        if shard.group:
            raise click.ClickException("--shard inside torchrun: the ranks already are the shards")
        try:
            shard = D.parse_shard(shard_text)
        except ValueError as e:
            raise click.ClickException(str(e)) from None
    records = run_pipeline(cfg, stages, force=force, shard=shard if shard.distributed else None)
    if not shard.is_main or (shard.distributed and not shard.group):
        return
    click.echo("\nsummary:")
    for r in records:
        state = f"ran in {r.seconds:.1f} s" if r.ran else "fresh (skipped)"
        click.echo(f"  {r.name:16s} {r.key}  {state}  {r.path}")
    try:
        from neurocs.reports.report import write_report
    except ImportError:
        return
    from neurocs.run.pipeline import discover_stages
    if any(r.name in list(discover_stages())[-1:] for r in records):     # the run reached the last stage
        path = write_report(cfg, records)
        click.echo(f"report: {path}")


@main.command()
@_set_option
@click.pass_obj
def status(obj: _Ctx, overrides):
    """Show each stage as fresh, stale, partial or missing."""
    from neurocs.run.pipeline import pipeline_status
    cfg = obj.load(overrides)
    rows = pipeline_status(cfg)
    click.echo(f"run {cfg.run.name!r} in {cfg.run.runs_dir}")
    for s in rows:
        click.echo(f"  {s.name:16s} {s.key}  {s.state:8s} {s.created}  {s.detail}")


@main.command()
@click.option("--docs", is_flag=True, help="list every field with its default and documentation")
@_set_option
@click.pass_obj
def config(obj: _Ctx, docs, overrides):
    """Print the resolved configuration (YAML)."""
    cfg = obj.load(overrides)
    if docs:
        for key, default, doc in describe_fields(PipelineConfig):
            click.echo(f"{key:36s} {default:24s} {doc}" if default else f"\n[{key}] {doc}")
        return
    click.echo(dump_config(cfg), nl=False)


@main.command("results")
@click.argument("run_dirs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False))
@click.option("--bench", "bench_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="a bench JSON to add (bench/bench_detector_budget.py, bench/bench_student.py)")
@click.option("--ablation", "ablation_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="an ablation JSON of `neurocs-pipeline ablate` to add (its --out with .json)")
@click.option("--candidate", "candidate_dirs", multiple=True, type=click.Path(exists=True, file_okay=False),
              help="a run of a candidate setting, tabled beside the published runs of its world (not in their statistics)")
@click.option("--out", "out_file", default="docs/RESULTS.md", show_default=True, type=click.Path(dir_okay=False))
@click.option("--readme", "readme", type=click.Path(exists=True, dir_okay=False),
              help="also rewrite this README's headline block (between its results:headline markers)")
def results_cmd(run_dirs, bench_files, ablation_files, candidate_dirs, out_file, readme):
    """Write the results document (docs/RESULTS.md) from runs' summary.json (runs/<name>/), bench and ablation JSON."""
    from neurocs.reports.results import write_results
    try:
        out = write_results(run_dirs, Path(out_file), bench_files, Path(readme) if readme else None, ablation_files,
                            candidate_dirs)
    except (ValueError, FileNotFoundError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {out}")


@main.command("eval")
@click.option("--labels", "label_dir", required=True, type=UserPath(exists=True, file_okay=False), help="label_2 folder")
@click.option("--results", "result_dir", required=True, type=UserPath(exists=True, file_okay=False), help="result files folder")
@click.option("--split", "split_file", type=UserPath(exists=True, dir_okay=False), help="ImageSets file of frame ids (default: all label files)")
@click.option("--json", "json_file", type=UserPath(dir_okay=False), help="write the AP figures as JSON (a new file, or --force)")
@click.option("--pr", "pr_png", type=UserPath(dir_okay=False), help="draw PR curves into this PNG (a new file, or --force)")
@click.option("--protocol", type=click.Choice(["python", "devkit"]), default="python", show_default=True)
@click.option("--class", "current_class", default="Car", show_default=True,
              type=click.Choice(["Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"], case_sensitive=False),
              help="the evaluated class")
@click.option("--allow-missing", is_flag=True,
              help="evaluate even when more than half of the frames have no result file (they count as empty)")
@click.option("--allow-empty", is_flag=True,
              help="evaluate even when the results hold no row at all (an empty detector output is meant)")
@click.option("--force", is_flag=True, help="replace existing --json / --pr files")
@_debug_option
def eval_cmd(label_dir, result_dir, split_file, json_file, pr_png, protocol, current_class, allow_missing,
             allow_empty, force):
    """KITTI AP40 / AP11 (2D, BEV, 3D, AOS) of result files against labels, on the CPU."""
    from neurocs import evaluation
    from neurocs.data.kitti import KittiFormatError, read_split
    json_path = _output_path(json_file, "--json", force) if json_file else None
    pr_path = _output_path(pr_png, "--pr", force) if pr_png else None
    if json_path is not None and pr_path is not None and json_path.resolve() == pr_path.resolve():
        raise click.ClickException(f"{json_path}: --json and --pr name the same file")
    ids = read_split(split_file) if split_file else None
    if split_file and not ids:
        raise KittiFormatError(f"{split_file}: the split file lists no frame ids")
    res = evaluation.evaluate_dirs(label_dir, result_dir, ids, current_class=current_class, protocol=protocol,
                                   max_missing_fraction=1.0 if allow_missing else 0.5,
                                   log=lambda s: click.echo(s, err=True), allow_empty=allow_empty)
    click.echo(evaluation.format_table(res))
    if json_path:
        from neurocs.utils.atomic import atomic_write_text
        atomic_write_text(json_path, json.dumps(res.to_json(), indent=2))
    if pr_path:
        evaluation.plot_pr_curves(res, pr_path)


@main.command()
@click.option("--out", "out_dir", required=True, type=UserPath(file_okay=False), help="folder of the new world")
@click.option("--frames", type=int, default=None, help="number of frames (default: synth.frames of the config)")
@click.option("--seed", type=int, default=None, help="seed, >= 0 (default: synth.seed of the config)")
@click.option("--preview", is_flag=True, help="write preview.png with boxes, masks and Lidar drawn on frames")
@click.option("--force", is_flag=True, help="replace a world this command wrote at --out (never other files)")
@_set_option
@click.pass_obj
def synth(obj: _Ctx, out_dir, frames, seed, preview, force, overrides):
    """Generate the synthetic KITTI-format world (and its simulated base detector)."""
    import dataclasses
    from neurocs.run.config import check_ranges
    from neurocs.synth import generate_world, write_preview
    full = obj.load(overrides)
    changes = {k: v for k, v in (("frames", frames), ("seed", seed)) if v is not None}
    cfg = dataclasses.replace(full.synth, **changes)
    try:
        check_ranges(dataclasses.replace(full, synth=cfg))
    except ConfigError as e:
        opts = " / ".join(f"--{k}" for k in changes if f"synth.{k} =" in str(e))
        raise ConfigError(f"{e}" + (f" (given by {opts})" if opts else "")) from None
    out = Path(out_dir)
    if (out / "world.json").exists() and not force:
        raise click.ClickException(f"{out}: already holds a world (world.json exists); choose another --out, or "
                                   f"pass --force to replace it (only a world this command wrote is replaced)")
    generate_world(cfg, out, progress=True)  # WorldPathError / SynthConfigError: reported by _Group.invoke
    if preview:
        from neurocs.data.kitti import read_split
        ids = read_split(out / "ImageSets" / "train.txt")[:4]
        write_preview(out, out / "preview.png", ids)
        click.echo(f"preview: {out / 'preview.png'}")
    click.echo(f"world written to {out}")


@main.command()
@click.option("--rows", default=None, help="comma-separated row names (default: all; see neurocs/run/ablate.py)")
@click.option("--out", "out_file", default="runs/ablation", show_default=True, type=UserPath(dir_okay=False),
              help="write <out>.md and <out>.json (new files, tables ablate wrote, or --force)")
@click.option("--force", is_flag=True, help="replace <out>.md / <out>.json even if ablate did not write them")
@click.option("--ref-seeds", default="", help="also run row M with these run.seed values (comma-separated, "
              "e.g. 1,2): their spread tells which differences are noise")
@_set_option
@click.pass_obj
def ablate(obj: _Ctx, rows, out_file, ref_seeds, force, overrides):
    """The paper's ablations on the synthetic world, side by side (AP40 3D Moderate, PnP / + fusion)."""
    from neurocs.run import ablate as A
    from neurocs.run.paths import claim_outputs
    from neurocs.run.pipeline import PipelineError
    out = Path(out_file)
    claim_outputs([out.with_suffix(".json"), out.with_suffix(".md")], force, A.written_by_ablate, "--out")
    try:
        seeds = [int(x) for x in ref_seeds.split(",") if x.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated integers, got {ref_seeds!r}",
                                 param_hint="--ref-seeds") from None
    try:
        res = A.run_ablation(obj.config_path, obj.overrides + list(overrides),
                             rows.split(",") if rows else None, log=lambda s: click.echo(s, err=True),
                             on_row=lambda r: A.write_results(r, out),
                             ref_seeds=seeds)
    except (PipelineError, ValueError, ConfigError) as e:
        raise click.ClickException(str(e)) from None
    click.echo(A.format_markdown(res))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
