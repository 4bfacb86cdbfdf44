"""F/T calibration (paper App. B) on synthetic Mini40 readings: physics and statistics.

Sensor: ATI Mini40, calibration SI-20-1 (shared reference ati_ft.md §4): ranges Fx, Fy 20 N,
Fz 60 N, Tx, Ty, Tz 1 N·m; rated resolution 1/200 N, 1/100 N, 1/8000 N·m. Noise: 1.5 × the
rated resolution, inside the 1.2-2.2 × measured on a Mini40 held still; readings are then
quantised to the resolution, as the sensor's counts are.
"""

import argparse
import csv
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from align_ctrl.cli.calibrate import add_ft_parser
from align_ctrl.cli.common import UsageError
from align_ctrl.ft_calibration import (
    AXES,
    PARAMETER_NAMES,
    FTCalibration,
    FTCalibrationError,
    FTSamples,
    fit_ft_calibration,
    load_ft_calibration,
    read_ft_csv,
)

RESOLUTION = np.array([1 / 200, 1 / 200, 1 / 100, 1 / 8000, 1 / 8000, 1 / 8000])  # N, N·m
NOISE = 1.5 * RESOLUTION
RANGE = np.array([20.0, 20.0, 60.0, 1.0, 1.0, 1.0])
G = 9.81  # m/s²
MASSES = (0.5, 1.0, 1.5)  # kg: up to 14.7 N, inside the 20 N lateral range in any orientation


def random_truth(rng):
    """Bias up to 2 N (4 N on z) and 0.05 N·m; gains within ±5 % of the factory value."""
    bias = rng.uniform(-1, 1, 6) * np.array([2.0, 2.0, 4.0, 0.05, 0.05, 0.05])
    gain = rng.uniform(0.95, 1.05, 6)
    return bias, gain


def read_sensor(rng, wrench_true, bias, gain, noise=True):
    """What the sensor reports: gain ⊙ true + bias, plus noise, in whole counts."""
    raw = gain * np.asarray(wrench_true) + bias
    if noise:
        raw = np.round((raw + rng.normal(size=raw.shape) * NOISE) / RESOLUTION) * RESOLUTION
    return raw


def unit_vectors(rng, n):
    u = rng.normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def known_load_samples(rng, bias, gain, n_none=40, n_known=30, noise=True):
    """A static range, then reference wrenches up to 60 % of range on every axis."""
    wrench_ref = rng.uniform(-0.6, 0.6, (n_known, 6)) * RANGE
    true = np.vstack([np.zeros((n_none, 6)), wrench_ref])
    return FTSamples(
        wrench_raw=read_sensor(rng, true, bias, gain, noise),
        load=("none",) * n_none + ("known",) * n_known,
        wrench_ref=np.vstack([np.full((n_none, 6), np.nan), wrench_ref]),
    )


def hung_mass_samples(rng, bias, gain, n_none=50, n_mass=60, directions=None, noise=True):
    """A static range, then known masses hung in orientations the fit is not told."""
    if directions is None:
        directions = unit_vectors(rng, n_mass)
    directions = np.broadcast_to(directions, (n_mass, 3))
    weight = rng.choice(MASSES, n_mass) * G
    true = np.zeros((n_none + n_mass, 6))
    true[n_none:, :3] = directions * weight[:, None]
    return FTSamples(
        wrench_raw=read_sensor(rng, true, bias, gain, noise),
        load=("none",) * n_none + ("magnitude",) * n_mass,
        f_ref_norm=np.concatenate([np.full(n_none, np.nan), weight]),
    )


def estimates(cal):
    """Values and standard errors in PARAMETER_NAMES order (biases, then gains)."""
    value = np.concatenate([cal.bias_force, cal.bias_torque, cal.gain_force, cal.gain_torque])
    std = np.concatenate(
        [cal.bias_force_std, cal.bias_torque_std, cal.gain_force_std, cal.gain_torque_std]
    )
    return value, std


def normalised_errors(cal, bias, gain):
    value, std = estimates(cal)
    truth = np.concatenate([bias, gain])
    ok = np.isfinite(std)
    return (value[ok] - truth[ok]) / std[ok]


def flagged_index(cal):
    return [PARAMETER_NAMES.index(name) for name in cal.not_identifiable]


# --------------------------------------------------------------------------------------------
# Recovery


@given(seed=st.integers(0, 2**32 - 1))
def test_noise_free_known_loads_are_recovered_exactly(seed):
    rng = np.random.default_rng(seed)
    bias, gain = random_truth(rng)
    cal = fit_ft_calibration(known_load_samples(rng, bias, gain, n_none=3, n_known=5, noise=False))
    value, std = estimates(cal)
    np.testing.assert_allclose(value, np.concatenate([bias, gain]), rtol=1e-10, atol=1e-12)
    assert cal.not_identifiable == ()
    assert np.all(std < 1e-9)
    assert cal.residual_rms_force < 1e-12
    assert cal.residual_rms_torque < 1e-12


def test_noisy_known_loads_within_three_standard_errors():
    # one draw (12 estimates, so ~3 % of draws have one outside 3σ; the next test is the
    # statistical check)
    rng = np.random.default_rng(1)
    bias, gain = random_truth(rng)
    cal = fit_ft_calibration(known_load_samples(rng, bias, gain))
    assert cal.not_identifiable == ()
    assert np.all(np.abs(normalised_errors(cal, bias, gain)) < 3.0)
    # the residuals are the sensor noise (plus quantisation), not the bias or gain error
    assert cal.residual_rms_force == pytest.approx(np.sqrt(np.mean(NOISE[:3] ** 2)), rel=0.25)
    assert cal.residual_rms_torque == pytest.approx(NOISE[3], rel=0.25)


@pytest.mark.parametrize(
    ("make", "seeds"),
    [(known_load_samples, 100), (hung_mass_samples, 60)],
    ids=["known-wrench", "static-range-and-hung-mass"],
)
def test_standard_errors_are_honest(make, seeds):
    """Over many noise draws, about 95 % of the estimates fall within 2 standard errors."""
    z = []
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        bias, gain = random_truth(rng)
        z.append(normalised_errors(fit_ft_calibration(make(rng, bias, gain)), bias, gain))
    z = np.concatenate(z)
    assert z.size >= 6 * seeds
    assert 0.90 <= np.mean(np.abs(z) < 2.0) <= 0.99
    assert np.mean(np.abs(z) < 3.0) >= 0.98


def test_bias_from_a_static_range_alone():
    rng = np.random.default_rng(3)
    bias, gain = random_truth(rng)
    n = 400
    samples = FTSamples(read_sensor(rng, np.zeros((n, 6)), bias, gain), ("none",) * n)
    cal = fit_ft_calibration(samples)
    assert np.all(
        np.abs(cal.bias - bias) < 3.0 * np.concatenate([cal.bias_force_std, cal.bias_torque_std])
    )
    # standard error of a mean: σ/√n, with σ the sensor noise (quantisation adds ~2 %)
    expected = NOISE / math.sqrt(n)
    stds = np.concatenate([cal.bias_force_std, cal.bias_torque_std])
    np.testing.assert_allclose(stds, expected, rtol=0.2)
    # no load, no gain information: all gains are reported, left at the factory value
    assert set(cal.not_identifiable) == {f"gain_{axis}" for axis in AXES}
    assert np.all(cal.gain == 1.0)
    assert np.all(np.isnan(cal.gain_force_std))
    assert np.all(np.isnan(cal.gain_torque_std))
    # the calibrated static range reads zero on average
    assert np.all(np.abs(cal.apply(samples.wrench_raw).mean(axis=0)) < 3.0 * expected)


def test_hung_mass_in_many_orientations_gives_bias_and_gain_without_a_static_range():
    """Magnitude-only rows: the ellipsoid fit alone recovers the three force biases and gains."""
    rng = np.random.default_rng(11)
    bias, gain = random_truth(rng)
    cal = fit_ft_calibration(hung_mass_samples(rng, bias, gain, n_none=0, n_mass=80))
    assert set(cal.not_identifiable) == {f"{p}_{a}" for p in ("bias", "gain") for a in AXES[3:]}
    assert np.all(np.abs(cal.bias_force - bias[:3]) < 3.0 * cal.bias_force_std)
    assert np.all(np.abs(cal.gain_force - gain[:3]) < 3.0 * cal.gain_force_std)
    assert np.all(np.abs(cal.bias_force - bias[:3]) < 0.02)  # N
    assert np.all(np.abs(cal.gain_force - gain[:3]) < 0.003)
    assert np.isnan(cal.residual_rms_torque)  # nothing constrained the torques


def test_hung_mass_without_noise_is_recovered_exactly():
    rng = np.random.default_rng(5)
    bias, gain = random_truth(rng)
    cal = fit_ft_calibration(hung_mass_samples(rng, bias, gain, n_none=0, n_mass=20, noise=False))
    np.testing.assert_allclose(cal.bias_force, bias[:3], atol=1e-9)
    np.testing.assert_allclose(cal.gain_force, gain[:3], rtol=1e-10)


# --------------------------------------------------------------------------------------------
# Identifiability


def test_mass_hung_straight_down_leaves_the_lateral_gains_undetermined():
    """All loads along z: fx and fy never see a load, so their gains cannot be known."""
    rng = np.random.default_rng(2)
    bias, gain = random_truth(rng)
    cal = fit_ft_calibration(hung_mass_samples(rng, bias, gain, directions=[0.0, 0.0, -1.0]))
    assert {"gain_fx", "gain_fy"} <= set(cal.not_identifiable)
    assert "gain_fz" not in cal.not_identifiable
    # not fitted to noise: left at the factory value, with no standard error claimed
    np.testing.assert_allclose(cal.gain_force[:2], 1.0, atol=1e-6)
    assert np.all(np.isnan(cal.gain_force_std[:2]))
    # what the static range and the z loads do determine is right
    assert abs(cal.gain_force[2] - gain[2]) < 3.0 * cal.gain_force_std[2]
    assert np.all(np.abs(cal.bias_force - bias[:3]) < 3.0 * cal.bias_force_std)


def test_one_oblique_orientation_without_static_range_determines_nothing():
    """Loads along one unknown direction: only two combinations of the six force parameters
    are seen (along the load), so no single force parameter is determined."""
    rng = np.random.default_rng(4)
    bias, gain = random_truth(rng)
    direction = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    cal = fit_ft_calibration(hung_mass_samples(rng, bias, gain, n_none=0, directions=direction))
    assert {f"{p}_{a}" for p in ("bias", "gain") for a in ("fx", "fy", "fz")} <= set(
        cal.not_identifiable
    )
    assert np.all(np.isnan(cal.bias_force_std))
    assert np.all(np.isnan(cal.gain_force_std))
    # and the values did not run off chasing noise
    assert np.all(np.abs(cal.gain_force - 1.0) < 0.2)


def test_known_loads_on_one_axis_determine_only_that_axis_gain():
    rng = np.random.default_rng(6)
    bias, gain = random_truth(rng)
    n_none, n_known = 30, 30
    wrench_ref = np.zeros((n_known, 6))
    wrench_ref[:, 2] = rng.uniform(-30, 30, n_known)  # Fz only
    wrench_ref[:, 5] = rng.uniform(-0.5, 0.5, n_known)  # Tz only
    true = np.vstack([np.zeros((n_none, 6)), wrench_ref])
    samples = FTSamples(
        read_sensor(rng, true, bias, gain),
        ("none",) * n_none + ("known",) * n_known,
        wrench_ref=np.vstack([np.full((n_none, 6), np.nan), wrench_ref]),
    )
    cal = fit_ft_calibration(samples)
    assert set(cal.not_identifiable) == {"gain_fx", "gain_fy", "gain_tx", "gain_ty"}
    assert np.all(np.abs(normalised_errors(cal, bias, gain)) < 3.5)


def test_too_few_rows_is_an_error_naming_the_axis():
    samples = FTSamples(np.zeros((1, 6)), ("none",))
    with pytest.raises(FTCalibrationError, match=r"too few rows for axis fx"):
        fit_ft_calibration(samples)


# --------------------------------------------------------------------------------------------
# The calibrated wrench


def calibration(bias, gain):
    zeros = np.zeros(3)
    return FTCalibration(
        bias_force=bias[:3],
        gain_force=gain[:3],
        bias_torque=bias[3:],
        gain_torque=gain[3:],
        bias_force_std=zeros,
        gain_force_std=zeros,
        bias_torque_std=zeros,
        gain_torque_std=zeros,
    )


finite = st.floats(-50, 50, allow_nan=False)
gains = st.floats(0.5, 2.0) | st.floats(-2.0, -0.5)


@given(
    bias=st.lists(finite, min_size=6, max_size=6),
    gain=st.lists(gains, min_size=6, max_size=6),
    wrench=st.lists(st.lists(finite, min_size=6, max_size=6), min_size=1, max_size=4),
)
def test_apply_inverts_the_measurement_model_in_both_paper_forms(bias, gain, wrench):
    bias, gain, true = np.array(bias), np.array(gain), np.array(wrench)
    cal = calibration(bias, gain)
    raw = gain * true + bias  # the measurement model, written out
    np.testing.assert_allclose(cal.apply(raw), true, rtol=1e-12, atol=1e-11)
    # eq. 18: f = diag(c)⁻¹ (f_raw − f_0) with c = gain_force, f_0 = bias_force
    f_cal = (raw[:, :3] - cal.bias_force) / cal.gain_force
    np.testing.assert_allclose(f_cal, true[:, :3], rtol=1e-12, atol=1e-11)
    # eq. 19: τ = τ_0 + diag(g) τ_raw, the same map from the other side
    tau0, g = cal.torque_paper_form()
    np.testing.assert_allclose(tau0 + g * raw[:, 3:], true[:, 3:], rtol=1e-12, atol=1e-10)


def test_apply_broadcasts_and_checks_the_last_axis():
    cal = calibration(np.arange(6.0), np.full(6, 2.0))
    assert cal.apply(np.zeros((2, 5, 6))).shape == (2, 5, 6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        cal.apply(np.zeros(5))


@settings(max_examples=15)
@given(k=st.floats(1e-3, 1e3))
def test_changing_the_force_unit_scales_the_force_biases_only(k):
    """Data in another force unit (N × k): same gains, biases and errors × k, same verdicts."""
    rng = np.random.default_rng(9)
    bias, gain = random_truth(rng)
    samples = hung_mass_samples(rng, bias, gain, n_none=20, n_mass=40)
    scaled = FTSamples(
        samples.wrench_raw * np.array([k, k, k, 1, 1, 1]),
        samples.load,
        f_ref_norm=samples.f_ref_norm * k,
    )
    a, b = fit_ft_calibration(samples), fit_ft_calibration(scaled)
    np.testing.assert_allclose(b.bias_force, k * a.bias_force, rtol=1e-7)
    np.testing.assert_allclose(b.bias_force_std, k * a.bias_force_std, rtol=1e-5)
    np.testing.assert_allclose(b.gain_force, a.gain_force, rtol=1e-9)
    np.testing.assert_allclose(b.gain_force_std, a.gain_force_std, rtol=1e-5)
    assert b.not_identifiable == a.not_identifiable


def test_calibration_rejects_a_zero_gain_naming_the_field():
    with pytest.raises(ValueError, match=r"gain_torque\[1\] \(gain_ty\) = 0"):
        calibration(np.zeros(6), np.array([1.0, 1.0, 1.0, 1.0, 0.0, 1.0]))


# --------------------------------------------------------------------------------------------
# TOML


def fitted_with_gaps():
    rng = np.random.default_rng(2)
    bias, gain = random_truth(rng)
    return fit_ft_calibration(hung_mass_samples(rng, bias, gain, directions=[0, 0, 1.0]))


def test_toml_round_trip(tmp_path):
    cal = fitted_with_gaps()
    assert cal.not_identifiable  # the round trip must carry NaN standard errors too
    text = cal.to_toml()
    assert text.startswith("# F/T sensor calibration")
    table = tomllib.loads(text)["ft_calibration"]
    assert table["not_identifiable"] == list(cal.not_identifiable)
    path = tmp_path / "ft.toml"
    path.write_text(text, encoding="utf-8")
    back = load_ft_calibration(path)
    for name in (
        "bias_force",
        "gain_force",
        "bias_torque",
        "gain_torque",
        "bias_force_std",
        "gain_force_std",
        "bias_torque_std",
        "gain_torque_std",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name))
    assert back.not_identifiable == cal.not_identifiable
    assert back.residual_rms_force == cal.residual_rms_force
    assert (back.rows_none, back.rows_magnitude) == (50, 60)


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("gain_force = [", "gain_force = [0.0, ", r"gain_force\b.*at most 3"),
        ("rows_none = 50\n", "", r"ft_calibration\.rows_none: Field required"),
        ("rows_none = 50\n", "rows_none = 50\ncolour = 1\n", r"ft_calibration\.colour"),
        ("rows_none = 50", "rows_none = -1", r"ft_calibration\.rows_none"),
        ('"gain_fx",', '"gain_fx", "gain_fw",', r"unknown parameter 'gain_fw'"),
        ('"gain_fx",', "", r"gain_force_std\[0\] = nan.*gain_fx in not_identifiable"),
        ("[ft_calibration]", "[ft_calib]", r"no \[ft_calibration\] table"),
    ],
)
def test_bad_toml_names_the_field(old, new, message):
    text = fitted_with_gaps().to_toml()
    assert old in text
    with pytest.raises(FTCalibrationError, match=message):
        FTCalibration.from_toml(text.replace(old, new, 1), source="ft.toml")


def test_toml_with_a_zero_gain_is_refused():
    text = fitted_with_gaps().to_toml()
    table = tomllib.loads(text)["ft_calibration"]
    line = "gain_torque = [\n    1.0,\n"
    assert line in text
    assert table["gain_torque"][0] == 1.0
    with pytest.raises(FTCalibrationError, match=r"ft_calibration\.gain_torque\[0\].*nonzero"):
        FTCalibration.from_toml(text.replace(line, "gain_torque = [\n    0.0,\n"))


# --------------------------------------------------------------------------------------------
# CSV


def write_csv(path, samples, t=True):
    header = (["t"] if t else []) + [*AXES, "load", *(f"{a}_ref" for a in AXES), "f_ref_norm"]
    with open(path, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        for i, label in enumerate(samples.load):
            cells = [0.001 * i] if t else []
            cells += [repr(float(v)) for v in samples.wrench_raw[i]]
            cells.append(label)
            cells += ["" if math.isnan(v) else repr(float(v)) for v in samples.wrench_ref[i]]
            norm = samples.f_ref_norm[i]
            cells.append("" if math.isnan(norm) else repr(float(norm)))
            writer.writerow(cells)


def mixed_samples(rng=None):
    """A few rows of each kind: 3 no-load, 3 known wrench, 3 hung mass."""
    rng = rng or np.random.default_rng(0)
    bias, gain = random_truth(rng)
    known = known_load_samples(rng, bias, gain, n_none=3, n_known=3)
    mass = hung_mass_samples(rng, bias, gain, n_none=0, n_mass=3)
    return FTSamples(
        np.vstack([known.wrench_raw, mass.wrench_raw]),
        known.load + mass.load,
        wrench_ref=np.vstack([known.wrench_ref, mass.wrench_ref]),
        f_ref_norm=np.concatenate([known.f_ref_norm, mass.f_ref_norm]),
    )


def test_csv_round_trip(tmp_path):
    samples = mixed_samples()
    path = tmp_path / "ft.csv"
    write_csv(path, samples)
    back = read_ft_csv(path)
    assert back.load == samples.load
    np.testing.assert_array_equal(back.wrench_raw, samples.wrench_raw)
    np.testing.assert_array_equal(back.wrench_ref, samples.wrench_ref)
    np.testing.assert_array_equal(back.f_ref_norm, samples.f_ref_norm)
    np.testing.assert_allclose(back.t, 0.001 * np.arange(9))


def test_csv_needs_only_the_columns_its_rows_use(tmp_path):
    path = tmp_path / "static.csv"
    path.write_text("fx,fy,fz,tx,ty,tz,load\n" + "0.1,0.2,0.3,0.01,0.02,0.03,none\n" * 3)
    samples = read_ft_csv(path)
    assert samples.load == ("none",) * 3
    assert samples.t is None


def edited_csv(tmp_path, edit):
    """Write the mixed sample file, apply ``edit`` to its list of rows, return the path."""
    path = tmp_path / "ft.csv"
    write_csv(path, mixed_samples())
    with open(path, newline="", encoding="utf-8") as handle:
        rows = list(csv.reader(handle))
    edit(rows)
    with open(path, "w", newline="", encoding="utf-8") as handle:
        csv.writer(handle).writerows(rows)
    return path


def set_cell(row, column, value):
    def edit(rows):
        rows[row][rows[0].index(column)] = value

    return edit


def drop_column(column):
    def edit(rows):
        k = rows[0].index(column)
        for cells in rows:
            del cells[k]

    return edit


BAD_FILES = {
    "missing raw column": (drop_column("fy"), r"required column 'fy' is missing"),
    "missing reference column": (drop_column("ty_ref"), r"row 4, column ty_ref: the column is"),
    "missing magnitude column": (drop_column("f_ref_norm"), r"row 7, column f_ref_norm"),
    "unknown column": (lambda rows: rows[0].__setitem__(1, "fx_raw"), r"unknown column 'fx_raw'"),
    "nan raw": (set_cell(3, "fy", "nan"), r"row 3, column fy: .*not finite"),
    "text raw": (set_cell(2, "tz", "12,5"), r"row 2, column tz: '12,5' is not a number"),
    "empty raw": (set_cell(5, "fx", ""), r"row 5, column fx"),
    "unknown label": (set_cell(2, "load", "static"), r"row 2, column load: unknown label"),
    "empty reference": (set_cell(5, "tx_ref", ""), r"row 5, column tx_ref: needed for load = kn"),
    "reference on no-load row": (set_cell(1, "fz_ref", "1.0"), r"row 1, column fz_ref: must be"),
    "negative magnitude": (set_cell(8, "f_ref_norm", "-9.81"), r"row 8, column f_ref_norm"),
    "empty magnitude": (set_cell(9, "f_ref_norm", ""), r"row 9, column f_ref_norm"),
    "short row": (lambda rows: rows[6].pop(), r"row 6 \(line 7\) has 14 cells; the header has 15"),
    "blank line": (lambda rows: rows.insert(2, []), r"row 2 \(line 3\) is empty"),
    "nan time": (set_cell(4, "t", "inf"), r"row 4, column t"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_csv_names_the_row_and_column(tmp_path, case):
    edit, message = BAD_FILES[case]
    path = edited_csv(tmp_path, edit)
    with pytest.raises(FTCalibrationError, match=message) as error:
        read_ft_csv(path)
    assert str(path) in str(error.value)


def test_empty_and_header_only_files(tmp_path):
    empty, header = tmp_path / "empty.csv", tmp_path / "header.csv"
    empty.write_text("")
    header.write_text("fx,fy,fz,tx,ty,tz,load\n")
    with pytest.raises(FTCalibrationError, match="is empty"):
        read_ft_csv(empty)
    with pytest.raises(FTCalibrationError, match="no data rows"):
        read_ft_csv(header)


# --------------------------------------------------------------------------------------------
# CLI


def parse(argv):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    add_ft_parser(sub.add_parser("calibrate").add_subparsers(dest="calibrate_command"))
    return parser.parse_args(argv)


def test_cli_writes_a_calibration_that_loads_back(tmp_path, capsys):
    rng = np.random.default_rng(21)
    bias, gain = random_truth(rng)
    data, out = tmp_path / "ft.csv", tmp_path / "calib" / "ft_calib.toml"
    write_csv(data, known_load_samples(rng, bias, gain), t=False)
    args = parse(["calibrate", "ft", "--data", str(data), "--out", str(out)])
    assert args.handler(args) == 0
    printed = capsys.readouterr().out
    for expected in ("fx: bias", "tz: bias", "residual rms", f"wrote {out}"):
        assert expected in printed
    cal = load_ft_calibration(out)
    assert (cal.rows_none, cal.rows_known) == (40, 30)
    assert np.all(np.abs(normalised_errors(cal, bias, gain)) < 4.0)


def test_cli_reports_gaps_in_the_summary(tmp_path, capsys):
    data, out = tmp_path / "static.csv", tmp_path / "ft.toml"
    data.write_text(
        "fx,fy,fz,tx,ty,tz,load\n"
        + "".join(f"{0.1 + 0.01 * (i % 3)},0.2,0.3,0.01,0.02,0.03,none\n" for i in range(9))
    )
    args = parse(["calibrate", "ft", "--data", str(data), "--out", str(out)])
    assert args.handler(args) == 0
    assert "not identifiable from these data" in capsys.readouterr().out
    assert "gain_fx" in load_ft_calibration(out).not_identifiable


@pytest.mark.parametrize(
    ("content", "out_name", "message"),
    [
        ("fx,fy,fz,tx,ty,tz,load\n1,2,3,4,5,6,loaded\n", "ft.toml", r"row 1, column load"),
        ("fx,fy,fz,tx,ty,tz,load\n1,2,3,4,5,6,none\n", "ft.toml", r"too few rows"),
        (None, "ft.toml", r"--data .*no such file"),
        ("fx,fy,fz,tx,ty,tz,load\n", "ft.json", r"--out .*\.toml"),
    ],
    ids=["bad label", "one row", "missing file", "bad suffix"],
)
def test_cli_bad_input_is_a_usage_error(tmp_path, content, out_name, message):
    data = tmp_path / "ft.csv"
    if content is not None:
        data.write_text(content)
    args = parse(["calibrate", "ft", "--data", str(data), "--out", str(tmp_path / out_name)])
    with pytest.raises(UsageError, match=message) as error:
        args.handler(args)
    assert "\n" not in str(error.value)
