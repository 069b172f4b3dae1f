"""CLI device tools: ``softrig emulate c863`` and ``softrig rig check``."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from drivers.clock import MonotonicClock
from drivers.pi_c863 import C863Stage

REPO = Path(__file__).resolve().parents[1]


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_emulate_c863_serves_the_real_driver():
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "emulate", "c863", "--referenced"],
                            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/")
        stage = C863Stage(port=port, timeout=2.0)
        info = stage.connect()
        assert "C-863" in info.model
        lo, hi = stage.travel_limits
        assert lo < hi
        stage.set_velocity(min(stage.max_velocity, 0.005))
        target = lo + 0.25 * (hi - lo)
        stage.move_to(target)
        stage.wait_until_still(MonotonicClock(), timeout=30.0)
        assert stage.position() == pytest.approx(target, abs=1e-6)
        stage.close()
    finally:
        proc.stdin.write("quit\n")
        proc.stdin.flush()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_rig_check_sim_rig_prints_identity_and_limits():
    r = _cli("rig", "check", "sim-3d")
    assert r.returncode == 0, r.stderr
    assert "stage: simulated C-863" in r.stdout and "travel_limits" in r.stdout
    assert "force: simulated NI USB-6211" in r.stdout


def test_rig_check_real_rig_without_hardware_says_what_is_missing():
    r = _cli("rig", "check", "drivers/rigs/lab-3d.toml")
    assert r.returncode == 1
    assert "stage: NOT AVAILABLE" in r.stdout and "/dev/ttyUSB0" in r.stdout
    assert "force: NOT AVAILABLE" in r.stdout and "sim-3d" in r.stdout
    r = _cli("rig", "check", "drivers/rigs/lab-2d.toml")
    assert r.returncode == 1 and "fgt-SDK" in r.stdout


def test_rig_check_bad_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[devices.stage]\nbackend = 'warp'\n")
    r = _cli("rig", "check", str(bad))
    assert r.returncode == 2 and "warp" in r.stderr


def test_model_demo_prints_the_three_forces():
    r = _cli("model", "demo")
    assert r.returncode == 0
    assert "peak force   0.15" in r.stdout and "min force    -0.00103" in r.stdout
