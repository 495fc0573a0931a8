"""`fracjoint operator`: files, JSON figures and bad arguments."""

import json

import numpy as np
import pytest

from fracjoint.sim.cli import main


def test_operator_writes_curves_plots_and_json(tmp_path, capsys):
    out = tmp_path / "op"
    rc = main(["operator", "--method", "oustaloup", "--alpha", "-0.5", "--T", "2",
               "--out", str(out), "--json"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("step_max_error", "relax_max_error", "band_mag_max_error_db",
                "band_phase_max_error_deg"):
        assert np.isfinite(report[key])
    for name in ("step", "relax", "bode"):
        assert (out / f"{name}.csv").stat().st_size > 0
        assert (out / f"{name}.png").read_bytes()[:4] == b"\x89PNG"
    step = np.genfromtxt(out / "step.csv", delimiter=",", names=True)
    assert step.dtype.names == ("t", "approx", "exact")
    assert report["step_max_error"] == pytest.approx(np.max(np.abs(step["approx"] - step["exact"])))
    bode = np.genfromtxt(out / "bode.csv", delimiter=",", names=True)
    assert bode.dtype.names == ("w", "mag_db", "phase_deg", "ideal_mag_db", "ideal_phase_deg")
    assert np.allclose(bode["ideal_phase_deg"], -45.0)


def test_operator_several_cases(tmp_path, capsys):
    rc = main(["operator", "--method", "gl-short", "--alpha", "-0.5", "0.5", "--T", "1",
               "--memory", "0.5", "--out", str(tmp_path), "--json"])
    assert rc == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    assert [c["alpha"] for c in cases] == [-0.5, 0.5]
    assert (tmp_path / "gl-short_alpha-0.5" / "relax.csv").exists()
    assert "| gl-short | 0.5 |" in (tmp_path / "summary.md").read_text()


BAD = [
    (["--band", "10", "1"], "--band", "0 < LO < HI"),
    (["--band", "-1", "10"], "--band", "0 < LO < HI"),
    (["--band", "1", "inf"], "--band", "finite"),
    (["--order", "0"], "--order", "N >= 1"),
    (["--alpha", "0"], "--alpha", "0 < |alpha| < 1"),
    (["--alpha", "1.5"], "--alpha", "0 < |alpha| < 1"),
    (["--alpha", "nan"], "--alpha", "finite"),
    (["--dt", "0"], "--dt", "positive"),
    (["--dt", "nan"], "--dt", "finite"),
    (["--T", "1e-5"], "--T", "at least 10 steps"),
    (["--K", "-1"], "--K", "positive"),
]


@pytest.mark.parametrize(("extra", "key", "words"), BAD, ids=[b[1] + ":" + b[0][1] for b in BAD])
def test_bad_arguments_exit_2(tmp_path, capsys, extra, key, words):
    args = ["operator", "--method", "oustaloup", "--alpha", "-0.5", "--out", str(tmp_path / "x")]
    args += extra
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{key}: expected" in err and words in err and "Traceback" not in err
    assert not (tmp_path / "x").exists()  # nothing written


def test_gl_alpha_zero_and_unknown_method(tmp_path, capsys):
    assert main(["operator", "--method", "gl", "--alpha", "0", "--out", str(tmp_path)]) == 2
    assert "alpha = 0 is the identity" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["operator", "--method", "bogus", "--alpha", "0.5", "--out", str(tmp_path)])
    assert exc.value.code == 2
