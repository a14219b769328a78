"""The venv is an ament prefix: `ros2 run`'s lookup finds every executable, data lands in share/."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from blind_planner.scenario.config import Scenario, node_parameter_files  # noqa: I001

EXECUTABLES = ["quadrotor_sim", "observation_gate", "identification", "ssp_planner", "controller", "blind-planner"]


def _ros2_run_lookup(package: str, executable: str) -> Path:
    """What `ros2 run PACKAGE EXECUTABLE` does: ament prefix of the package + lib/PACKAGE/EXECUTABLE."""
    prefix = Path(get_package_prefix(package))
    path = prefix / "lib" / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise FileNotFoundError(f"no executable {executable} in {path.parent}")
    return path


@pytest.mark.parametrize("exe", EXECUTABLES)
def test_ros2_run_finds_every_executable(exe):
    path = _ros2_run_lookup("blind_planner", exe)
    assert Path(get_package_prefix("blind_planner")).resolve() == Path(sys.prefix).resolve()
    assert path.read_text().startswith("#!")


def test_share_directory_has_package_xml_and_config():
    share = Path(get_package_share_directory("blind_planner"))
    assert (share / "package.xml").is_file()
    assert (share / "config" / "case_study.yaml").is_file()
    assert "<name>blind_planner</name>" in (share / "package.xml").read_text()


def test_blind_planner_command_on_venv_path():
    cmd = Path(sys.prefix) / "bin" / "blind-planner"
    assert cmd.exists()
    r = subprocess.run([str(cmd), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "run" in r.stdout


def test_installed_node_starts_and_stops_on_sigint(tmp_path):
    """An installed executable (the observation gate) spins and exits 0 on SIGINT."""
    params = node_parameter_files(Scenario.load("config/case_study.yaml"), tmp_path)
    exe = _ros2_run_lookup("blind_planner", "observation_gate")
    proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params["observation_gate"])],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        time.sleep(3.0)
        assert proc.poll() is None, proc.stdout.read().decode()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
