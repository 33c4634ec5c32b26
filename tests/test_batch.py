"""Batch mapping: `gom-graph map` over a dataset folder, one atomic output per sequence, a
failing sequence reported without losing the others."""

import json

import pytest

from fakes_io import fake_components, fake_map_sequence
from gom_graph import pipeline
from gom_graph.errors import InputError
from gom_graph.stages import batch
from gom_graph.stages.checks import load_plugins
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.data.generate import generate_dataset
from gom_graph.errors import PriorUnavailableError

TINY = ["backend.rounds=1", "backend.refine_iterations=2", "mapper.iterations=2",
        "mapper.mesh_resolution=16", "evaluation.num_samples=300", "output.recording=false"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from gom_graph.prior.bundled import BundledPrior

    try:
        BundledPrior.load()
    except PriorUnavailableError as err:
        pytest.skip(str(err))
    root = tmp_path_factory.mktemp("batch") / "data"
    generate_dataset(root, 2, "test", 5, "one-sided", n_frames=4, width=80, height=60)
    return root


def test_sequence_folders_reads_the_dataset_index(dataset, tmp_path) -> None:
    folders = batch.sequence_folders(dataset)
    assert [f.name for f in folders] == ["test_0000", "test_0001"]
    assert batch.sequence_folders(folders[0]) is None  # a single sequence
    (tmp_path / "dataset.json").write_text("{}")
    with pytest.raises(InputError, match="not a dataset index"):
        batch.sequence_folders(tmp_path)


def test_batch_maps_each_sequence_and_reports_a_broken_one(dataset, tmp_path) -> None:
    load_plugins()
    config = load_config(None, TINY, layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    broken = tmp_path / "broken"
    broken.mkdir()
    sequences = [*batch.sequence_folders(dataset), broken]
    results = batch.run_batch(sequences, tmp_path / "out", config)
    assert [r.ok for _, r in results] == [True, True, False]
    assert results[2][1].error.startswith("InputError")
    for sequence, result in results[:2]:
        out = tmp_path / "out" / sequence.name
        assert result.value["output_dir"] == str(out)
        doc = json.loads((out / "map.json").read_text())
        assert len(doc["objects"]) == result.value["objects"]
    assert not (tmp_path / "out" / "broken").exists()  # nothing half-written


def test_batch_runs_each_sequence_with_the_configured_thread_count(tmp_path, monkeypatch) -> None:
    import gom_graph.executor as executor_module

    seen = {}

    class Recording(executor_module.LocalExecutor):
        def map_sequences(self, fn, items, threads=1):
            seen["threads"], seen["items"] = threads, len(items)
            return []

    monkeypatch.setattr(executor_module, "executor_from_config", lambda config: Recording())
    config = load_config(None, ["executor.sequence_threads=3"], layers=(DEFAULT_CONFIG,))
    batch.run_batch([tmp_path / "a", tmp_path / "b"], tmp_path / "out", config)
    assert seen == {"threads": 3, "items": 2}
    with pytest.raises(InputError, match="sequence_threads"):
        load_config(None, ["executor.sequence_threads=0"], layers=(DEFAULT_CONFIG,))


def test_a_run_does_its_open3d_work_on_the_configured_thread_count(tmp_path, monkeypatch) -> None:
    # open3d's parallel reductions round by the threads' schedule and ignore OMP_NUM_THREADS:
    # a run holds its own open3d work to executor.open3d_threads and restores the count after
    import open3d as o3d

    seen = []

    def recording_map_sequence(*args, **kwargs):
        seen.append(o3d.utility.get_max_threads())
        return fake_map_sequence(*args, **kwargs)

    components = fake_components(map_sequence=recording_map_sequence)
    before = o3d.utility.get_max_threads()
    for k, threads in enumerate(("1", "null")):  # null: open3d's own count (every core)
        config = load_config(None, ["output.recording=false", f"executor.open3d_threads={threads}"],
                             layers=(DEFAULT_CONFIG,))
        pipeline.run_map(tmp_path / "seq", tmp_path / f"out{k}", config,
                         components=components, show_progress=False)
    assert seen == [1, before]
    assert o3d.utility.get_max_threads() == before
    with pytest.raises(InputError, match="open3d_threads"):
        load_config(None, ["executor.open3d_threads=0"], layers=(DEFAULT_CONFIG,))
