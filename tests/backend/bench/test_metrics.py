import math

import numpy as np
import pytest

from backend.bench.metrics import (
    METRICS,
    FrozenThresholds,
    ThresholdsChanged,
    class_rates,
    format_table,
    summarize,
    write_csv,
)


def test_class_rates_known_values():
    cls = ["C1"] * 4 + ["C2"] * 2 + ["C3"] * 2 + ["C4"] * 4
    pred = [1, 0, 0, 0] + [1, 1] + [0, 0] + [1, 1, 1, 0]
    r = class_rates(np.array(pred, bool), np.array(cls))
    assert r["FPR_C1"] == 0.25
    assert r["FPR_C2"] == 1.0
    assert r["FPR_C3"] == 0.0
    # pooled over the 8 negatives (3 triggers), not the mean of the three FPRs
    assert r["TNR"] == pytest.approx(5 / 8)
    assert r["TNR"] != pytest.approx(1 - (0.25 + 1.0 + 0.0) / 3)
    assert r["TPR_C4"] == 0.75
    assert r["BalAcc"] == pytest.approx((5 / 8 + 0.75) / 2)


def test_class_rates_nan_for_absent_class():
    r = class_rates([True, False], ["C1", "C1"])
    assert r["FPR_C1"] == 0.5 and r["TNR"] == 0.5
    assert math.isnan(r["FPR_C2"]) and math.isnan(r["FPR_C3"])
    assert math.isnan(r["TPR_C4"]) and math.isnan(r["BalAcc"])
    r = class_rates([True], ["C4"])
    assert r["TPR_C4"] == 1.0 and math.isnan(r["TNR"])


def test_class_rates_rejects_bad_input():
    with pytest.raises(ValueError):
        class_rates([True], ["C5"])
    with pytest.raises(ValueError):
        class_rates([True, False], ["C1"])


def test_summarize_mean_population_std():
    seeds = [dict.fromkeys(METRICS, v) for v in (0.1, 0.3)]
    s = summarize(seeds)
    for m in METRICS:
        assert s[m][0] == pytest.approx(0.2)
        assert s[m][1] == pytest.approx(0.1)  # population std (ddof=0)
    one = summarize([dict.fromkeys(METRICS, 0.5)])
    assert one["TNR"] == (0.5, 0.0)


def test_format_table_layout(tmp_path):
    summary = dict.fromkeys(METRICS, (0.05, 0.03))
    summary["TPR_C4"] = (math.nan, math.nan)
    text = format_table([("PATCH", False, summary), ("RND-A", True, summary)])
    lines = text.strip().splitlines()
    assert lines[0].startswith("| Method | Clean calib. | FPR_C1")
    assert len(lines) == 4
    assert "| PATCH | No | 0.05 ± 0.03 |" in lines[2]
    assert "| RND-A | Yes |" in lines[3]
    assert "n/a" in lines[2]
    out = tmp_path / "t.csv"
    write_csv([("PATCH", False, summary)], out)
    rows = out.read_text().splitlines()
    assert rows[0].startswith("method,clean_calib,FPR_C1_mean,FPR_C1_std")
    assert rows[1].startswith("PATCH,0,0.05,0.03")


def test_frozen_thresholds_dict_and_attrs():
    th = {"tau": 0.3, "pct": np.array([1.0, 2.0])}
    guard = FrozenThresholds.capture(th)
    guard.check({"tau": 0.3, "pct": np.array([1.0, 2.0]), "other": 9})
    th["pct"][1] = 2.5  # mutating the live array must not mutate the frozen copy
    with pytest.raises(ThresholdsChanged, match="pct"):
        guard.check(th)
    with pytest.raises(ThresholdsChanged, match="tau"):
        guard.check({"tau": 0.31, "pct": np.array([1.0, 2.0])})
    with pytest.raises(ThresholdsChanged):
        guard.check({"pct": np.array([1.0, 2.0])})

    class M:
        tau = 0.3
        latch = 5

    m = M()
    g = FrozenThresholds.capture(m, ["tau", "latch"])
    g.check(m)
    m.latch = 6
    with pytest.raises(ThresholdsChanged, match="latch"):
        g.check(m)
    with pytest.raises(ValueError):
        FrozenThresholds.capture(m)


def test_variant_rates_and_table():
    """Per (class, task, variant) trigger rates, mean ± std over seeds, one column per method;
    a seed without windows of a key does not count toward it."""
    from backend.bench.metrics import format_variant_table, variant_rates

    hand, box = ("C4", "towel", "hand"), ("C4", "towel", "box")
    s0 = variant_rates([True, False, True, True], [hand, hand, box, box])
    s1 = variant_rates([True, True], [hand, hand])
    assert s0 == {hand: (0.5, 2), box: (1.0, 2)} and s1 == {hand: (1.0, 2)}
    table = format_variant_table({"patch": [s0, s1]}, {"patch": "PATCH (full)"})
    lines = table.splitlines()
    assert lines[0] == "| class | task | variant | windows/seed | PATCH (full) |"
    assert "| C4 | towel | hand | 2 | 0.75 ± 0.25 |" in lines
    assert "| C4 | towel | box | 2 | 1.00 ± 0.00 |" in lines  # seed 1 had no box windows
    # no titled method (a run of rows outside the tables' blocks): the header only, no crash
    assert format_variant_table({"patch": [s0]}, {}).count("\n") == 2
