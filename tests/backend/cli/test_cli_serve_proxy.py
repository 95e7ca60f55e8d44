"""``patchmon serve``'s proxy options: a malformed or misplaced one is one ``error:`` line, exit
2, before anything starts (no database, no data folder)."""

from __future__ import annotations

from pathlib import Path

import pytest

from backend.cli import main


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    capsys.readouterr()
    try:
        main(list(args))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--forwarded-allow-ips", "10.0.0.5"], "needs --proxy-headers"),
        (["--proxy-headers", "--forwarded-allow-ips", "proxy.lan"], "'proxy.lan' is not an IP"),
        (["--proxy-headers", "--forwarded-allow-ips", ","], "is empty"),
    ],
)
def test_a_bad_proxy_option_is_one_error_and_starts_nothing(
    capsys, monkeypatch, tmp_path: Path, args: list[str], needle: str
) -> None:
    data = tmp_path / "data"
    monkeypatch.setenv("PATCHMON_DATA_DIR", str(data))
    code, err = _run(capsys, "serve", "--port", "1", *args)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    assert needle in lines[0] and "Traceback" not in err
    assert not data.exists()
