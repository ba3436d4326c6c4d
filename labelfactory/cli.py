"""The ``labelfactory`` command line: run, status, inspect, synth, one command per stage, and QA tools.

Domain errors (:class:`labelfactory.errors.LabelFactoryError`) print one clear message and exit
non-zero (1 failed, 2 usage/config, 3 partial: some frames skipped) without a traceback unless
``--debug``.
"""

from __future__ import annotations

import functools
import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from labelfactory import __version__
from labelfactory.errors import LabelFactoryError

app = typer.Typer(
    name="labelfactory",
    no_args_is_help=True,
    rich_markup_mode="rich",
    pretty_exceptions_show_locals=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Offline pseudo-label factory for open-world 3D object detection.",
)
#: off a terminal (a pipe, a file, CI logs) tables and reports are not hard-wrapped at 80 columns.
_PIPE_WIDTH = 400
console = Console(width=None if sys.stdout.isatty() else _PIPE_WIDTH)
err_console = Console(stderr=True, width=None if sys.stderr.isatty() else _PIPE_WIDTH)
_STATE = {"debug": False}

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", "-c", help="run config (TOML)", dir_okay=False)]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", "-s", help="override: section.key=value (repeatable)")]
WorkersOpt = Annotated[Optional[int], typer.Option("--workers", "-w", help="local dask workers (1 = serial)")]
SchedulerOpt = Annotated[Optional[str], typer.Option("--scheduler", envvar="DASK_SCHEDULER_ADDRESS", help="existing dask scheduler, tcp://HOST:PORT")]
OnErrorOpt = Annotated[Optional[str], typer.Option("--on-error", help="fail (default) or skip: record failing frames and continue")]
AllowStaleOpt = Annotated[bool, typer.Option(
    "--allow-stale", help="read stages that are not fresh for this config (made with another config, stage version or "
    "input) with a warning line per stage; without it such a read is refused with the command that brings them up to date")]


def handle_errors(fn):
    """Map domain errors to a message and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except LabelFactoryError as exc:
            if _STATE["debug"]:
                raise
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False, markup=True, soft_wrap=True)
            raise typer.Exit(code=exc.exit_code) from None

    return wrapper


def _version(value: bool):
    if value:
        console.print(f"labelfactory {__version__}")
        raise typer.Exit()


@app.callback()
def main_callback(
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="log more")] = False,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="print the version")] = False,
):
    _STATE["debug"] = debug
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")


def _load(config: Path | None, overrides: list[str] | None, workers=None, scheduler=None, on_error=None):
    from labelfactory.config import load_config

    extra = list(overrides or [])
    if workers is not None:
        extra.append(f"run.workers={workers}")
    if scheduler:
        extra.append(f'run.scheduler="{scheduler}"')
    if on_error:
        extra.append(f'run.on_error="{on_error}"')
    return load_config(config, extra)


def _runner(cfg):
    from labelfactory.runtime.runner import Runner

    return Runner(cfg, console=err_console)


@app.command()
@handle_errors
def run(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    until: Annotated[Optional[str], typer.Option("--until", help="run this stage and everything it needs")] = None,
    force: Annotated[Optional[list[str]], typer.Option("--force", help="recompute this stage (repeatable)")] = None,
    workers: WorkersOpt = None,
    scheduler: SchedulerOpt = None,
    on_error: OnErrorOpt = None,
):
    """Run every missing or stale stage in dependency order (resumes partial runs)."""
    cfg = _load(config, set_, workers, scheduler, on_error)
    runner = _runner(cfg)
    _execute(runner, config, until=until, force=force)
    for line in _holdout_lines(runner):
        err_console.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)


def _holdout_lines(runner, plans=None) -> list[str]:
    """The holdout's warnings over the run's scenes (none while the source stage is not fresh)."""
    from labelfactory.config import holdout_warnings

    plans = plans if plans is not None else runner.plan([runner.dag.source])
    if not plans.get(runner.dag.source) or not all(p.fresh for p in plans[runner.dag.source]):
        return []
    return holdout_warnings(runner.config.holdout, sorted(runner.planner.scenes(plans)))


def _dataset_pending(cfg) -> str | None:
    """Why planning would have to write the dataset first (a synthetic one not generated yet), or None."""
    from labelfactory.data.synthetic_tables import SyntheticConfig

    root = Path(cfg.dataset.root)
    if isinstance(cfg.dataset, SyntheticConfig) and not any(root.glob("v1.0-*")):
        return (f"dataset.root {root} holds no dataset yet (kind synthetic: `labelfactory run` generates it); "
                "nothing was planned or written")
    return None


def _failure_lines(store, stages, per_stage: int = 3) -> list[str]:
    """Why frames or shards failed: up to ``per_stage`` of each stage, then where the rest are."""
    out = []
    for name in stages:
        items = [(f"shard {f['shard']}", f["error"], f["message"]) for f in store.shard_failures(name)]
        items += [(f"frame {f.get('frame_id', '')}", f.get("error", ""), f.get("message", ""))
                  for rec in store.records(name).values() for f in rec.failed if f.get("error") != "UpstreamFailed"]
        out += [f"{name} {where}: {err}: {msg}" for where, err, msg in items[:per_stage]]
        if len(items) > per_stage:
            out.append(f"{name}: {len(items) - per_stage} more")
    if out:
        out.append(f"all failures: {store.failures_path}")
    return out


class _Terminated(BaseException):
    """SIGTERM, raised in the driver like KeyboardInterrupt (stage code never catches it)."""


def _execute(runner, config_path: Path | None, **selection) -> None:
    """``runner.run(**selection)``; on SIGINT/SIGTERM one line on what was kept and how to resume
    (exit 130 / 143), otherwise the end-of-run summary."""
    import signal
    import threading
    import time

    from labelfactory import summary

    def on_term(signum, frame):
        raise _Terminated()

    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, on_term) if main else None
    t0 = time.time()
    try:
        runner.run(**selection)
    except (KeyboardInterrupt, _Terminated) as exc:
        name = "SIGINT" if isinstance(exc, KeyboardInterrupt) else "SIGTERM"
        try:
            runner.store.mark_interrupted(runner.current_stage or "", name)
        except OSError:
            pass
        for line in summary.interrupted(runner, name, config_path):
            err_console.print(line, highlight=False, markup=False, soft_wrap=True)
        raise typer.Exit(code=130 if name == "SIGINT" else 143) from None
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
        runner.close()
    for line in summary.finished(runner, time.time() - t0, config_path):
        err_console.print(line, highlight=False, markup=False, soft_wrap=True)


def _status_plans(runner) -> tuple[dict, str | None]:
    """The plans ``status`` shows, and a note when the source stage was judged by its records: where
    building the dataset adapter would unpickle the dataset's index (nuscenes-info) and that file
    is older than the source stage's records, nothing is unpickled; otherwise a run's plans."""
    from labelfactory.data.adapters import pickled_index

    try:
        index = pickled_index(runner.config.dataset)
    except LabelFactoryError:
        index = None  # planning names the problem
    source = runner.dag.source
    recs = runner.store.records(source)
    if index is None or not recs or index.stat().st_mtime >= min(r.created for r in recs.values()):
        return runner.plan(), None
    return runner.planner.plan_for_reading(runner.dag.order), (
        f"{source} is judged by its records: {index.name} is older than them and was not read "
        "(`labelfactory run` reads it and checks the sensor files)")


@app.command()
@handle_errors
def status(config: ConfigOpt = None, set_: SetOpt = None):
    """Per stage: shards done / total, stale, failed."""
    from rich.table import Table

    cfg = _load(config, set_)
    runner = _runner(cfg)
    pending = _dataset_pending(cfg)
    if pending:
        console.print(f"run {cfg.run.dir}: {pending}", highlight=False, markup=False, soft_wrap=True)
        return
    plans, note = _status_plans(runner)
    table = Table(title=f"run {cfg.run.dir}")
    for col in ("stage", "done", "total", "stale", "failed", "why stale"):
        table.add_column(col)
    for name, ps in plans.items():
        done = sum(p.fresh for p in ps)
        failed = len(runner.store.shard_failures(name)) + runner.failed_frames(name)
        reasons = sorted({p.reason for p in ps if not p.fresh})
        table.add_row(name, str(done), str(len(ps)), str(len(ps) - done), str(failed), ", ".join(reasons))
    console.print(table)
    if note:
        console.print(f"note: {note}", highlight=False, markup=False, soft_wrap=True)
    for line in _failure_lines(runner.store, plans):
        console.print(f"failed: {line}", highlight=False, markup=False, soft_wrap=True)
    from labelfactory.summary import dropped_lines

    for line in dropped_lines(runner.store, plans):  # what stages dropped, per reason and class
        console.print(line, highlight=False, markup=False, soft_wrap=True)
    for line in _holdout_lines(runner, plans):
        console.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)
    stopped = runner.store.interrupted()
    if stopped:
        import datetime as dt

        when = dt.datetime.fromtimestamp(stopped.get("time", 0), dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
        console.print(f"interrupted ({stopped.get('signal', '?')}) during {stopped.get('stage') or '?'} at {when}; "
                      f"resume with: labelfactory run{f' -c {config}' if config else ''}", highlight=False, markup=False)


@app.command()
@handle_errors
def inspect(path: Annotated[Path, typer.Argument(help="a shard (.parquet) or a stage directory")],
            rows: Annotated[int, typer.Option("--rows", "-n", help="rows to show")] = 5):
    """Print a shard's schema, metadata, row groups, row count and first rows."""
    from labelfactory.store.inspect import describe

    typer.echo(describe(path, rows))


@app.command()
@handle_errors
def synth(
    out: Annotated[Path, typer.Option("--out", help="dataset directory to write")] = Path("data/synthetic"),
    frames: Annotated[int, typer.Option("--frames", help="number of frames")] = 40,
    scenes: Annotated[int, typer.Option("--scenes", help="number of scenes")] = 4,
    seed: Annotated[int, typer.Option("--seed", help="random seed")] = 0,
    width: Annotated[int, typer.Option("--width", help="camera image width")] = 800,
    height: Annotated[int, typer.Option("--height", help="camera image height")] = 450,
):
    """Generate a synthetic driving dataset in the nuScenes v1.0 table layout."""
    from rich.progress import Progress

    from labelfactory.data.synthetic import generate

    with Progress(console=err_console, transient=True) as progress:
        task = progress.add_task("synth", total=frames)
        generate(out, frames=frames, scenes=scenes, seed=seed, width=width, height=height,
                 progress=lambda n=1: progress.advance(task, n))
    console.print(f"wrote {frames} frames in {scenes} scene(s) to {out}")


@app.command("config")
@handle_errors
def show_config(config: ConfigOpt = None, set_: SetOpt = None):
    """Print the effective configuration (defaults when no file is given) as TOML: every key, unset
    ones commented out, each with its description."""
    from labelfactory.config_reference import config_reference

    typer.echo(config_reference(_load(config, set_)))


def _box_stages() -> str:
    from labelfactory.report.run import box_stages

    return ", ".join(box_stages())


#: the stages with 3D boxes (what report, eval and viz take as --stage), for the help texts.
_BOX_STAGES = _box_stages()

report_app = typer.Typer(no_args_is_help=True, help="Quality reports (Markdown + JSON + PNG) of a run's labels.")
app.add_typer(report_app, name="report")


@report_app.command("proposals")
@handle_errors
def report_proposals(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    stage: Annotated[str, typer.Option("--stage", help=f"stage to score: {_BOX_STAGES}")] = "gbs",
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/STAGE)")] = None,
    allow_stale: AllowStaleOpt = False,
):
    """Precision, recall, AP (centre distance and 3D IoU), errors and AR of proposals vs full GT."""
    from labelfactory.report.run import report_stage

    cfg = _load(config, set_)
    paths = report_stage(cfg, stage, out, allow_stale=allow_stale)
    console.print(f"report: {paths['markdown']}")


@report_app.command("heldout")
@handle_errors
def report_heldout(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/heldout)")] = None,
    allow_stale: AllowStaleOpt = False,
):
    """On held-out scenes, unseen classes: AP / recall of the GBS proposals, the fused pool and the student."""
    from labelfactory.report.heldout import heldout_table

    typer.echo(heldout_table(_load(config, set_), out, allow_stale))


@report_app.command("pool")
@handle_errors
def report_pool(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/pool)")] = None,
    allow_stale: AllowStaleOpt = False,
):
    """Unseen-class pool quality on held-out scenes: GBS only, local only, global only, fused."""
    from labelfactory.report.pool import pool_report

    cfg = _load(config, set_)
    markdown, _ = pool_report(cfg, out, allow_stale)
    typer.echo(markdown)


experiment_app = typer.Typer(no_args_is_help=True, help="Experiments that train and compare several variants.")
app.add_typer(experiment_app, name="experiment")


@experiment_app.command("ablation")
@handle_errors
def experiment_ablation(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/ablation)")] = None,
):
    """The open-world ablation: student on (a) seen GT, (b) + GBS, (c) + fused pool, (d) (c) + HPD."""
    from labelfactory.experiments.ablation import run_ablation

    cfg = _load(config, set_)
    result = run_ablation(cfg, out_dir=out, console=err_console)
    typer.echo(result.markdown if hasattr(result, "markdown") else result.paths["markdown"].read_text())


@experiment_app.command("seeds")
@handle_errors
def experiment_seeds(
    report: Annotated[str, typer.Argument(help="the report to spread: pool or ablation")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    seeds: Annotated[str, typer.Option("--seeds", help="seeds of the learned stages, comma-separated")] = "0,1,2",
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/seeds)")] = None,
):
    """A learned result over several seeds (nested runs RUN/seeds/seed-S): mean ± spread per cell."""
    from labelfactory.experiments.seeds import parse_seeds, run_seeds

    cfg = _load(config, set_)
    typer.echo(run_seeds(cfg, report, parse_seeds(seeds), out_dir=out, console=err_console).markdown)


@app.command("eval")
@handle_errors
def eval_cmd(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    stage: Annotated[str, typer.Option("--stage", help=f"stage whose boxes are scored: {_BOX_STAGES}")] = "fuse",
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/reports/eval_STAGE)")] = None,
    frames: Annotated[str, typer.Option("--frames", help="frames scored: all, heldout (scenes of [holdout], nothing "
                                                         "trained on them) or train")] = "all",
    allow_stale: AllowStaleOpt = False,
):
    """nuScenes mAP / NDS (devkit-exact), AP on seen and unseen classes, per-class table."""
    from labelfactory.eval.run import eval_stage
    from labelfactory.report.run import check_box_stage

    cfg = _load(config, set_)
    check_box_stage(stage)
    _, paths = eval_stage(cfg, stage, out, allow_stale=allow_stale, frame_set=frames)
    console.print(paths["markdown"].read_text(), highlight=False, markup=False)


@app.command("export")
@handle_errors
def export_cmd(
    fmt: Annotated[str, typer.Option("--format", help="kitti, nuscenes-submission, nuscenes-annotations, mmdet3d, openpcdet")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    stage: Annotated[str, typer.Option("--stage", help="stage whose boxes are exported (fuse, predict, ...)")] = "fuse",
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/export/FORMAT)")] = None,
    allow_stale: AllowStaleOpt = False,
):
    """Write the pool (or predictions) in a format other tools read; export.json counts what was left out."""
    from labelfactory.export import export_stage

    cfg = _load(config, set_)
    paths = export_stage(cfg, stage, fmt, out, allow_stale)
    info = json.loads(paths[-1].read_text())
    left = ", ".join(f"{n} {why}" for why, n in info["rows_left_out"].items()) or "none"
    console.print(f"wrote {len(paths)} file(s) to {paths[-1].parent}: {info['rows_written']} of {info['rows']} rows "
                  f"of {stage} as {fmt} (left out: {left})", highlight=False, markup=False)


@app.command()
@handle_errors
def viz(
    config: ConfigOpt = None,
    set_: SetOpt = None,
    stage: Annotated[Optional[str], typer.Option("--stage", help=f"labels to draw ({_BOX_STAGES}); none: GT only")] = "gbs",
    frame: Annotated[Optional[list[str]], typer.Option("--frame", help="frame id (repeatable)")] = None,
    frames: Annotated[int, typer.Option("--frames", help="render the first N frames into one folder")] = 4,
    out: Annotated[Optional[Path], typer.Option("--out", help="output folder (default RUN/viz)")] = None,
    cameras: Annotated[bool, typer.Option("--cameras/--no-cameras", help="also render camera PNGs")] = True,
    allow_stale: AllowStaleOpt = False,
):
    """BEV and per-camera PNGs: GT in green, labels coloured by source."""
    from labelfactory.report.run import render_run

    cfg = _load(config, set_)
    if out is None:
        from labelfactory.store.run import RunStore

        out = RunStore(cfg.run.dir).viz_dir()
    paths = render_run(cfg, stage or None, out, frames=frame, count=frames, cameras=cameras, allow_stale=allow_stale)
    console.print(f"wrote {len(paths)} PNG(s) to {out}")


def _stage_command(name: str, description: str):
    @handle_errors
    def command(
        config: ConfigOpt = None,
        set_: SetOpt = None,
        force: Annotated[bool, typer.Option("--force", help="recompute every shard of this stage")] = False,
        workers: WorkersOpt = None,
        scheduler: SchedulerOpt = None,
        on_error: OnErrorOpt = None,
    ):
        cfg = _load(config, set_, workers, scheduler, on_error)
        _execute(_runner(cfg), config, only=[name], force=[name] if force else None)

    command.__doc__ = f"Run stage [bold]{name}[/]: {description} (upstream stages must be fresh)."
    command.__name__ = f"stage_{name}"
    return command


def _register_stages() -> None:
    from labelfactory.stages import all_stages

    for name, stage in all_stages().items():
        app.command(name, rich_help_panel="Stages")(_stage_command(name, stage.description))


_register_stages()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
