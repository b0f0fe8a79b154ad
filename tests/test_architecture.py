"""Executable architecture rules (architecture.md section 2) and the lint gates."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_INNER_LAYERS = ["asyncio", "serial", "pymavlink", "pydantic", "structlog", "smbus2"]


@pytest.mark.parametrize("package", ["quadlocd.core", "quadlocd.estimation"])
def test_inner_layers_load_no_io_or_framework_modules(package):
    code = (
        "import sys, pkgutil, importlib\n"
        f"import {package} as p\n"
        "for m in pkgutil.walk_packages(p.__path__, p.__name__ + '.'):\n"
        "    importlib.import_module(m.name)\n"
        f"bad = [m for m in {FORBIDDEN_IN_INNER_LAYERS!r} if m in sys.modules]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "", f"{package} loaded {out.stdout.strip()}"


SANS_IO_MODULES = ["quadlocd.protocols.mavlink_wire", "quadlocd.protocols.fc_session"]
"""The MAVLink framing and the flight-controller session: driven by the live link and by replay alike."""


@pytest.mark.parametrize("module", SANS_IO_MODULES)
def test_sans_io_modules_load_no_io_and_read_no_clock(module):
    forbidden = [m for m in FORBIDDEN_IN_INNER_LAYERS if m != "pymavlink"] + ["socket"]
    code = f"import sys, {module}\nprint(','.join(m for m in {forbidden!r} if m in sys.modules))\n"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert out.stdout.strip() == "", f"{module} loaded {out.stdout.strip()}"
    text = (ROOT / (module.replace(".", "/") + ".py")).read_text(encoding="utf-8")
    assert "import time" not in text and "quadlocd.io" not in text, f"{module} reads a clock"


def test_estimation_and_protocols_do_not_import_each_other():
    for src, other in (("estimation", "protocols"), ("protocols", "estimation")):
        for path in (ROOT / "quadlocd" / src).rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            assert f"quadlocd.{other}" not in text, f"{path} imports quadlocd.{other}"


def test_only_cli_calls_asyncio_run():
    for path in (ROOT / "quadlocd").rglob("*.py"):
        if path.name != "cli.py":
            assert "asyncio.run(" not in path.read_text(encoding="utf-8"), path


def test_ruff_clean():
    out = subprocess.run(
        [sys.executable, "-m", "ruff", "check", "quadlocd", "tests", "bench"],
        capture_output=True, text=True, cwd=ROOT, check=False,
    )
    assert out.returncode == 0, out.stdout + out.stderr


def test_mypy_clean():
    out = subprocess.run([sys.executable, "-m", "mypy"], capture_output=True, text=True, cwd=ROOT, check=False)
    assert out.returncode == 0, out.stdout + out.stderr
