"""Flights against a real ArduCopter SITL (sitl/README.md): set ARDUPILOT_SITL to the binary.

Each test starts the binary itself (``-w``, the three parameter files, in a temporary directory,
loopback TCP ports 5760/5762/5763), runs ``sitl/run_sitl.py``'s ``main`` in this process, and
stops SITL by its PID. About 1-2 min of real time each. Without ARDUPILOT_SITL they skip.

Optional: ARDUPILOT_COPTER_PARM, SITL's copter defaults (default: the ``Tools/autotest/
default_params/copter.parm`` of the ArduPilot tree the binary was built in, ``build/sitl/bin/``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
SITL_DIR = ROOT / "sitl"
BINARY = os.environ.get("ARDUPILOT_SITL", "")
HOME = "-35.363261,149.165230,584,353"
SITL_PORTS = (5760, 5762, 5763)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not BINARY, reason="ARDUPILOT_SITL is not set (the path of an ArduCopter SITL binary, "
                                          "e.g. ardupilot/build/sitl/bin/arducopter)"),
]


def _run_sitl() -> Any:
    if str(SITL_DIR) not in sys.path:
        sys.path.insert(0, str(SITL_DIR))
    spec = importlib.util.spec_from_file_location("run_sitl", SITL_DIR / "run_sitl.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["run_sitl"] = module
    spec.loader.exec_module(module)
    return module


def _copter_parm(binary: Path) -> Path:
    given = os.environ.get("ARDUPILOT_COPTER_PARM")
    parm = Path(given) if given else binary.resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    if not parm.is_file():
        pytest.skip(f"no SITL copter defaults at {parm} (set ARDUPILOT_COPTER_PARM)")
    return parm


def _port_in_use(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def sitl(tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """A fresh ArduCopter SITL (wiped EEPROM) waiting on 127.0.0.1:5760; stopped by its PID afterwards."""
    binary = Path(BINARY)
    if not os.access(binary, os.X_OK):
        pytest.fail(f"ARDUPILOT_SITL={BINARY} is not an executable")
    busy = [p for p in SITL_PORTS if _port_in_use(p)]
    if busy:
        pytest.fail(f"127.0.0.1 ports {busy} are taken: another SITL is running")
    defaults = ",".join(str(p) for p in (_copter_parm(binary), ROOT / "configs/ardupilot-externalnav.parm",
                                         SITL_DIR / "sitl.parm"))
    cwd = tmp_path / "sitl"
    cwd.mkdir()
    with (cwd / "sitl.out").open("wb") as out:
        proc = subprocess.Popen([str(binary), "-w", "--model", "quad", "--speedup", "1", "--defaults", defaults,
                                 "--home", HOME], cwd=cwd, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)


def _fly(tmp_path: Path, *options: str) -> tuple[int, dict[str, Any], Path]:
    rs = _run_sitl()
    workdir = tmp_path / "wd"
    summary = tmp_path / "summary.json"
    code = rs.main(["--workdir", str(workdir), "--json", str(summary), "--samples", str(tmp_path / "samples.csv"),
                    *options])
    doc = json.loads(summary.read_text(encoding="utf-8")) if summary.exists() else {}
    return code, doc, workdir


def _assert_flown(code: int, doc: dict[str, Any], workdir: Path) -> None:
    assert code == 0, doc.get("problems")
    safety = doc["safety"]
    assert safety["corners_within"] == safety["corners_planned"] == 4
    assert not safety["confident_while_wrong"]
    assert safety["max_path_deviation_m"] < 0.5
    assert doc["fc_vs_truth"]["square"]["h_max"] < 0.5
    assert any((workdir / "recordings").glob("*.tlog")), "no daemon recording"


def test_plain_square(sitl: subprocess.Popen[bytes], tmp_path: Path) -> None:
    code, doc, workdir = _fly(tmp_path)
    _assert_flown(code, doc, workdir)
    assert sitl.poll() is None


def test_square_after_a_reboot_on_the_ground(sitl: subprocess.Popen[bytes], tmp_path: Path) -> None:
    code, doc, workdir = _fly(tmp_path, "--reboot-first")
    _assert_flown(code, doc, workdir)
    assert doc["reboot_recovery_s"] <= 30.0
    assert sitl.poll() is None  # SITL re-executes itself in the same process


OUTAGE = ("--square", "6", "--speed", "1.5", "--outage-leg", "3", "--outage-s", "12")
"""Issue #14's acceptance flight: a GUIDED 6 m square at 1.5 m/s, the beacons silent for 12 s from 1 s into leg 3."""


@pytest.mark.parametrize("case", [
    ("--ekf-sources", "full"),
    ("--ekf-sources", "position-only"),
    ("--ekf-sources", "full", "--flow", "sim", "--wind", "0.2", "--flow-fail", "stuck", "--flow-fail-at", "2"),
], ids=["flow-off-full", "flow-off-position-only", "flow-stuck"])
def test_an_outage_is_no_flyaway(sitl: subprocess.Popen[bytes], tmp_path: Path, case: tuple[str, ...]) -> None:
    _, doc, _ = _fly(tmp_path, *OUTAGE, *case)
    safety = doc["safety"]
    assert safety["max_path_deviation_m"] <= 2.0, safety
    assert safety["p99_true_speed_mps"] <= 2.5, safety
    assert not safety["confident_while_wrong"], safety
    assert safety["ekf_h_rms_beacons_m"] <= 0.3, safety


def test_an_outage_with_the_flow_in_a_draft(sitl: subprocess.Popen[bytes], tmp_path: Path) -> None:
    _, doc, _ = _fly(tmp_path, *OUTAGE, "--ekf-sources", "full", "--flow", "sim", "--wind", "0.2")
    safety = doc["safety"]
    assert safety["ekf_h_max_outage_m"] <= 1.0, safety
    assert not safety["confident_while_wrong"], safety
    assert safety["corners_within"] == safety["corners_planned"], safety
    assert safety["ekf_h_rms_beacons_m"] <= 0.1, safety
