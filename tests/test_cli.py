"""The command-line interface as a user meets it."""

import csv
import subprocess
import sys

import numpy as np
import pytest

from align_ctrl import __version__
from align_ctrl.cli import main

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_version_from_the_installed_script():
    out = subprocess.run(
        [sys.executable, "-m", "align_ctrl.cli", "--version"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == f"align-ctrl {__version__}"
    assert __version__ != "0.0.0+unknown"


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["--help"])
    assert exited.value.code == 0
    assert "figure" in capsys.readouterr().out


def test_no_command_prints_usage_and_fails(capsys):
    assert main([]) == 2
    assert "usage: align-ctrl" in capsys.readouterr().err


def test_torque_ellipses_figure_and_csv(tmp_path, capsys):
    png, table = tmp_path / "sub" / "e.png", tmp_path / "e.csv"
    assert main(["figure", "torque-ellipses", "--out", str(png), "--csv", str(table)]) == 0
    data = png.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    assert len(data) > 50_000  # three panels of curves, not an empty canvas
    printed = capsys.readouterr().out
    assert "e6: n = (+0.000, +0.060)" in printed

    with open(table, newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    labels = {row["curve"] for row in rows}
    assert labels == {"e1", "e2", "e3", "e4", "e5", "e6", "full1"}
    # The CSV carries the physics: each Fig. 3 loop is as large as 2 k r_G r_V sin(tilt).
    for label in ("e1", "e6"):
        tau = np.array(
            [[float(r["tau_x"]), float(r["tau_y"])] for r in rows if r["curve"] == label]
        )
        n2 = float(next(r["n2"] for r in rows if r["curve"] == label))
        size = np.hypot(tau[:, 0], tau[:, 1]).max()
        assert size == pytest.approx(2e4 * 0.045 * 0.043 * abs(n2) / np.sqrt(1 + n2**2), rel=1e-6)


def test_theta_star_figure(tmp_path):
    out = tmp_path / "t.png"
    assert main(["figure", "theta-star", "--out", str(out), "--samples", "200"]) == 0
    assert out.read_bytes().startswith(PNG_SIGNATURE)


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--out", "x.txt"], "--out 'x.txt': the file name must end in one of"),
        (["--out", "x.png", "--csv", "x.tsv"], "--csv 'x.tsv'"),
        (["--out", "x.png", "--samples", "3"], "--samples 3"),
        (["--out", "x.png", "--config", "missing.toml"], "missing.toml does not exist"),
    ],
)
def test_bad_arguments_fail_with_a_named_error(tmp_path, monkeypatch, capsys, extra, needle):
    monkeypatch.chdir(tmp_path)
    assert main(["figure", "torque-ellipses", *extra]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_bad_config_value_is_reported_by_field(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[contact]\nr_gripper = -1\n", encoding="utf-8")
    out = tmp_path / "e.png"
    assert main(["figure", "torque-ellipses", "--out", str(out), "--config", str(bad)]) == 2
    assert "contact.r_gripper" in capsys.readouterr().err
    assert not out.exists()
