"""`exoassist run` in-process: exit codes, recording and metrics files."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from controller.config import Params
from controller.recording import columns, read_recording
from controller.sim.gait import stride_frequency


def test_walk_20s_writes_recording_and_metrics(tmp_path, capsys) -> None:
    rec, met = tmp_path / "walk.csv", tmp_path / "walk.json"
    rc = main(["run", "--scenario", "walk", "--duration", "20", "--record", str(rec),
               "--metrics", str(met)])  # fmt: skip
    assert rc == 0
    data, meta = read_recording(rec)
    params = Params()
    assert list(data) == columns(params.oscillator.n)
    assert len(data["t"]) == 20000
    assert np.allclose(np.diff(data["t"]), 1e-3)
    assert meta["complete"] and meta["scenario"] == "walk" and meta["faults"] == []
    m = json.loads(met.read_text())
    assert set(m) >= {"legs", "max_abs_tau", "interaction_rms", "loop", "faults"}
    assert m["faults"] == []
    assert m["loop"]["cycles"] == 20000 and m["loop"]["rate_hz"] == 1000.0
    assert set(m["loop"]["period_error_us"]) == {"p50", "p99", "max"}
    assert 0.0 < m["max_abs_tau"] <= params.control.torque_limit
    assert m["max_abs_tau"] == pytest.approx(
        max(np.abs(data["tau_right"]).max(), np.abs(data["tau_left"]).max()), abs=1e-9
    )
    assert m["interaction_rms"] > 0.0
    omega_true = 2 * math.pi * stride_frequency(1.0)  # walk: 1.0 m/s after 0.5 s standing
    for leg in ("right", "left"):
        lm = m["legs"][leg]
        assert set(lm) == {"onset_s", "rms_est_deg", "rms_pred_deg", "omega_final"}
        assert lm["onset_s"] is not None and 0.5 < lm["onset_s"] < 15.0
        assert lm["omega_final"] == pytest.approx(omega_true, rel=0.1)
        assert lm["omega_final"] == pytest.approx(data[f"omega_{leg}"][-1], rel=1e-6)
    assert '"scenario": "walk"' in capsys.readouterr().out


def test_a_fault_exits_non_zero_and_is_reported(tmp_path) -> None:
    # an encoder-disagreement bound inside the ±0.5° play trips once the leg moves
    met = tmp_path / "m.json"
    rc = main(["run", "--scenario", "walk", "--duration", "3", "--metrics", str(met),
               "--set", "safety.encoder_disagreement=0.001"])  # fmt: skip
    assert rc == 1
    m = json.loads(met.read_text())
    assert m["faults"] and m["faults"][0]["kind"] == "encoder"
    assert "encoder disagreement" in m["faults"][0]["reason"]


def test_bad_arguments_are_refused(tmp_path, capsys) -> None:
    assert main(["run", "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["run", "--duration", "1", "--scenario", "moonwalk"]) == 2
    missing = tmp_path / "nope" / "r.csv"
    assert main(["run", "--duration", "1", "--record", str(missing)]) == 2
    assert "folder does not exist" in capsys.readouterr().err
    assert not missing.parent.exists()
    assert main(["run", "--duration", "1", "--set", "sim.link_mass=-2"]) == 2


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_cleanly(tmp_path, sig) -> None:
    rec, met = tmp_path / "r.csv", tmp_path / "m.json"
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "run", "--duration", "60", "--realtime",
         "--record", str(rec), "--metrics", str(met)],
        cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # wait until cycles are being recorded
            if rec.exists() and rec.stat().st_size > 2000:
                break
            time.sleep(0.1)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err  # 130 or 143, as a shell reports it
    m = json.loads(met.read_text())
    assert m["interrupted"] is True and 0 < m["loop"]["cycles"] < 60000
    data, meta = read_recording(rec)
    assert meta["complete"] is True  # closed on the way out, not cut off
    assert len(data["t"]) > 0


def test_drive_setup_failure_is_a_clear_error(capsys) -> None:
    # a drive on the host's own node id cannot work: refused before anything is enabled
    rc = main(["run", "--duration", "1", "--set", "hardware.can.host_node_id=2"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "exoassist run: error:" in err and "node 2" in err


@pytest.mark.parametrize(
    ("scenario", "drive"),
    [("speed-change", "config"), ("stop-go", "config"), ("pendulum", "transparent")],
)
def test_other_scenarios_run_without_fault(tmp_path, scenario, drive) -> None:
    # the pendulum is the paper's transparency check: assistance on a free link is
    # test_assistance_does_not_pump_a_free_pendulum's matter
    met = tmp_path / "m.json"
    args = ["--scenario", scenario, "--drive", drive, "--duration", "5", "--metrics", str(met)]
    assert main(["run", *args]) == 0
    m = json.loads(met.read_text())
    assert m["faults"] == [] and m["loop"]["cycles"] == 5000 and m["scenario"] == scenario
    assert m["interaction_rms"] > 0.0 and m["max_abs_tau"] <= Params().control.torque_limit


@pytest.mark.parametrize(
    "variant",
    [
        pytest.param(
            "robust",
            marks=pytest.mark.xfail(
                strict=True,
                reason="known defect of the robust estimator (no longer the default: "
                "normalised is, docs/oscillators.md): it takes a free pendulum's swing for "
                "gait and the assistance pumps it (to ±130° within 5 s); the normalised "
                "variant's walking mode keeps assistance off",
            ),
        ),
        "normalised",
    ],
)
def test_assistance_does_not_pump_a_free_pendulum(tmp_path, variant) -> None:
    rec = tmp_path / "r.csv"
    args = ["--scenario", "pendulum", "--duration", "8", "--record", str(rec)]
    main(["run", *args, "--set", f"oscillator.variant={variant}"])
    data, _ = read_recording(rec)
    swing = np.degrees(np.max(np.abs(data["q_right"] - Params().sim.com_angle)))
    assert swing < 45.0  # released 20° beyond the equilibrium: it may only decay


def test_a_run_a_script_started_in_the_background_stops_on_sigint(tmp_path) -> None:
    # a non-interactive shell starts `cmd &` with SIGINT ignored, and Python keeps it
    # ignored unless the program installs a handler of its own
    rec, met = tmp_path / "r.csv", tmp_path / "m.json"
    script = (
        f'"{sys.executable}" -m app.cli run --duration 60 --realtime --record "{rec}" '
        f'--metrics "{met}" > /dev/null & echo $!; wait $!'
    )
    root = Path(__file__).resolve().parent.parent
    shell = subprocess.Popen(
        ["bash", "-c", script], cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        assert shell.stdout is not None
        pid = int(shell.stdout.readline())
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # wait until cycles are being recorded
            if rec.exists() and rec.stat().st_size > 2000:
                break
            time.sleep(0.1)
        os.kill(pid, signal.SIGINT)
        _, err = shell.communicate(timeout=20)
    finally:
        shell.kill()
    assert shell.returncode == 128 + signal.SIGINT, err  # `wait` passes on the run's status
    assert json.loads(met.read_text())["interrupted"] is True
