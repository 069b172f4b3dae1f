"""The GUI on a real X server (Xvfb at 1366×768), driven with real input events (xdotool):
the path a person takes. ``.ci/run`` installs Xvfb, xdotool and libxcb-cursor0; the README's
screenshot comes from here (``SOFTRIG_UPDATE_SCREENSHOT=1`` refreshes docs/screenshot.png).
"""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
from pathlib import Path

import pytest

#: one GUI session of about 10 s of CPU: marked slow (in every full run, as .ci/run makes)
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
README_SCREENSHOT = ROOT / "docs" / "screenshot.png"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


@pytest.fixture
def x_display():
    """An Xvfb screen of 1366×768 (24 bit), its display name; stopped afterwards."""
    xvfb = shutil.which("Xvfb")
    if xvfb is None or shutil.which("xdotool") is None:
        pytest.skip("Xvfb and xdotool are not installed (.ci/run installs them: "
                    "apt-get install xvfb xdotool libxcb-cursor0)")
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen([xvfb, "-displayfd", str(write_fd), "-screen", "0", "1366x768x24",
                             "-nolisten", "tcp"], pass_fds=(write_fd,),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_fd)
    with os.fdopen(read_fd) as fh:             # Xvfb writes the number once it accepts
        number = fh.readline().strip()
    assert number.isdigit(), "Xvfb did not start"
    try:
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(30)


def test_gui_driven_with_real_input_on_x(x_display, tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}
    env.update(DISPLAY=x_display, QT_QPA_PLATFORM="xcb", XDG_CONFIG_HOME=str(tmp_path),
               PYTHONPATH=str(ROOT))
    done = subprocess.run([sys.executable, "-m", "tests.x11_driver", str(tmp_path / "out")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    out = tmp_path / "out"
    result = json.loads((out / "result.json").read_text())
    assert result["screen"] == [1366, 768]
    assert result["window"][0] <= 1366 and result["window"][1] <= 768
    assert result["controls_on_screen"]
    assert result["running_after_click"] == "running"
    assert result["close_question_modal"] is False and result["save_dialog_modal"] is False
    for key in ("first_stop", "second_stop"):
        status, reason = result[key]
        assert status == "aborted" and "EMERGENCY STOP" in reason, key
    assert "EMERGENCY STOP" in result["banner"] and "pressure" not in result["banner"]
    # the cursor readout under the real pointer, in every plot
    assert result["readout_loop"].startswith("strain ") and "nearest sample: t = " in \
        result["readout_loop"]
    assert result["readout_time"].startswith("t = ") and " %" in result["readout_time"]
    assert result["window_after_readouts"] == result["window"]   # long readouts never widen it
    for name in ("idle", "mid-run", "close-question", "after-stop"):
        assert png_size(out / f"{name}.png") == (1366, 768)
    if os.environ.get("SOFTRIG_UPDATE_SCREENSHOT") == "1":
        shutil.copyfile(out / "mid-run.png", README_SCREENSHOT)


@pytest.mark.parametrize("mode", ["run", "move"])
@pytest.mark.parametrize("press", ["mouse", "key"])
def test_stop_over_every_menu_drop_down_and_dialog_on_x(x_display, tmp_path, mode, press):
    """Every menu, drop-down, the plots' context menu and each dialog open during a run
    (``mode`` "run") or a manual move ("move"), EMERGENCY STOP pressed with a real click on
    its centre or the real F12 key: the stop registers, the popup closes, nothing under the
    pointer is triggered, and the simulated stage reads back stopped (the run's safe state:
    retracted to the start position; a manual move: stopped where it was, not at its
    target)."""
    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}
    env.update(DISPLAY=x_display, QT_QPA_PLATFORM="xcb", XDG_CONFIG_HOME=str(tmp_path),
               PYTHONPATH=str(ROOT))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "tests.x11_stop_driver", str(out), mode,
                           press], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    cases = json.loads((out / "result.json").read_text())["cases"]
    names = [c["case"] for c in cases]
    assert {"menu File", "menu Run", "menu View"} <= set(names)
    assert ("plot context menu" in names) == (mode == "run")      # no plots before a run
    assert any(n.startswith("drop-down") for n in names)
    assert ("close the window" in names) if mode == "run" else ("fit file" in names)
    for c in cases:
        name = c["case"]
        assert c["open"], name
        assert not c.get("modal", False) and not c.get("dialog_over_button", False), name
        assert not c["popup_left_open"] and not c["new_dialogs"], name
        (x1, moving1), (x2, moving2) = c["readback"]
        # still: the same place 0.3 s apart within the position's read-back noise (a stage
        # still moving at 0.5 mm/s would have gone 150 µm)
        assert not moving1 and not moving2 and abs(x1 - x2) < 1e-6, c
        if mode == "run":
            assert c["status"] == "aborted" and c["reason"] == "EMERGENCY STOP", name
            assert not c["paused"], name
            assert abs(c["safe_readback"]["position"] - 0.0175) < 1e-5, name
            assert abs(x1 - 0.0175) < 1e-5, name
        else:
            assert abs(x1 - c["target"]) > 1e-3, name          # stopped on the way
            assert c["banner"].startswith("EMERGENCY STOP (no run): stage stopped at "), name
            assert "not retracted" in c["banner"], name


def test_history_and_queue_driven_with_real_input_on_x(x_display, tmp_path):
    """The History search typed and its columns sorted and hidden with the real pointer;
    a queue built, reordered, saved through the Save… dialog and run from the Queue dock:
    checked against the synthetic runs' truth and the queue's state file."""
    from app.services.queue import load_queue, state_path

    env = {k: v for k, v in os.environ.items() if k != "QT_QPA_PLATFORM"}
    env.update(DISPLAY=x_display, QT_QPA_PLATFORM="xcb", XDG_CONFIG_HOME=str(tmp_path),
               PYTHONPATH=str(ROOT))
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "tests.x11_queue_driver", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "result.json").read_text())
    runs = [t for t in result["truth"] if t["kind"] == "run"]
    assert sorted(result["searched"]) == sorted(t["name"] for t in runs
                                                if t["sample"] == "HG-batch-8")
    by_name = {t["name"]: t for t in runs}
    peaks = [by_name[n]["peak"] for n in result["sorted_by_peak"]
             if by_name[n]["status"] != "running"]
    assert result["sort_column"] == "peak" and peaks == sorted(peaks)
    assert result["operator_hidden"] and result["menu_modal"] is False
    assert result["save_dialog_modal"] is False
    assert result["order"] == ["10 s", "5 s", "2 min"]
    assert all(" — ends " in line for line in result["list"]) and "the queue ends" in \
        result["schedule"]
    path = Path(result["queue_file"])
    items = load_queue(path).items
    assert [(i.kind, dict(i.settings).get("hold")) for i in items] == [
        ("run", "10 s"), ("run", "5 s"), ("rest", None)]
    assert all(i.option("sample") == "HG-x11" for i in items if i.kind == "run")
    state = json.loads(state_path(path).read_text())
    assert [r["status"] for r in state["items"]] == ["completed"] * 3, state
    for record in state["items"][:2]:
        meta = json.loads((Path(record["folder"]) / "metadata.json").read_text())
        assert meta["status"] == "completed" and meta["protocol"]["params"]["rate"] == \
            pytest.approx(2e-3)
    assert "queue completed: 3 entries" in result["status"]
