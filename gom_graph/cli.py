"""The ``gom-graph`` command line (see docs/cli.md).

Every command catches ``GomGraphError`` (bad input, missing weights) and prints one line,
``error: ...``, with exit code 1; anything else is a bug and prints one line with exit code 2
(``--verbose`` shows its traceback).
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable, Optional

import typer
from rich.console import Console
from rich.table import Table

from gom_graph.errors import GomGraphError, InputError

app = typer.Typer(
    name="gom-graph", add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
    help="Object-level mapping from sparse RGB-D views with a 3D diffusion shape prior.",
)
console = Console(highlight=False)
err_console = Console(stderr=True, highlight=False)
log = logging.getLogger("gom_graph")

DEMO_OUTPUT = Path("outputs/demo")
SUMMARY_WIDTH = 100
"""The summary table is laid out at least this wide (80 columns wrap its cells)."""
REPO_ROOT = Path(__file__).resolve().parents[1]


class _State:
    verbose: int = 0


STATE = _State()


# ----------------------------------------------------------------------------- plumbing
def setup_logging(verbose: int) -> None:
    """Warnings only by default; -v info, -vv debug. Replaces any earlier handler of ours."""
    from rich.logging import RichHandler

    level = {0: logging.WARNING, 1: logging.INFO}.get(verbose, logging.DEBUG)
    for handler in list(log.handlers):
        if getattr(handler, "_gom_graph", False):
            log.removeHandler(handler)
    handler = RichHandler(console=err_console, show_path=False, show_time=verbose > 0,
                          rich_tracebacks=False)
    handler._gom_graph = True  # type: ignore[attr-defined]
    handler.setLevel(level)
    log.addHandler(handler)
    # Only raise the package logger's verbosity when asked; NOTSET defers to the root logger.
    log.setLevel(level if verbose else logging.NOTSET)


def quiet_library_progress() -> None:
    """No progress bars from huggingface / transformers (the text encoder's "Loading weights"):
    gom-graph draws its own. The variable also reaches Ray workers and later imports."""
    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    if "transformers" in sys.modules:  # imported already: its flag was read at import
        sys.modules["transformers"].utils.logging.disable_progress_bar()


def fail(message: str, code: int = 1) -> None:
    err_console.print(f"error: {message}", markup=False, soft_wrap=True)
    raise typer.Exit(code)


def handles_errors(command: Callable) -> Callable:
    """Turn expected errors into one ``error: ...`` line and a non-zero exit code."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except GomGraphError as err:
            if STATE.verbose > 1:
                log.exception("details")
            fail(str(err))
        except KeyboardInterrupt:
            fail("interrupted; nothing was written", code=130)
        except Exception as err:  # a bug: one line, traceback with --verbose
            if STATE.verbose:
                raise
            fail(f"internal error ({type(err).__name__}: {err}); run with -v for the traceback", 2)

    return wrapper


def package_version() -> str:
    """The installed package's version (the source tree's when it is not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("gom-graph")
    except PackageNotFoundError:
        from gom_graph import __version__

        return __version__


def _print_version(value: bool) -> None:
    if value:
        console.print(f"gom-graph {package_version()}")
        raise typer.Exit()


@app.callback()
def main_options(
    verbose: int = typer.Option(0, "--verbose", "-v", count=True,
                                help="More logging: -v info, -vv debug (and tracebacks)."),
    version: bool = typer.Option(False, "--version", callback=_print_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    """gom-graph: turn a few one-sided RGB-D views into complete, posed, textured objects."""
    STATE.verbose = verbose
    setup_logging(verbose)
    quiet_library_progress()


ConfigOption = typer.Option(None, "--config", "-c", help="YAML config file (see gom_graph/configs/default.yaml).")
SetOption = typer.Option(None, "--set", help="Override a config value: section.key=value (repeatable).")
OverwriteOption = typer.Option(False, "--overwrite", help="Replace an existing output folder.")


def _progress() -> bool:
    return STATE.verbose < 2


# ----------------------------------------------------------------------------- summary
def _fmt(value: Optional[float], scale: float = 1.0, digits: int = 3) -> str:
    return "-" if value is None else f"{value * scale:.{digits}f}"


def summary_table(summary: Any) -> Table:
    """One row per mapped object: pose, size and (when ground truth exists) metrics."""
    from rich import box

    table = Table(title=f"{summary.sequence}: {len(summary.result.objects)} objects from "
                        f"{summary.num_frames} frames ({summary.seconds:.1f} s)",
                  box=box.SIMPLE_HEAD)
    for column in ("id", "category", "centre (m)", "size (m)", "views", "CD (cm)", "F@5cm", "IoU"):
        table.add_column(column, justify="left" if column == "category" else "right")
    for obj in summary.result.objects:
        m = summary.object_metrics.get(obj.object_id, {})
        centre = ",".join(f"{v:.2f}" for v in obj.pose.t_world_obj)
        size = "x".join(f"{2 * v:.2f}" for v in obj.world_box().scale)
        table.add_row(str(obj.object_id), obj.category, centre, size, str(len(obj.observed_frames)),
                      _fmt(m.get("chamfer"), 100, 2), _fmt(m.get("fscore")), _fmt(m.get("iou_aabb")))
    return table


def print_summary(summary: Any) -> None:
    wide = Console(highlight=False, width=max(console.width, SUMMARY_WIDTH))
    wide.print(summary_table(summary))
    for key, value in summary.map_metrics.items():
        console.print(f"  {key}: {value:.4f}")
    if summary.skipped:
        console.print(f"  skipped: {len(summary.skipped)} (run with -v to see each)")
    console.print(f"outputs: {summary.output_dir}")


# ----------------------------------------------------------------------------- map / demo
ExecutorOption = typer.Option(None, "--executor",
                              help="Where per-object refinement runs: local (default) or ray.")
RayAddressOption = typer.Option(None, "--ray-address",
                                help="Ray cluster to join (auto, or ray://host:10001); "
                                     "without it a local Ray instance is started.")


def executor_overrides(executor: str | None, ray_address: str | None) -> list[str]:
    """Config overrides of the --executor / --ray-address options."""
    overrides = [f"executor.name={executor}"] if executor else []
    return overrides + ([f"executor.ray_address={ray_address}"] if ray_address else [])


EMPTY_MAP_EXIT_CODE = 2
"""Exit code of a map run that mapped no object (without --allow-empty)."""


def mask_source_names() -> list[str]:
    """``--masks`` values naming a source: every registered mask source but ``folder`` (which
    ``--masks DIR`` names); anything else is a mask folder."""
    from gom_graph.masks import config  # noqa: F401  (fills MASK_SOURCES)
    from gom_graph.registry import MASK_SOURCES

    return [name for name in MASK_SOURCES.names() if name != "folder"]


def mask_overrides(masks: str | None, prompt: str | None) -> list[str]:
    """Config overrides of the --masks / --prompt options."""
    import json

    overrides, sources = [], mask_source_names()
    if masks in sources:
        overrides.append(f"masks.source={masks}")
    elif masks is not None:
        if not Path(masks).is_dir():
            raise InputError(f"--masks {masks}: neither a source ({', '.join(sources)}) "
                             "nor an existing mask folder")
        overrides += ["masks.source=folder", f"masks.folder={json.dumps(str(masks))}"]
    if prompt is not None:
        if not prompt.strip():
            raise InputError("--prompt is empty; give a text prompt or auto")
        overrides.append(f"masks.prompt={json.dumps(prompt)}")
    return overrides


@app.command("map")
@handles_errors
def map_command(
    sequence: Path = typer.Argument(..., help="Sequence folder."),
    format: Optional[str] = typer.Option(None, "--format", "-f",
                                         help="Dataset format: synthetic, tum or scannet "
                                              "(default: dataset.format of the config, "
                                              "synthetic)."),
    output: Path = typer.Option(..., "--output", "-o", help="Output folder (created atomically)."),
    config: Optional[Path] = ConfigOption,
    set_: Optional[list[str]] = SetOption,
    overwrite: bool = OverwriteOption,
    executor: Optional[str] = ExecutorOption,
    ray_address: Optional[str] = RayAddressOption,
    masks: Optional[str] = typer.Option(None, "--masks",
                                        help="Instance masks: auto (dataset masks, else "
                                             "geometric), dataset, geometric, or a mask folder "
                                             "DIR (docs/formats.md) [default: masks.source]."),
    prompt: Optional[str] = typer.Option(None, "--prompt",
                                         help="One text prompt for every object, or auto: the "
                                              "prior chooses each object's category [default: "
                                              "the labels, else auto]."),
    allow_empty: bool = typer.Option(False, "--allow-empty",
                                     help="Accept a map without objects (exit code 0)."),
) -> None:
    """Map a sequence: odometry, object mapping with the shape prior, outputs and recording.

    SEQUENCE may also be a dataset folder of `gom-graph generate` (with dataset.json): then
    every sequence is mapped into OUTPUT/<name>, as Ray tasks with --executor ray."""
    from gom_graph import pipeline
    from gom_graph.config import load_config
    from gom_graph.stages.batch import run_batch, sequence_folders
    from gom_graph.stages.checks import check_names

    cfg = load_config(config, [*([f"dataset.format={format}"] if format else []),
                               *executor_overrides(executor, ray_address),
                               *mask_overrides(masks, prompt), *(set_ or [])])
    check_names(cfg)  # every plug-in name is known before any frame is read
    batch = sequence_folders(sequence)
    if batch is not None:
        print_batch(run_batch(batch, output, cfg, overwrite))
        return
    summary = pipeline.run_map(sequence, output, cfg, overwrite, show_progress=_progress())
    print_summary(summary)
    if not summary.result.objects and not allow_empty:
        fail(pipeline.empty_map_reason(summary), EMPTY_MAP_EXIT_CODE)


def print_batch(results: list) -> None:
    """One line per sequence of a batch run; exit code 1 when any sequence failed."""
    from rich import box

    table = Table(title="batch mapping", box=box.SIMPLE)
    for name in ("sequence", "objects", "mean IoU", "seconds", "outputs / error"):
        table.add_column(name)
    for sequence, result in results:
        if result.ok:
            v = result.value
            table.add_row(sequence.name, str(v["objects"]), f"{v.get('mean_iou_aabb', float('nan')):.3f}",
                          f"{v['seconds']:.1f}", v["output_dir"])
        else:
            table.add_row(sequence.name, "-", "-", "-", f"failed: {result.error}")
    console.print(table)
    failed = [s.name for s, r in results if not r.ok]
    if failed:
        fail(f"{len(failed)} of {len(results)} sequences failed: {', '.join(failed)}")


@app.command("demo")
@handles_errors
def demo_command(
    output: Path = typer.Option(DEMO_OUTPUT, "--output", "-o", help="Output folder."),
    frames: int = typer.Option(12, help="Frames of the generated test scene."),
    width: int = typer.Option(160, help="Image width of the generated scene."),
    height: int = typer.Option(120, help="Image height of the generated scene."),
    config: Optional[Path] = ConfigOption,
    set_: Optional[list[str]] = SetOption,
    overwrite: bool = OverwriteOption,
    executor: Optional[str] = ExecutorOption,
    ray_address: Optional[str] = RayAddressOption,
) -> None:
    """Generate one small synthetic test scene and map it end to end (CPU, no downloads)."""
    from gom_graph import pipeline
    from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
    from gom_graph.io.atomic import atomic_output_dir

    cfg = load_config(config, [*executor_overrides(executor, ray_address), *(set_ or [])],
                      layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    generate_dataset = _generator()
    with atomic_output_dir(output, overwrite) as staging:
        with console.status("generating a synthetic test scene"):
            scenes = generate_dataset(staging / "scene", n_scenes=1, split="test", seed=cfg.seed,
                                      n_frames=frames, width=width, height=height)
        summary = pipeline.map_into(staging, scenes[0], cfg, show_progress=_progress())
    summary.output_dir = output
    print_summary(summary)
    console.print(f"view the recording: gom-graph view {output / 'recording.rrd'}")


def _generator() -> Callable[..., list[Path]]:
    try:
        from gom_graph.data.generate import generate_dataset
    except ImportError as err:
        raise InputError(f"the synthetic scene generator is not available: {err}") from None
    return generate_dataset


# ----------------------------------------------------------------------------- generate
@app.command("generate")
@handles_errors
def generate_command(
    output: Path = typer.Option(..., "--output", "-o", help="Output folder for the scenes."),
    scenes: int = typer.Option(1, "--scenes", "-n", min=1, help="Number of scenes."),
    split: str = typer.Option("test", help="Shape split: train or test."),
    seed: int = typer.Option(0, help="Random seed."),
    trajectory: str = typer.Option("one-sided", help="Camera trajectory kind."),
    frames: int = typer.Option(30, min=1, help="Frames per scene."),
    width: int = typer.Option(320, min=8, help="Image width."),
    height: int = typer.Option(240, min=8, help="Image height."),
    overwrite: bool = OverwriteOption,
) -> None:
    """Generate synthetic RGB-D scenes with ground-truth objects (atomically)."""
    from gom_graph.io.atomic import atomic_output_dir

    generate_dataset = _generator()
    with atomic_output_dir(output, overwrite) as staging:
        with console.status(f"generating {scenes} scene(s)"):
            paths = generate_dataset(staging, n_scenes=scenes, split=split, seed=seed,
                                     trajectory=trajectory, n_frames=frames, width=width,
                                     height=height)
        names = [Path(p).relative_to(staging) for p in paths]
    for name in names:
        console.print(str(output / name))


# ----------------------------------------------------------------------------- train-prior
@app.command("train-prior")
@handles_errors
def train_prior_command(
    config: Optional[Path] = ConfigOption,
    set_: Optional[list[str]] = SetOption,
) -> None:
    """Train the bundled shape decoder and diffusion prior on procedural shapes (CPU).

    Settings: gom_graph.prior.training.BundledTrainConfig, e.g. --set prior.steps=2000
    --set decoder.iterations=600 --set output_dir=/tmp/weights."""
    from gom_graph.config import load_train_prior_config
    from gom_graph.prior import training

    train_config = load_train_prior_config(config, set_ or [])
    prior = training.train_bundled(train_config)
    console.print(f"bundled prior ({len(prior.categories)} categories: {', '.join(prior.categories)}) "
                  f"written to {train_config.output_dir or 'the package weight folders'}")


# ----------------------------------------------------------------------------- bench
BENCH_MODULES: dict[str, str] = {
    "mapping": "gom_graph_bench.commands.mapping",
    "graph": "gom_graph_bench.commands.graph",
    "ood": "gom_graph_bench.commands.ood",
    "tum-cabinet": "gom_graph_bench.commands.tum_cabinet",
}
"""Suites installed with the package (``gom_graph_bench``, beside the library): suite name ->
entry-point module, run as ``python -m MODULE``."""
BENCH_SCRIPTS: dict[str, str] = {
    "object-mapper": "bench_object_mapper.py",
    "factors": "bench_factors.py",
    "fitting": "bench_fitting.py",
    "generation": "bench_generation.py",
    "odometry-tum": "bench_odometry_tum.py",
    "render-speed": "bench_render_speed.py",
    "ray": "bench_ray.py",
    "generation-prior": "bench_generation_prior.py",
    "pose-init": "bench_pose_init.py",
    "masks": "bench_masks.py",
}
"""Suites that exist only as scripts in a source checkout's ``benchmarks/``: name -> script."""
BENCH_SUITES: list[str] = [*BENCH_MODULES, *BENCH_SCRIPTS]
"""Every suite of ``gom-graph bench`` (each prints what it measured)."""


def bench_command_line(suite: str, args: list[str]) -> list[str]:
    """The command that runs ``suite`` with ``args``: the installed entry point, or the script of
    the source checkout (an InputError, with the path looked for, when there is none)."""
    if suite in BENCH_MODULES:
        import importlib.util

        module = BENCH_MODULES[suite]
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            raise InputError(f"benchmark '{suite}' needs the package gom_graph_bench ({module}), "
                             "which is not installed; reinstall gom-graph (pip install .)")
        return [sys.executable, "-m", module, *args]
    if suite not in BENCH_SCRIPTS:
        raise InputError(f"unknown benchmark suite '{suite}'; known: {', '.join(BENCH_SUITES)}")
    script = REPO_ROOT / "benchmarks" / BENCH_SCRIPTS[suite]
    if not script.is_file():
        raise InputError(f"benchmark '{suite}' is a script of the source checkout and {script} is "
                         f"missing: run it from a clone of the repository (installed suites: "
                         f"{', '.join(BENCH_MODULES)})")
    return [sys.executable, str(script), *args]


@app.command("bench", context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
@handles_errors
def bench_command(
    ctx: typer.Context,
    suite: str = typer.Argument(..., help=f"Suite: {', '.join(BENCH_SUITES)}."),
) -> None:
    """Run a benchmark suite; extra arguments are passed through (`gom-graph bench SUITE -- --help`
    lists a suite's options). mapping, graph, ood and tum-cabinet are installed with the package;
    the others are scripts in a source checkout's benchmarks/."""
    code = subprocess.call(bench_command_line(suite, list(ctx.args)))
    if code:
        fail(f"benchmark '{suite}' exited with code {code}", code)


# ----------------------------------------------------------------------------- view
def has_display() -> bool:
    """Whether a native viewer window can open here."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def rerun_executable() -> str | None:
    local = Path(sys.executable).parent / "rerun"
    return str(local) if local.is_file() else shutil.which("rerun")


RRD_MAGIC = b"RRF"
"""First bytes of a rerun recording file (RRF2 in current rerun releases)."""


def check_recording(path: Path) -> None:
    """InputError unless ``path`` is a readable, non-empty rerun recording."""
    if not path.is_file():
        raise InputError(f"recording {path} does not exist")
    try:
        with open(path, "rb") as f:
            head = f.read(len(RRD_MAGIC) + 1)
    except OSError as err:
        raise InputError(f"cannot read recording {path}: {err.strerror}") from None
    if not head.startswith(RRD_MAGIC):
        raise InputError(f"{path} is not a rerun recording (.rrd); it is "
                         f"{'empty' if not head else 'corrupt or another kind of file'}")


@app.command("view")
@handles_errors
def view_command(
    recording: Path = typer.Argument(..., help="A recording.rrd (or an output folder)."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer instead of a window."),
    host: str = typer.Option("127.0.0.1", "--host",
                             help="Address the web viewer binds to (0.0.0.0 = every network "
                                  "interface; only on a trusted network)."),
) -> None:
    """Open a recording in the rerun viewer."""
    path = recording / "recording.rrd" if recording.is_dir() else recording
    check_recording(path)
    executable = rerun_executable()
    if executable is None:
        raise InputError("the rerun viewer is not installed (pip install rerun-sdk)")
    if not web and not has_display():
        raise InputError(f"no display found (DISPLAY is not set); copy {path} to a machine with "
                         f"a display and run `rerun {path.name}`, or use `gom-graph view --web {path}`")
    command = [executable, *(["--web-viewer", "--bind", host] if web else []), str(path)]
    raise typer.Exit(subprocess.call(command))


# ----------------------------------------------------------------------------- report
@app.command("report")
@handles_errors
def report_command(
    run: Path = typer.Argument(..., help="Output folder of a run with the shape prior (GOM)."),
    output: Path = typer.Option(..., "--output", "-o", help="Folder for the PNG figures."),
    baseline: Optional[Path] = typer.Option(None, "--baseline", help="Output folder of a run without the prior."),
    bench: Optional[Path] = typer.Option(None, "--bench", help="Benchmark CSV (method, n_views, chamfer)."),
    overwrite: bool = OverwriteOption,
) -> None:
    """Figures: per object input views | no prior | GOM | ground truth, and CD vs views."""
    from gom_graph.viz.report import make_report

    figures = make_report(run, output, baseline=baseline, bench_csv=bench, overwrite=overwrite)
    for figure in figures:
        console.print(str(figure))


def main() -> None:
    """Console-script entry point ``gom-graph``."""
    app()


if __name__ == "__main__":
    main()
