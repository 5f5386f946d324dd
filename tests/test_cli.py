"""The `exoassist` dispatcher: common flags, errors, and the export command."""

import math

from mcap.reader import make_reader

from app.cli import main
from controller.config import Params, load_params
from controller.law import ControlLaw
from controller.recording import RecordingWriter


def _recording(path):
    params = Params()
    law = ControlLaw(params)
    with RecordingWriter(path, params.oscillator.n, ["right", "left"], {"config": params}) as rec:
        for k in range(200):
            t = k * 0.001
            q = {"hip_right": 0.2 * math.sin(5 * t), "hip_left": 0.2 * math.cos(5 * t)}
            out = law.step(q, q)
            rec.append(t, {"right": out["hip_right"], "left": out["hip_left"]})
    return path


def test_export_writes_an_mcap_with_one_message_per_cycle_and_leg(tmp_path, capsys):
    rec = _recording(tmp_path / "trial.csv")
    out = tmp_path / "trial.mcap"
    assert main(["export", str(rec), "--out", str(out)]) == 0
    with out.open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count >= 2 * 200
    assert "wrote" in capsys.readouterr().out


def test_export_of_a_missing_file_is_a_clear_error(tmp_path, capsys):
    out = tmp_path / "x.mcap"
    assert main(["export", str(tmp_path / "nope.csv"), "--out", str(out)]) != 0
    assert "error" in capsys.readouterr().err
    assert not out.exists()


def test_bad_override_and_bad_config_exit_2_with_a_message(tmp_path, capsys):
    rec = _recording(tmp_path / "trial.csv")
    args = ["export", str(rec), "--out", str(tmp_path / "o.mcap")]
    assert main([*args, "--set", "assistance.k_a=-3"]) == 2
    assert "assistance.k_a" in capsys.readouterr().err
    assert main([*args, "--config", str(tmp_path / "missing.toml")]) == 2
    assert "config file not found" in capsys.readouterr().err
    assert load_params().assistance.k_a == Params().assistance.k_a


def test_unknown_command_is_refused(capsys):
    assert main(["fly"]) == 2
