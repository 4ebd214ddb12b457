"""Watching a run in sumo-gui (`predcomp.sim.watch`, the bridge's gui part, `run --gui*`).

The GUI test opens sumo-gui on a virtual display (Xvfb, Debian's ``xvfb``; `.ci/run`
installs it) and drives a short run. It skips only when the machine has no Xvfb binary,
and fails instead when ``PREDCOMP_REQUIRE_XVFB=1`` (set by `.ci/run`).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from predcomp.cli import main
from predcomp.errors import UsageError
from predcomp.scenario import load_scenario
from predcomp.sim.sumo_bridge import SumoOptions
from predcomp.sim.watch import Watcher, WatchSettings

REPO = Path(__file__).resolve().parents[1]
CURVE = REPO / "scenarios" / "motorway_curve.toml"


def short_curve(folder: Path, duration_s: float) -> Path:
    """The motorway curve scenario (30 m/s), ``duration_s`` long."""
    path = folder / "curve.toml"
    path.write_text(CURVE.read_text().replace("duration_s = 30.0", f"duration_s = {duration_s}")
                    .replace('net = "', f'net = "{REPO}/'))
    return path


# ---- without a display ------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, message", [
    ({"speed": 0.0}, "speed: must be > 0"),
    ({"speed": math.nan}, "speed: must be > 0"),
    ({"screenshot_period_s": -1.0}, "screenshot_period_s: must be > 0"),
    ({"view_span_m": 0.0}, "view_span_m: must be > 0"),
    ({"window_px": (10, 10)}, "window_px"),
])
def test_watch_settings_refuse_impossible_values(kwargs, message):
    with pytest.raises(UsageError, match=message):
        WatchSettings(**kwargs)


def test_quit_on_end_only_when_asked():
    assert "--quit-on-end" in SumoOptions(gui=True).sumo_args()
    args = SumoOptions(gui=True, gui_quit_on_end=False).sumo_args()
    assert "--quit-on-end" not in args and "--start" in args


@pytest.mark.parametrize("argv, message", [
    (["--gui-speed", "2"], "--gui-speed needs --gui"),
    (["--gui-screenshot", "shots"], "--gui-screenshot needs --gui"),
    (["--gui", "--gui-speed", "0"], "--gui-speed: must be > 0"),
    (["--gui", "--gui-speed", "nan"], "--gui-speed: must be > 0"),
    (["--gui", "--gui-screenshot-period-s", "0"], "--gui-screenshot-period-s: must be > 0"),
])
def test_run_refuses_bad_gui_options_with_exit_2(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":12345")  # never reached: the options are checked first
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(CURVE), "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_gui_without_a_display_exits_2_before_making_anything(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["run", str(CURVE), "--out", str(tmp_path / "o"), "--gui", "--gui-speed", "2",
                 "--gui-screenshot", str(tmp_path / "shots")]) == 2
    assert "--gui: no display" in capsys.readouterr().err
    assert not (tmp_path / "shots").exists() and not (tmp_path / "o").exists()


def test_gui_screenshot_onto_a_file_exits_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":12345")
    (tmp_path / "f").write_text("")
    assert main(["run", str(CURVE), "--out", str(tmp_path / "o"), "--gui",
                 "--gui-screenshot", str(tmp_path / "f")]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err


# ---- in sumo-gui on a virtual display ---------------------------------------------------


@pytest.fixture
def virtual_display(monkeypatch):
    """An Xvfb display for the test (DISPLAY set), stopped afterwards."""
    binary = shutil.which("Xvfb")
    if binary is None:
        if os.environ.get("PREDCOMP_REQUIRE_XVFB") == "1":
            pytest.fail("PREDCOMP_REQUIRE_XVFB=1 but there is no Xvfb binary (Debian: apt-get install xvfb)")
        pytest.skip("no Xvfb binary on this machine (Debian: apt-get install xvfb): sumo-gui needs a display")
    read_fd, write_fd = os.pipe()
    proc = subprocess.Popen([binary, "-displayfd", str(write_fd), "-screen", "0", "1280x1024x24", "-nolisten",
                             "tcp"], pass_fds=(write_fd,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write_fd)
    with os.fdopen(read_fd) as fh:
        number = fh.readline().strip()  # Xvfb writes its display number once it is ready
    if not number:
        proc.kill()
        pytest.fail("Xvfb did not start")
    monkeypatch.setenv("DISPLAY", f":{number}")
    yield f":{number}"
    proc.terminate()
    proc.wait(timeout=10)


class RecordingWatcher(Watcher):
    """A `Watcher` that also reads back, every step, what sumo-gui holds."""

    def __init__(self, settings: WatchSettings):
        super().__init__(settings)
        self.tracked: list[str] = []
        self.shapes: list[dict[str, np.ndarray]] = []
        self.drawn: list[dict[str, np.ndarray]] = []

    def show(self, sim, controller, ego_xy_m):
        super().show(sim, controller, ego_xy_m)
        self.tracked.append(sim.gui_tracked_vehicle())
        paths = controller.plan_paths()
        self.drawn.append(paths)
        self.shapes.append({name: sim.path_shape(name) for name in paths})


@pytest.mark.sumo
def test_a_watched_run_follows_the_ego_draws_moving_paths_and_saves_screenshots(virtual_display, tmp_path):
    from predcomp.control.settings import resolve
    from predcomp.sim.cosim import run_scenario

    scenario = load_scenario(short_curve(tmp_path, 3.0))
    shots = tmp_path / "shots"
    speed = 3.0
    watcher = RecordingWatcher(WatchSettings(speed=speed, screenshot_dir=shots, screenshot_period_s=1.0))
    # the oracle feedforward: a compensated stack without a model file
    result = run_scenario(scenario, "mpc+oracle", watch=watcher)
    horizon = resolve(scenario.settings, "mpc+oracle", scenario.mpc, scenario.compensator,
                      scenario.explicit)[0].horizon_steps
    horizon_m = horizon * scenario.control_period_s * 30.0
    try:
        assert result.outcome.status == "completed", result.outcome.reason
        steps = len(result.trace)
        assert watcher.frames == steps == 60
        # the view follows the ego, and the ego and its whole predicted path are inside it
        assert set(watcher.tracked) == {"ego"}
        assert watcher.frames_in_view == steps, watcher.out_of_view_s
        # every path exists in SUMO with the shape the controller gave, and it moves
        names = {"reference", "prediction", "compensated"}
        assert all(set(d) == names for d in watcher.drawn)
        for name in names:
            for drawn, held in zip(watcher.drawn, watcher.shapes):
                np.testing.assert_allclose(held[name], drawn[name], atol=1e-3)
            moved_m = np.linalg.norm(watcher.shapes[-1][name][0] - watcher.shapes[0][name][0])
            assert 75.0 < moved_m < 95.0  # 3 s at 30 m/s, less one step
            # the horizon in force (the settings file's): its steps of 50 ms at about 30 m/s
            length_m = np.linalg.norm(np.diff(watcher.shapes[-1][name], axis=0), axis=1).sum()
            assert 0.8 * horizon_m < length_m < 1.2 * horizon_m
        # a screenshot per simulated second from 1 s on, written by sumo-gui as PNG
        assert len(watcher.screenshots) == 2
        for path in watcher.screenshots:
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        # paced: 3 s at 3x real time is not faster than 1 s of wall time
        assert watcher.sim_s == pytest.approx(3.0, abs=0.06)
        assert watcher.wall_s >= watcher.sim_s / speed - 0.05
        # the window stays open after the run until the user closes it
        assert result.window is not None
        time.sleep(0.5)
        assert result.window.poll() is None
    finally:
        if result.window is not None:
            result.window.kill()
            result.window.wait()
