"""Batch mapping: every sequence of a dataset folder as a task of the configured executor."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gom_graph.config import GomConfig
from gom_graph.errors import InputError
from gom_graph.pipeline import run_map
from gom_graph.stages.checks import check_names, load_plugins


def sequence_folders(folder: Path) -> list[Path] | None:
    """The sequences of a dataset folder written by ``gom-graph generate`` (its
    ``dataset.json``), or None when ``folder`` is a single sequence."""
    index = Path(folder) / "dataset.json"
    if not index.is_file():
        return None
    try:
        entries = json.loads(index.read_text())["sequences"]
        return [Path(folder) / entry["path"] for entry in entries]
    except (ValueError, KeyError, TypeError) as err:
        raise InputError(f"{index} is not a dataset index ({err})") from None


@dataclass(frozen=True)
class BatchItem:
    """One sequence of a batch run."""

    sequence: Path
    output_dir: Path
    config: GomConfig
    overwrite: bool


def map_batch_item(item: BatchItem) -> dict[str, Any]:
    """Map one sequence of a batch (a task of ``Executor.map_sequences``): its own atomic
    output folder, its own seeds; per-object refinement stays in the task's process."""
    load_plugins()
    config = dataclasses.replace(item.config, executor=dataclasses.replace(
        item.config.executor, name="local"))
    summary = run_map(item.sequence, item.output_dir, config, item.overwrite, show_progress=False)
    return {"sequence": summary.sequence, "output_dir": str(summary.output_dir),
            "objects": len(summary.result.objects), "seconds": summary.seconds,
            **summary.map_metrics}


def run_batch(sequences: list[Path], output_root: Path, config: GomConfig,
              overwrite: bool = False) -> list[tuple[Path, Any]]:
    """Map every sequence into ``output_root/<sequence name>`` as tasks of the configured
    executor (Ray tasks with ``executor.name = ray``). A failed sequence is reported with its
    error; the others' outputs are still written. Returns (sequence, TaskResult) pairs."""
    from gom_graph.executor import executor_from_config

    check_names(config)
    items = [BatchItem(s, Path(output_root) / s.name, config, overwrite) for s in sequences]
    with executor_from_config(config.executor) as executor:
        results = executor.map_sequences(map_batch_item, items,
                                         threads=config.executor.sequence_threads)
    return list(zip(sequences, results))
