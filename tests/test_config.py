"""Config validation (gom_graph.config, pydantic over the config dataclasses)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gom_graph.config import config_from_dict, config_to_dict, load_config, with_overrides
from gom_graph.errors import InputError
from gom_graph.mapping.object_mapper import MapperConfig


def test_values_coerce_to_the_field_types():
    config = load_config(None, ["mapper.lr=1", "mapper.hypotheses.extent_factors=[1, 1.5]",
                                "masks.folder=/tmp/masks", "dataset.max_frames=null",
                                "mapper.prior_t_range=[100, 700]"])
    assert config.mapper.lr == 1.0 and isinstance(config.mapper.lr, float)
    assert config.mapper.hypotheses.extent_factors == (1.0, 1.5)
    assert config.mapper.prior_t_range == (100, 700)
    assert config.masks.folder == Path("/tmp/masks") and config.dataset.max_frames is None
    half_extents = config.mapper.icp.category_half_extents
    assert all(isinstance(v, tuple) for v in half_extents.values())  # as the defaults hold them


def test_sections_stay_plain_dataclasses():
    config = load_config()
    assert type(config.mapper) is MapperConfig
    assert dataclasses.replace(config.mapper, lr=0.25).lr == 0.25
    assert config_from_dict(config_to_dict(config)) == config


@pytest.mark.parametrize("override, message", [
    ("mapper.iterations=true", "config key 'mapper.iterations' must be int, got True"),
    ("mapper.iterations=1.5", "config key 'mapper.iterations' must be int, got 1.5"),
    ("mapper.lr=false", "config key 'mapper.lr' must be float, got False"),
    ("mapper.lr='0.1'", "config key 'mapper.lr' must be float, got '0.1'"),
    ("mode=3", "config key 'mode' must be str, got 3"),
    ("output.recording=1", "config key 'output.recording' must be bool, got 1"),
    ("mapper.hypotheses.extent_factors=[0.5, x]",
     "config key 'mapper.hypotheses.extent_factors[1]' must be float, got 'x'"),
    ("mapper.icp.category_half_extents={chair: [1, 2]}",
     "config key 'mapper.icp.category_half_extents.chair' has too few items, got [1, 2]"),
    ("prior.prompts={chair: 3}", "config key 'prior.prompts.chair' must be str, got 3"),
    ("mapper.render=[1]", "config section 'mapper.render' must be a mapping, got [1]"),
    ("mapper.hypotheses.n_candidate=3", "unknown config key 'mapper.hypotheses.n_candidate'; "
                                        "known keys in mapper.hypotheses: n_candidates,"),
])
def test_wrong_values_name_the_key_the_expectation_and_the_value(override, message):
    with pytest.raises(InputError) as err:
        load_config(None, [override])
    assert message in str(err.value)


def test_a_sections_own_check_keeps_its_message():
    with pytest.raises(InputError, match=r"^prior_t_range must satisfy 0 <= lo < hi, got \(5, 2\)$"):
        with_overrides(MapperConfig(), ["prior_t_range=[5, 2]"])


def test_several_problems_are_counted():
    with pytest.raises(InputError, match=r"must be int, got 'x' \(and 1 more problem\)$"):
        load_config(None, ["mapper.iterations=x", "mapper.lr=y"])


def test_an_empty_yaml_section_keeps_the_layers_below(tmp_path):
    (tmp_path / "user.yaml").write_text("mapper:\ndataset:\n  stride: 2\nprior:\n")
    config = load_config(tmp_path / "user.yaml")
    assert config.mapper == load_config().mapper and config.dataset.stride == 2
