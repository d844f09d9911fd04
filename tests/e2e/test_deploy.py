"""Deployment on a companion computer (issue #12): tcpin server mode, --master, one default port for
`run` and `sitl`, the example config, the systemd unit, the container recipe, the [all] extra and the
state directory."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
from conftest import HOST, MAV_AHRS, Gcs, ServiceProcess, free_port, free_udp_port
from peers import Autopilot
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import ServiceConfig, load_config, parse_connection, state_dir

ROOT = Path(__file__).resolve().parents[2]
QUIET = ("--set", "faults.db=none", "--set", "params_file=none", "--set", "selftest.enabled=false")


class TcpAutopilot(Autopilot):
    """The paced autopilot of tests/peers.py, over a TCP connection to the service (which listens)."""

    def __init__(self, port: int) -> None:
        super().__init__(port, rate_hz=100.0)
        deadline = time.monotonic() + 30.0
        while True:
            try:
                self.tcp = socket.create_connection((HOST, port), timeout=2.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[Any] = []
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def send(self, msg: Any) -> None:
        self.tcp.sendall(msg.pack(self.mav))
        self.sent += 1

    def _read(self) -> None:
        while True:
            try:
                data = self.tcp.recv(65536)
            except OSError:
                return
            if not data:
                return
            self.received.extend(self.parser.parse_buffer(data) or [])

    def stop(self) -> None:
        super().stop()
        self.tcp.close()


def test_tcpin_the_autopilot_connects_to_us(start_service: Any) -> None:
    """GIVEN `run --input tcpin:` WHEN an autopilot connects and streams THEN our attitude reaches the
    ground station, and our stream requests go back to the autopilot over its TCP connection."""
    port, gcs = free_port(), Gcs(free_udp_port())
    svc: ServiceProcess = start_service(
        "--input", f"tcpin:{HOST}:{port}", "--out", f"udpout:{HOST}:{gcs.port}", *QUIET
    )
    svc.wait_up()
    ap = TcpAutopilot(port)
    ap.start()
    try:
        got = gcs.pump(30.0, lambda m: len(gcs.of("ATTITUDE_QUATERNION")) >= 20)
        assert got, svc.log_text()[-3000:]
        q = gcs.of("ATTITUDE_QUATERNION")[-1]
        assert (q.get_srcSystem(), q.get_srcComponent()) == (1, 200)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not any(m.get_type() == "COMMAND_LONG" for m in ap.received):
            time.sleep(0.1)
        cmds = [m for m in ap.received if m.get_type() == "COMMAND_LONG"]
        assert cmds and cmds[0].command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
        assert (cmds[0].target_system, cmds[0].target_component) == (1, 1)
        assert f"tcpin:{HOST}:{port}: ('{HOST}'" in svc.log_text()  # the peer's connection is logged
    finally:
        ap.stop()
        gcs.close()
    assert svc.stop() == 0
    assert svc.final_counters()["ingest"]["imu"] >= 20  # at least one per quaternion received


def test_tcpin_port_in_use_is_one_line() -> None:
    with socket.socket() as busy:
        busy.bind((HOST, 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(
            [MAV_AHRS, "run", "--input", f"tcpin:{HOST}:{port}", *QUIET],
            capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"mav-ahrs: cannot start: tcpin:{HOST}:{port}: port {port} is already in use"), (
        last
    )


def test_master_is_an_alias_of_input() -> None:
    proc = subprocess.run(
        [MAV_AHRS, "run", "--master", "udpin:127.0.0.1:14600", "--print-config"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert 'input = "udpin:127.0.0.1:14600"' in proc.stdout


def test_sitl_sends_where_run_listens() -> None:
    from sitl.cli import DEFAULT_UDP_PORT

    assert parse_connection(ServiceConfig().input).port == DEFAULT_UDP_PORT == 14551
    assert ServiceConfig().outputs == ("udpout:127.0.0.1:14550",)  # ground stations listen on 14550
    assert "14551" in subprocess.run(
        [MAV_AHRS, "sitl", "--help"], capture_output=True, text=True, timeout=60
    ).stdout.replace("\n", " ")


def test_example_config_loads_and_says_what_it_sets() -> None:
    path = ROOT / "examples" / "mav-ahrs.toml"
    cfg = load_config(str(path))  # unknown keys or bad values would raise
    raw = tomllib.loads(path.read_text())
    assert cfg.input == raw["input"] == "udpin:0.0.0.0:14551"
    assert cfg.streams.request is True and cfg.streams.imu_hz == raw["streams"]["imu_hz"]
    assert cfg.ingest.imu_message == "RAW_IMU" and cfg.rates.attitude_hz == 50.0
    # Commented: at least as many comment lines as keys, and every section explained.
    lines = path.read_text().splitlines()
    assert sum(ln.lstrip().startswith("#") for ln in lines) > len([ln for ln in lines if "=" in ln])
    proc = subprocess.run(
        [MAV_AHRS, "run", "--config", str(path), "--print-config"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and "[streams]" in proc.stdout, proc.stderr


def test_state_defaults_follow_the_state_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "x"))
    assert state_dir() == str(tmp_path / "x" / "mav-ahrs")
    cfg = ServiceConfig()
    assert cfg.faults.db == str(tmp_path / "x" / "mav-ahrs" / "faults.sqlite")
    assert cfg.params_file == str(tmp_path / "x" / "mav-ahrs" / "params.json")
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "systemd"))  # systemd's StateDirectory= wins
    assert ServiceConfig().faults.db == str(tmp_path / "systemd" / "faults.sqlite")
    # "none" still means none, and survives --print-config -> --config.
    cfg = load_config(None, ["faults.db=none", "params_file=none"])
    from mav_ahrs.config import config_to_toml

    again = tmp_path / "again.toml"
    again.write_text(config_to_toml(cfg))
    back = load_config(str(again))
    assert back.faults.db is None and back.params_file is None


def test_service_writes_its_fault_log_in_the_state_directory(tmp_path: Path, start_service: Any) -> None:
    """Run from a working directory: nothing is written there; the fault log is in the state directory."""
    state = Path(os.environ["XDG_STATE_HOME"]) / "mav-ahrs"  # this test's own (tests/conftest.py)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    port = free_udp_port()
    here = os.getcwd()
    os.chdir(cwd)
    try:
        svc = start_service("--input", f"udpin:{HOST}:{port}", "--out", f"udpout:{HOST}:{free_udp_port()}")
    finally:
        os.chdir(here)
    svc.wait_up()
    time.sleep(0.5)
    assert svc.stop() == 0
    assert (state / "faults.sqlite").exists(), sorted(p.name for p in state.parent.rglob("*"))
    assert list(cwd.iterdir()) == []
    rows = subprocess.run(
        [MAV_AHRS, "faults", "--json"], capture_output=True, text=True, timeout=60, cwd=cwd
    )  # `faults` reads the same default
    assert rows.returncode == 0, rows.stderr
    assert isinstance(json.loads(rows.stdout), list)


def test_systemd_unit_verifies(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze not available")
    unit = (ROOT / "deploy" / "mav-ahrs.service").read_text()
    assert "ExecStart=/opt/mav-ahrs/bin/mav-ahrs run --config /etc/mav-ahrs/mav-ahrs.toml" in unit
    assert "StateDirectory=mav-ahrs" in unit and "RestartPreventExitStatus=2" in unit
    # verify checks that ExecStart exists: point it at this venv's mav-ahrs, and at a user that exists.
    local = unit.replace("/opt/mav-ahrs/bin/mav-ahrs", MAV_AHRS).replace("User=mav-ahrs", "User=root")
    (tmp_path / "mav-ahrs.service").write_text(local)
    proc = subprocess.run(
        [analyze, "verify", str(tmp_path / "mav-ahrs.service")], capture_output=True, text=True, timeout=60
    )
    complaints = [ln for ln in proc.stderr.splitlines() if "mav-ahrs.service" in ln]
    assert proc.returncode == 0 and not complaints, proc.stderr


def test_container_recipe_and_all_extra_fit_the_package() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    extras = project["optional-dependencies"]
    everything = {d for name, deps in extras.items() if name != "all" for d in deps}
    user = set(extras["all"])
    assert user <= everything  # the same pins as the extras they gather
    for name in ("mqtt", "serial", "plot", "replay", "live"):
        assert set(extras[name]) <= user, name
    assert "pytest>=8" not in user and "mavsdk>=4.0" not in user
    recipe = (ROOT / "deploy" / "Dockerfile").read_text()
    for line in recipe.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), src
    assert 'pip install --no-cache-dir ".[all]"' in recipe
    assert "ENV STATE_DIRECTORY=/var/lib/mav-ahrs" in recipe and "VOLUME /var/lib/mav-ahrs" in recipe


# --------------------------------------------------------------------------------------------------
# The container recipe without a container engine: what can be checked without building.


def _dockerfile() -> list[tuple[str, str]]:
    """deploy/Dockerfile as (INSTRUCTION, arguments), continuation lines joined, comments dropped."""
    out: list[tuple[str, str]] = []
    pending = ""
    for raw in (ROOT / "deploy" / "Dockerfile").read_text().splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        pending += (" " if pending else "") + line.rstrip("\\").strip()
        if line.endswith("\\"):
            continue
        word, _, rest = pending.partition(" ")
        out.append((word.upper(), rest.strip()))
        pending = ""
    return out


def test_container_recipe_refers_to_what_exists() -> None:
    """Every file the recipe copies, the extras it installs, its Python, its entry point (a real
    subcommand whose options, with the config it copies, parse), its port and its state directory."""
    steps = _dockerfile()
    kinds = [k for k, _ in steps]
    assert kinds[0] == "FROM" and kinds.count("ENTRYPOINT") == 1
    # the base image's Python satisfies requires-python
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    base = steps[0][1]
    assert base.startswith("python:"), base
    py = tuple(int(x) for x in base.split(":", 1)[1].split("-", 1)[0].split("."))
    need = tuple(int(x) for x in project["requires-python"].removeprefix(">=").split("."))
    assert py >= need, (base, project["requires-python"])
    # every COPY source exists; the config lands where the entry point reads it
    copied: dict[str, str] = {}
    for kind, args in steps:
        if kind == "COPY":
            *srcs, dest = args.split()
            for src in srcs:
                assert (ROOT / src).exists(), src
                copied[dest.rstrip("/") if not dest.endswith("/") else dest + Path(src).name] = src
    # the extras of every `pip install ".[...]"` are extras of the package
    installs = [a for k, a in steps if k == "RUN" and "pip install" in a]
    assert installs
    extras = set(project["optional-dependencies"])
    for args in installs:
        for group in args.split('".[')[1:]:
            wanted = group.split("]", 1)[0].split(",")
            assert set(wanted) <= extras, (wanted, sorted(extras))
    # the entry point: `mav-ahrs run --config FILE`, a real subcommand, FILE copied into the image
    entry = json.loads(dict(steps)["ENTRYPOINT"])
    assert entry[:2] == ["mav-ahrs", "run"] and "--config" in entry, entry
    assert entry[0] in project["scripts"]  # the console script the install puts on PATH
    config_in_image = entry[entry.index("--config") + 1]
    assert copied.get(config_in_image) == "examples/mav-ahrs.toml", copied
    local = [MAV_AHRS, *entry[1:]]
    local[local.index(config_in_image)] = str(ROOT / "examples" / "mav-ahrs.toml")
    usage = ["--input", "/dev/ttyAMA0,921600", "--out", "udpout:192.168.1.10:14550"]  # the header's example
    proc = subprocess.run(
        [*local, *usage, "--print-config"],
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )
    assert proc.returncode == 0, proc.stderr
    assert 'input = "/dev/ttyAMA0,921600"' in proc.stdout and "udpout:192.168.1.10:14550" in proc.stdout
    # the port it exposes is the one the copied config listens on
    exposed = [a for k, a in steps if k == "EXPOSE"]
    listen = parse_connection(load_config(str(ROOT / "examples" / "mav-ahrs.toml")).input)
    assert exposed == [f"{listen.port}/udp"], (exposed, listen)
    # state: the directory it creates, owns, declares a volume and names in STATE_DIRECTORY is one
    env = dict(a.split("=", 1) for k, a in steps if k == "ENV")
    state = env["STATE_DIRECTORY"]
    assert dict(steps)["VOLUME"] == state and dict(steps)["WORKDIR"] == state  # the last WORKDIR
    assert any(k == "RUN" and f"mkdir -p {state}" in a and f"chown mav-ahrs {state}" in a for k, a in steps)
    user = [a for k, a in steps if k == "USER"]
    assert user == ["mav-ahrs"] and any("useradd" in a and "mav-ahrs" in a for k, a in steps if k == "RUN")


def _container_engine() -> str | None:
    """A docker or podman that answers (a CLI without its daemon does not)."""
    for name in ("docker", "podman"):
        exe = shutil.which(name)
        if exe is None:
            continue
        try:
            ok = subprocess.run([exe, "info"], capture_output=True, timeout=20).returncode == 0
        except (OSError, subprocess.TimeoutExpired):
            ok = False
        if ok:
            return exe
    return None


@pytest.mark.timeout(1800)
def test_container_builds_and_runs_the_service() -> None:
    """A real build where a container engine runs (it installs from PyPI: minutes, and the network)."""
    engine = _container_engine()
    if engine is None:
        pytest.skip("no docker or podman daemon answers here: the recipe is checked without a build above")
    tag = f"mav-ahrs-test:{os.getpid()}"
    build = subprocess.run(
        [engine, "build", "-f", "deploy/Dockerfile", "-t", tag, "."],
        cwd=ROOT, capture_output=True, text=True, timeout=1700,
    )  # fmt: skip
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    try:
        proc = subprocess.run(
            [engine, "run", "--rm", tag, "--print-config"], capture_output=True, text=True, timeout=120
        )
        assert proc.returncode == 0, proc.stderr
        assert 'input = "udpin:0.0.0.0:14551"' in proc.stdout and "/var/lib/mav-ahrs" in proc.stdout
    finally:
        subprocess.run([engine, "rmi", "-f", tag], capture_output=True, timeout=120)
