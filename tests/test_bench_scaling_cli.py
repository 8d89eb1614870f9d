"""``umereg bench-scaling``: argument checks, the plot from stored results, one tiny real sweep."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from umereg.benchmarks.scaling import DEFAULT_SIZES
from umereg.cli import app
from umereg.cli.scaling_cmd import _DEFAULT_SIZES, _parse_sizes

runner = CliRunner()


def test_default_sizes_are_the_benchmarks():
    assert tuple(_parse_sizes(_DEFAULT_SIZES)) == DEFAULT_SIZES
    assert _parse_sizes("3e4, 1e6") == [30_000, 1_000_000]


@pytest.mark.parametrize("sizes, message", [("abc", "point counts"), ("10", "at least 1000"), (",", "empty")])
def test_bad_sizes_fail_in_one_line(tmp_path, sizes, message):
    r = runner.invoke(app, ["bench-scaling", "--sizes", sizes, "--work", str(tmp_path), "--json", str(tmp_path / "s.json")])
    assert r.exit_code == 2
    assert message in r.output and "Traceback" not in r.output


def test_plot_only_without_results_says_so(tmp_path):
    r = runner.invoke(app, ["bench-scaling", "--plot-only", "--json", str(tmp_path / "none.json")])
    assert r.exit_code == 2 and "run without --plot-only first" in r.output
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"something": 1}))
    r = runner.invoke(app, ["bench-scaling", "--plot-only", "--json", str(bad)])
    assert r.exit_code == 2 and "not a bench-scaling result" in r.output


def test_scan_to_map_needs_kitti(tmp_path):
    r = runner.invoke(app, ["bench-scaling", "--scan-to-map", "1", "--kitti", str(tmp_path)])
    assert r.exit_code == 2 and "sequences/00" in r.output


def test_a_tiny_sweep_measures_and_plots(tmp_path):
    out, png = tmp_path / "scaling.json", tmp_path / "plot.png"
    r = runner.invoke(app, ["bench-scaling", "--sizes", "3000,6000", "--repeat", "1", "--work", str(tmp_path / "w"),
                            "--kitti", str(tmp_path / "no_kitti"), "--json", str(out), "--png", str(png)])
    assert r.exit_code == 0, r.output
    recs = json.loads(out.read_text())["records"]
    assert [rec["n_points"] for rec in recs] == [3000, 6000]
    for rec in recs:
        assert "error" not in rec
        assert rec["n_sem"] > 0 and rec["method"] == "mls"  # shuffled, no scan order: the unorganised path
        assert rec["prep_wall"] >= rec["sem_wall"] > 0 and rec["peak_rss_mb"] > 0
    assert png.stat().st_size > 10_000
    # and the plot redraws from the stored results alone
    png.unlink()
    r = runner.invoke(app, ["bench-scaling", "--plot-only", "--json", str(out), "--png", str(png)])
    assert r.exit_code == 0 and png.is_file()
    assert "3000" in r.output and "6000" in r.output
