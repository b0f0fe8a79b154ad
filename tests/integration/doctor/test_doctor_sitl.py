"""``quadlocd doctor`` against ArduCopter SITL: runs only where ARDUPILOT_SITL names the arducopter binary.

SITL starts in a temporary directory on a free instance (ports 5760 + 10 I ...), with the shipped
.parm files as defaults; a socket holds SERIAL0 (SITL waits for it), the doctor uses SERIAL2.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from quadlocd import cli

SITL = os.environ.get("ARDUPILOT_SITL", "")
ROOT = Path(__file__).resolve().parents[3]
pytestmark = pytest.mark.skipif(not (SITL and Path(SITL).is_file()), reason="ARDUPILOT_SITL is not set")


def _free_instance() -> int:
    for instance in range(2, 10):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", 5760 + 10 * instance)) != 0:
                return instance
    pytest.skip("no free SITL instance")


def _hold(port: int, stop: threading.Event) -> None:
    """Keep SERIAL0 connected (and reconnect after a reboot)."""
    while not stop.is_set():
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1) as s:
            s.settimeout(0.5)
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    if not s.recv(65536):
                        break
        stop.wait(0.2)


def _doctor(config: Path, *extra: str) -> tuple[int, dict]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["doctor", "--config", str(config), "--duration", "3", "--fc-serial", "2", "--json", *extra])
    return code, {c["check"]: c for c in json.loads(out.getvalue())["checks"]}


def _serial1(base: int):
    conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{base + 2}", source_system=255)
    conn.wait_heartbeat(timeout=20)
    return conn


@pytest.mark.slow
def test_doctor_flags_fixes_and_after_a_reboot_passes_on_sitl(tmp_path):
    instance = _free_instance()
    base = 5760 + 10 * instance
    shutil.copy(Path(SITL).parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm", tmp_path)
    defaults = f"copter.parm,{ROOT / 'configs/ardupilot-externalnav.parm'},{ROOT / 'sitl/sitl.parm'}"
    sitl = subprocess.Popen([SITL, f"-I{instance}", "-w", "--model", "quad", "--speedup", "1", "--defaults", defaults,
                             "--home", "-35.363261,149.165230,584,353"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stop = threading.Event()
    holder = threading.Thread(target=_hold, args=(base, stop), daemon=True)
    try:
        time.sleep(1.0)
        holder.start()
        config = tmp_path / "sitl.toml"
        config.write_text(f'[origin]\nlat_deg = -35.363261\nlon_deg = 149.16523\nalt_m = 584.0\n'
                          f'[mavlink]\nurl = "tcp:127.0.0.1:{base + 3}"\n', encoding="utf-8")
        gcs = _serial1(base)
        for name, value in (("VISO_TYPE", 0), ("EK3_SRC1_POSXY", 3), ("GPS1_TYPE", 1)):
            gcs.mav.param_set_send(1, 1, name.encode(), value, 0)
            assert gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=5) is not None
        code, got = _doctor(config)
        assert code == 1
        assert {got[f"param {n}"]["status"] for n in ("VISO_TYPE", "EK3_SRC1_POSXY", "GPS1_TYPE")} == {"FAIL"}
        assert _doctor(config, "--fix")[1]["param VISO_TYPE"]["set_param"]["reboot_required"]
        gcs.mav.command_long_send(1, 1, 246, 0, 1, 0, 0, 0, 0, 0, 0)  # MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
        gcs.close()
        time.sleep(8.0)
        code, got = _doctor(config)
        assert code == 0, {k: v for k, v in got.items() if v["status"] == "FAIL"}
        assert got["param VISO_TYPE"]["status"] == "ok" and got["stream RAW_IMU"]["status"] == "ok"
    finally:
        stop.set()
        sitl.terminate()
        sitl.wait(10)
