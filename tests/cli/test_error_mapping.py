"""How the CLI maps what is raised (issue 25, item 4): a user's error is one line and its exit
code; a programming error (ShapeError, ValueError, TypeError) keeps its traceback."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.errors import (
    CalibrationError,
    ConfigError,
    DatasetError,
    DeviceError,
    HandctlError,
    SessionFormatError,
    ShapeError,
)
from handctl.fitting import artifacts


def test_shape_error_is_a_programming_error_not_a_user_error() -> None:
    assert issubclass(ShapeError, ValueError)
    assert not issubclass(ShapeError, HandctlError)
    for user_error in (
        ConfigError,
        SessionFormatError,
        DeviceError,
        CalibrationError,
        DatasetError,
    ):
        assert issubclass(user_error, HandctlError)


@pytest.mark.parametrize("raised", [ShapeError("x must have shape (N, 3)"), TypeError("no")])
def test_a_programming_error_inside_a_command_keeps_its_traceback(
    monkeypatch: pytest.MonkeyPatch, raised: Exception
) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise raised

    monkeypatch.setattr(artifacts, "find_models", broken)
    with pytest.raises(type(raised), match=str(raised).split(" (")[0]):
        main(["models", "--json"])


def test_a_user_error_inside_a_command_is_one_line_with_its_exit_code(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def refused(*args: object, **kwargs: object) -> None:
        raise CalibrationError("no still phase for the N-pose")

    monkeypatch.setattr(artifacts, "find_models", refused)
    assert main(["models", "--json"]) == CalibrationError.exit_code
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: no still phase for the N-pose"]


@pytest.mark.parametrize(
    ("intrinsics", "named"), [("500,500,320", "fx,fy,cx,cy"), ("0,500,320,240", "'0,500,320,240'")]
)
def test_bad_intrinsics_option_is_a_config_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], intrinsics: str, named: str
) -> None:
    """A value the user typed is a user error even where the library's check is a ValueError."""
    import cv2

    image = tmp_path / "d.png"
    cv2.imwrite(str(image), np.full((48, 64), 600, np.uint16))
    code = main(["pose", str(image), "--intrinsics", intrinsics, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == ConfigError.exit_code
    assert len(err) == 1 and err[0].startswith("error: ") and named in err[0]
