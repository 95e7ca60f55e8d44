"""``patchmon bench speed --json`` (backend/bench/speed.py): one JSON object with every monitor
timed in the same run — a small real run (simulated episode, shipped checkpoint, fitted
FIPER-style). The figures themselves are a benchmark (docs/BENCHMARKS.md), not asserted here."""

from __future__ import annotations

import json
import math

import pytest
from typer.testing import CliRunner

from backend.bench.speed import speed_table
from backend.cli import app

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def result():
    r = CliRunner().invoke(
        app, ["bench", "speed", "--frames", "6", "--rounds", "2", "--threads", "1", "--json"]
    )
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)  # stdout is the JSON object alone (notes go to stderr)


def test_json_shape(result):
    assert set(result) >= {"monitors", "patch_over_fiper"}
    names = [m["name"] for m in result["monitors"]]
    assert names[0] == "patch"
    assert {"patch", "patch-stride1", "patch-torch", "patch-paper", "fiper"} <= set(names)
    for m in result["monitors"]:
        assert {"name", "ms_per_tick", "hz"} <= set(m)
        assert m["ms_per_tick"] > 0 and math.isclose(m["hz"], 1e3 / m["ms_per_tick"], rel_tol=0.01)
        assert len(m["round_ms"]) == 2
    by = {m["name"]: m for m in result["monitors"]}
    ratio = by["patch"]["ms_per_tick"] / by["fiper"]["ms_per_tick"]
    assert math.isclose(result["patch_over_fiper"], ratio, rel_tol=0.01)
    assert by["patch"]["stride"] == 2 and by["patch-stride1"]["stride"] == 1
    assert by["patch"]["encoder_runtime"] == "onnx"
    assert by["patch-torch"]["encoder_runtime"] == "torch"
    assert by["fiper"]["encoder_runtime"] == "onnx"
    # PATCH's stages are timed and account for (almost all of) its tick
    st = by["patch"]["stages"]
    assert set(st) == {"encode", "dynamics", "geometry", "evidence"}
    assert all(v > 0 for v in st.values())
    assert sum(st.values()) <= by["patch"]["ms_per_tick"] * 1.01
    assert by["fiper"]["stages"] == {}
    assert result["threads"] == 1 and len(result["load_avg_before"]) == 3
    # the machine reference: one value a round, their median reported
    refs = result["reference_round_ms"]
    assert len(refs) == 2 and all(x > 0 for x in refs)
    assert min(refs) <= result["reference_ms"] <= max(refs)


def test_table_lists_every_row(result):
    lines = speed_table(result)
    assert "load average" in lines[0] and "threads 1" in lines[0]
    assert lines[1].startswith("machine reference")
    assert f"{result['reference_ms']:.1f} ms" in lines[1]
    for m in result["monitors"]:
        assert any(line.startswith(m["title"]) for line in lines)
    assert f"time ratio {result['patch_over_fiper']:.2f}" in lines[-1]


def test_components_time_each_network_on_both_runtimes():
    r = CliRunner().invoke(
        app, ["bench", "speed", "--components", "--frames", "6", "--threads", "1", "--json"]
    )
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    comp = res["components"]
    for what in ("encoder 3 images", "F_θ light one window", "F_θ paper one window"):
        assert comp[f"{what}, onnx"] > 0 and comp[f"{what}, torch"] > 0
    assert res["threads"] == 1
    assert len(speed_table(res)) == 1 + len(comp)
