"""``quadlocd run`` as systemd runs it: a separate process, stopped by SIGTERM in the middle of a flight."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
import time
from pathlib import Path

import pytest

from quadlocd.config import dump_toml
from quadlocd.protocols.tlog import TlogReader
from quadlocd.sim.harness import Harness
from quadlocd.sim.scenario import Scenario
from quadlocd.sim.simulate import Flight
from tests.integration.devices.waiting import wait_until

from .conftest import recordings

FEEDING = 120
"""VISION_POSITION_ESTIMATEs the FC has received when the daemon is stopped: 4 s of the 30 Hz stream (> 90 asked)."""


def test_sigterm_mid_flight_shuts_down_cleanly_within_a_second(tmp_path: Path, demo_scenario: Scenario,
                                                               demo_flight: Flight) -> None:
    h = Harness(demo_scenario, 2, tmp_path, speedup=1.0, duration_s=60.0, flow=False, flight=demo_flight,
                wall_clock=True)
    cfg = h.config()
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={"format": "json"})})
    config_file = tmp_path / "daemon.toml"
    config_file.write_text(dump_toml(cfg), encoding="utf-8")

    async def main() -> tuple[int, float, float, bytes]:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "quadlocd", "run", "--config", str(config_file),
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE)
        try:
            assert proc.stderr is not None
            head = b""
            while b'"starting"' not in head:  # logged once the recording is open, just before the link opens
                line = await asyncio.wait_for(proc.stderr.readline(), 30.0)
                assert line, head
                head += line
            await asyncio.sleep(0.5)
            flight = asyncio.get_running_loop().create_task(h.run())
            # aligned and feeding the FC (from ~2.5 s into the flight; a fixed 12 s wait before)
            await wait_until(lambda: h.fc_log is not None and len(h.fc_log.vision) >= FEEDING, timeout=30.0,
                             what=f"{FEEDING} estimates at the FC")
            proc.send_signal(signal.SIGTERM)
            t_term = time.time()
            started = time.monotonic()
            err = head + await asyncio.wait_for(proc.stderr.read(), 10.0)
            rc = await asyncio.wait_for(proc.wait(), 10.0)
            took = time.monotonic() - started
            flight.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await flight
        finally:
            if proc.returncode is None:  # a failed assertion must not leave a daemon behind
                proc.kill()
                await proc.wait()
        return rc, took, t_term, err

    rc, took, t_term, err = asyncio.run(main())
    events = [json.loads(x)["event"] for x in err.decode().splitlines() if x.startswith("{")]
    assert rc == 0, err.decode()[-2000:]
    assert took < 1.5  # under a second to stop, plus the interpreter's exit
    assert "stopped" in events and "ready" in events
    assert h.fc_log is not None and len(h.fc_log.vision) > 30 * 3  # it was feeding the FC
    files = recordings(tmp_path / "recordings")
    assert len(files) == 1
    reader = TlogReader(files[0])
    records = list(reader)
    assert reader.stats.bad_crc == 0 and reader.stats.truncated == 0
    # everything up to the signal was flushed: the last record is from the last moments
    assert t_term - records[-1].t_usec * 1e-6 < 0.5
    assert sum(1 for r in records if r.msg is not None and r.msg.get_type() == "VISION_POSITION_ESTIMATE") > 90


SIGNING_FLIGHT_S = 10.0
"""Flight seconds of each signing case (2 s of wall time; 20 s before). The estimates start ~2.5 s into the flight,
so a signed link delivers ~230 of them (> 100 asked), an unsigned or wrongly keyed FC has its ~2100 messages
refused by the daemon (> 100), and an unsigned daemon ~460 packets refused by the FC (> 100)."""


@pytest.mark.parametrize("case", ["signed", "fc unsigned", "fc wrong key", "daemon unsigned"])
def test_mavlink2_signing_end_to_end(tmp_path: Path, demo_scenario: Scenario, demo_flight: Flight, case: str) -> None:
    """With a key both ways the FC gets the estimates; any other combination gets nothing through."""
    from .conftest import run_with_daemon

    key = bytes(range(32))
    fc_key = {"signed": key, "fc unsigned": None, "fc wrong key": bytes(32 - i for i in range(32)),
              "daemon unsigned": key}[case]
    h = Harness(demo_scenario, 2, tmp_path, speedup=5.0, duration_s=SIGNING_FLIGHT_S, flow=False,
                flight=demo_flight, signing_key=fc_key)
    cfg = h.config()
    if case == "daemon unsigned":
        cfg = cfg.model_copy(update={"mavlink": cfg.mavlink.model_copy(update={"signing_key_file": ""})})
    else:
        key_file = tmp_path / "daemon.key"
        key_file.write_text(key.hex(), encoding="ascii")
        cfg = cfg.model_copy(update={"mavlink": cfg.mavlink.model_copy(update={"signing_key_file": str(key_file)})})
    daemon, _ = run_with_daemon(h, cfg)
    assert h.fc_log is not None
    link = daemon.link.health.counters
    if case == "signed":
        assert len(h.fc_log.vision) > 100
        assert h.fc_log.refused_unsigned == 0 and link["signature_rejects"] == 0
        assert h.fc_log.origins  # commands and the origin went through signed too
    elif case == "daemon unsigned":
        assert h.fc_log.vision == [] and h.fc_log.refused_unsigned > 100  # the FC refuses all of it
    else:
        assert daemon.stats.vision_sent == 0  # nothing from the FC was accepted: no IMU, no estimate
        assert link["messages"] == 0 and link["bad_data"] > 100
