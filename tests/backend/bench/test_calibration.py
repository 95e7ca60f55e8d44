"""``patchmon bench calibration`` at its smallest size (6 views per fit): it prints both tables,
writes the figures as JSON, and refuses to replace that file without ``--force``."""

from __future__ import annotations

import json

import pytest

from backend.cli import main
from patchmon.contracts import ARMS


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """Run ``patchmon ARGS`` in-process; (exit code, stdout, stderr)."""
    capsys.readouterr()
    try:
        main(list(args))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def test_bench_calibration_writes_sane_figures(tmp_path, capsys: pytest.CaptureFixture[str]):
    out = tmp_path / "bench" / "calibration.json"
    code, printed, err = cli(capsys, "bench", "calibration", "--views", "6", "--out", str(out))
    assert code == 0, err
    assert "intrinsics, 6 board views" in printed and "arm bases, 6 gripper poses" in printed

    res = json.loads(out.read_text())
    assert res["views"] == 6 and res["command"] == "patchmon bench calibration --views 6"
    assert set(res["intrinsics"]) == {"chessboard", "charuco", "fisheye"}
    for key, r in res["intrinsics"].items():
        assert r["model"] == ("fisheye" if key == "fisheye" else "pinhole")
        assert r["images"] == 7 and r["used"] + len(r["skipped"]) == 7
        assert r["skipped"]["view_06.png" if key != "fisheye" else "fisheye_06.png"] == (
            "board not found"  # the image without a board
        )
        assert r["used"] >= 4
        assert all(abs(v) < 2.0 for v in r["rel_err_pct"].values()), (key, r["rel_err_pct"])
        assert 0 < r["rms_px"] < 0.6 and r["rms_px"] <= r["max_image_px"] < 1.5
        assert 0 <= r["ray_err_deg_max"] < 1.0
    assert set(res["extrinsics"]) == set(ARMS)
    for arm, fits in res["extrinsics"].items():
        assert set(fits) == {"exact_mount", "refined_mount"}
        for r in fits.values():
            assert r["arm"] == arm and r["used"] >= 5 and r["images"] == 6
            assert r["base_err_mm"] < 5.0 and r["base_err_deg"] < 0.5, (arm, r)
            assert 0 < r["rms_px"] < 0.6 and r["rms_mm"] < 5.0
        exact, refined = fits["exact_mount"], fits["refined_mount"]
        assert exact["mount_err_mm"] < 1e-9 and exact["mount_start_err_mm"] < 1e-9
        assert refined["mount_start_err_mm"] > 10 and refined["mount_err_mm"] < 5.0

    # an existing output is refused before any work (no --force)
    code, _, err = cli(capsys, "bench", "calibration", "--views", "6", "--out", str(out))
    assert code == 2 and "--force" in err and "Traceback" not in err
    assert json.loads(out.read_text()) == res
