"""`gom-graph map ... --set mode=scratch`: the vMAP-like mode through the whole pipeline."""

import json

import pytest
import torch

from gom_graph.stages.batch import run_batch
from gom_graph.stages.checks import load_plugins
from gom_graph.config import DEFAULT_CONFIG, DEMO_CONFIG, load_config
from gom_graph.data.generate import generate_dataset
from gom_graph.errors import PriorUnavailableError
from gom_graph.io import outputs

TINY = ["backend.rounds=1", "backend.refine_iterations=3", "mapper.iterations=2",
        "mapper.mesh_resolution=16", "evaluation.num_samples=300", "output.recording=false"]


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from gom_graph.prior.bundled import BundledPrior

    try:
        BundledPrior.load()
    except PriorUnavailableError as err:
        pytest.skip(str(err))
    root = tmp_path_factory.mktemp("scratch") / "data"
    return generate_dataset(root, 1, "test", 5, "one-sided", n_frames=4, width=80, height=60)[0]


def test_map_in_scratch_mode_saves_sphere_codes(sequence, tmp_path) -> None:
    load_plugins()
    config = load_config(None, TINY + ["mode=scratch"], layers=(DEFAULT_CONFIG, DEMO_CONFIG))
    results = run_batch([sequence], tmp_path / "out", config)
    assert [r.ok for _, r in results] == [True], results[0][1].error
    out = tmp_path / "out" / sequence.name
    doc = json.loads((out / "map.json").read_text())
    assert doc["objects"]
    for record in doc["objects"]:
        latent, detail, base = outputs.load_object_code(out, record)
        assert base == "sphere" and detail is not None and torch.isfinite(detail).all()
        assert float(detail.abs().max()) > 0  # the back-end's refinement fitted the grids
