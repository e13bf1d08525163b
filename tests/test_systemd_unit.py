"""The shipped unit file: what the daemon relies on, and systemd's own checks when systemd-analyze exists.

The structural checks run everywhere. ``systemd-analyze verify`` and
``systemd-analyze security --offline=true`` run only where the tool is
installed (Debian: the ``systemd`` package); elsewhere those tests skip and
say why. Nothing in the test install depends on systemd.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bioai2d.config import RuntimeOptions
from bioai2d_plugins.websocket import WebsocketSink

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "systemd" / "bioai2d.service"
ENV_EXAMPLE = REPO / "systemd" / "bioai2d.env.example"
MAX_EXPOSURE = 3.0

ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None, reason="systemd-analyze is not installed (Debian/Ubuntu: apt-get install systemd)"
)


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value (unit files repeat keys), comments and blanks dropped."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = out.setdefault(line[1:-1], {})
            continue
        assert section is not None and "=" in line, f"not a unit file line: {raw!r}"
        k, v = line.split("=", 1)
        section.setdefault(k.strip(), []).append(v.strip())
    return out


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text())


def one(unit, key: str, section: str = "Service") -> str:
    values = unit[section].get(key, [])
    assert len(values) == 1, f"{key}= should be set once in [{section}], got {values}"
    return values[0]


def test_unit_is_a_notify_service_that_restarts_on_failure(unit):
    assert one(unit, "Type") == "notify"
    assert one(unit, "NotifyAccess") == "main"
    assert one(unit, "Restart") == "on-failure"
    assert int(one(unit, "WatchdogSec")) > 0
    assert "kill -HUP $MAINPID" in one(unit, "ExecReload")
    exec_start = one(unit, "ExecStart").split()
    assert exec_start[1] == "run" and exec_start[2].startswith("/etc/bioai2d/")
    assert one(unit, "ConfigurationDirectory") == "bioai2d"
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]


def test_stop_timeout_leaves_room_for_the_graceful_stop(unit):
    # SIGTERM drains the graph (drain_timeout) then closes websocket clients
    # (close_timeout); systemd must not SIGKILL before both could run out.
    graceful = RuntimeOptions().drain_timeout + WebsocketSink.Params().close_timeout
    assert float(one(unit, "TimeoutStopSec")) > graceful + 2


def test_serial_access_without_giving_up_the_sandbox(unit):
    svc = unit["Service"]
    assert "dialout" in one(unit, "SupplementaryGroups").split()
    assert one(unit, "DevicePolicy") == "closed"
    allowed = {v.split()[0] for v in svc["DeviceAllow"]}
    assert {"char-ttyUSB", "char-ttyACM"} <= allowed
    assert "PrivateDevices" not in svc or svc["PrivateDevices"] == ["no"]  # it would hide /dev/ttyUSB*
    families = " ".join(svc["RestrictAddressFamilies"]).split()
    assert "AF_UNIX" in families  # the notify socket and journald
    assert {"AF_INET", "AF_INET6"} <= set(families)  # websocket / metrics listeners
    assert one(unit, "ProtectSystem") == "strict" and one(unit, "NoNewPrivileges") == "yes"


def test_env_example_is_key_value_lines():
    for n, line in enumerate(ENV_EXAMPLE.read_text().splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            assert re.fullmatch(r"[A-Z_][A-Z0-9_]*=.*", s), f"{ENV_EXAMPLE}:{n}: {line!r}"


def _unit_with_real_binary(tmp_path: Path) -> Path:
    """The unit, with ExecStart pointing at this checkout's installed ``bioai2d``.

    ``verify`` checks that ExecStart's program exists; the shipped path
    (/usr/local/bin/bioai2d) exists only once installed as the README says.
    """
    exe = Path(sys.executable).with_name("bioai2d")
    if not exe.exists():
        exe = Path(shutil.which("bioai2d") or sys.executable)
    text = re.sub(r"^ExecStart=\S+", f"ExecStart={exe}", UNIT.read_text(), flags=re.M)
    out = tmp_path / "bioai2d.service"
    out.write_text(text)
    return out


@needs_analyze
def test_systemd_analyze_verify_reports_nothing(tmp_path):
    unit_path = _unit_with_real_binary(tmp_path)
    r = subprocess.run([ANALYZE, "verify", str(unit_path)], capture_output=True, text=True, timeout=60)
    print(f"\nsystemd-analyze verify: rc={r.returncode} output={(r.stdout + r.stderr).strip()!r}")
    assert r.returncode == 0 and (r.stdout + r.stderr).strip() == "", r.stdout + r.stderr


@needs_analyze
def test_systemd_analyze_security_exposure_is_at_most_3(tmp_path):
    r = subprocess.run([ANALYZE, "security", "--offline=true", str(UNIT)],
                       capture_output=True, text=True, timeout=60)
    if "--offline" in r.stderr and "unrecognized" in r.stderr:
        pytest.skip(f"this systemd-analyze has no --offline (needs systemd >= 250): {r.stderr.strip()}")
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout)
    assert m, r.stdout + r.stderr
    exposure = float(m.group(1))
    print(f"\nsystemd-analyze security --offline=true: exposure {exposure}")
    assert exposure <= MAX_EXPOSURE, r.stdout
