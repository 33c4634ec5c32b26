"""The benchmark package ``gom_graph_bench``: installed beside the library, one entry point per
packaged ``gom-graph bench`` suite."""

from __future__ import annotations

import importlib
import tomllib
from pathlib import Path

import pytest

from gom_graph import cli

ROOT = Path(__file__).resolve().parents[1]


def test_every_benchmark_package_folder_is_declared_in_pyproject():
    setuptools = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    declared = set(setuptools["packages"])
    folders = {".".join(p.parent.relative_to(ROOT).parts)
               for p in (ROOT / "gom_graph_bench").rglob("__init__.py")}
    assert "gom_graph_bench" in folders and folders <= declared, sorted(folders - declared)


@pytest.mark.parametrize("suite", sorted(cli.BENCH_MODULES))
def test_each_packaged_suite_has_an_entry_point_with_help(suite, capsys):
    module = importlib.import_module(cli.BENCH_MODULES[suite])
    with pytest.raises(SystemExit) as exit_:
        module.main(["--help"])
    assert exit_.value.code == 0
    assert f"usage: gom-graph bench {suite}" in capsys.readouterr().out


@pytest.mark.parametrize("suite", sorted(cli.BENCH_MODULES))
def test_the_benchmarks_folder_script_is_a_thin_wrapper(suite):
    script = ROOT / "benchmarks" / f"bench_{suite.replace('-', '_')}.py"
    text = script.read_text()
    assert f"from {cli.BENCH_MODULES[suite]} import main" in text
    assert len(text.splitlines()) < 15


def test_no_suite_is_both_packaged_and_a_script():
    assert not set(cli.BENCH_MODULES) & set(cli.BENCH_SCRIPTS)
    assert cli.BENCH_SUITES == [*cli.BENCH_MODULES, *cli.BENCH_SCRIPTS]
