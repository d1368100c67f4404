"""Live control over OPC UA against the simulated machine (cascade_ilc.machine).

Every server runs in a subprocess on 127.0.0.1 with a free port, is stopped by PID in
teardown, and every wait is bounded in count and time.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("asyncua")

from cascade_ilc.campaign import batch_disturbances
from cascade_ilc.machine import (
    MachineConfig,
    MachineError,
    is_loopback,
    live_controller,
    load_machine_config,
    machine_config,
    make_certificate,
    run_control,
)
from cascade_ilc.scenarios import load_scenario, make_controller
from cascade_ilc.simulation import CascadePlant, Disturbances, simulate
from cascade_ilc.store import LearningStore
from cascade_ilc.supervisor import Supervisor

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
BOUND = 60.0  # seconds: the longest any single wait of this file may take

# settings shared by the tests: a quick heartbeat and quick reconnection
MACHINE = """
[machine]
solution = "solution2"
period = 0.02
deadline = 0.015
heartbeat = { period = 0.05, timeout = 0.5 }
backoff = { first = 0.1, max = 0.5, attempts = 100 }
"""


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scenario(tmp_path: Path, *, base="paper.toml", T=None, extra="", machine=MACHINE) -> Path:
    """A copy of an example with a [machine] table (and a shorter batch)."""
    text = (EXAMPLES / base).read_text(encoding="utf-8")
    if T is not None:
        text = re.sub(r"(?m)^T = \d+", f"T = {T}", text)
        text = text.replace("at = 100", f"at = {T // 2}")
    for f in EXAMPLES.glob("*.csv"):
        (tmp_path / f.name).write_bytes(f.read_bytes())
    path = tmp_path / f"scenario_{len(list(tmp_path.glob('scenario_*')))}.toml"
    path.write_text(text + extra + machine, encoding="utf-8")
    return path


class Proc:
    """A subprocess whose output goes to a file; killed by PID in teardown."""

    def __init__(self, args: list[str], log: Path, path: Path | None = None):
        self.log = log
        self.out = open(log, "w")
        cmd = [sys.executable, "-m", "cascade_ilc.cli", *args]
        env = dict(os.environ)
        if path is not None:  # a folder with the user's plant module
            env["PYTHONPATH"] = os.pathsep.join([str(path), env.get("PYTHONPATH", "")])
        self.p = subprocess.Popen(cmd, stdout=self.out, stderr=subprocess.STDOUT, env=env)

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, pattern: str, timeout: float = BOUND) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if re.search(pattern, self.text()):
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"no {pattern!r} in the output of {self.p.args}:\n{self.text()}")

    def kill(self) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
            self.p.wait(10)

    def stop(self) -> None:
        self.kill()
        self.out.close()


@pytest.fixture
def procs():
    started: list[Proc] = []
    yield started
    for p in started:
        p.stop()


def _machine(procs, tmp_path, scenario: Path, port: int, *args: str) -> Proc:
    n = len(procs)
    p = Proc(
        ["machine-sim", str(scenario), "--endpoint", f"opc.tcp://127.0.0.1:{port}", *args],
        tmp_path / f"machine_{n}.log",
        tmp_path,
    )
    procs.append(p)
    p.wait_for("machine listening")
    return p


def _config(path: Path, port: int) -> tuple:
    sc = load_scenario(path)
    return sc, load_machine_config(path, sc.stages).with_endpoint(f"opc.tcp://127.0.0.1:{port}")


def _disturbances(sc, cycles) -> Disturbances:
    """The machine's noise: cycle c is batch c of a campaign with the scenario's seed."""
    rows = np.stack([batch_disturbances(sc.disturbances, sc.T, sc.seed, c) for c in cycles])
    return Disturbances(list(rows.transpose(1, 0, 2)), batches=len(cycles))


def _learned_cycles(store: Path, name: str) -> list[int]:
    with LearningStore(store, readonly=True) as st:
        return [
            e.detail["cycle"]
            for e in st.events(name, kinds=["timing"])
            if e.detail["status"] == "learned"
        ]


def _history(store: Path, name: str) -> np.ndarray:
    with LearningStore(store, readonly=True) as st:
        return st.history(name).sae


class TestConfig:
    def test_defaults_name_every_node_of_the_simulator(self):
        cfg = machine_config(None, 3)
        # the simulator's namespace is registered first: index 2 (0 and 1 are the server's)
        assert cfg.nodes["y2"] == "ns=2;s=y2" and cfg.nodes["u_index"] == "ns=2;s=u_index"

    @pytest.mark.parametrize(
        ("table", "match"),
        [
            ({"perod": 0.02}, "unknown key machine.perod"),
            ({"period": 0.01, "deadline": 0.02}, "must not exceed machine.period"),
            ({"heartbeat": {"period": 1, "timeout": 0.5}}, "must exceed its period"),
            ({"nodes": {"y5": "ns=2;s=x"}}, "machine.nodes.y5"),
            ({"fallback": "zero"}, "'hold' or 'safe'"),
            ({"safe_u": 50, "u": {"lower": 0, "upper": 10}}, "within the input bounds"),
            ({"security": {"policy": "Basic128"}}, "machine.security.policy"),
            ({"endpoint": "http://x:1"}, "opc.tcp://host:port"),
        ],
    )
    def test_bad_settings_name_the_key(self, table, match):
        with pytest.raises(MachineError, match=match):
            machine_config(table, 2)

    def test_loopback(self):
        assert is_loopback("opc.tcp://127.0.0.1:4840") and is_loopback("opc.tcp://localhost:1")
        assert not is_loopback("opc.tcp://192.0.2.7:4840")

    def test_unencrypted_remote_endpoint_is_refused_before_any_connection(self, tmp_path):
        sc = load_scenario(_scenario(tmp_path, T=20))
        cfg = MachineConfig(stages=2, endpoint="opc.tcp://192.0.2.7:4840", solution="solution2")
        with pytest.raises(MachineError, match=r"refusing an unencrypted connection.*--insecure"):
            run_control(sc, cfg, tmp_path / "s.db", batches=1, log=lambda _: None, timeout=20)

    def test_scenario_files_accept_the_machine_table(self, tmp_path):
        path = _scenario(tmp_path, T=20)
        assert load_scenario(path).T == 20  # the scenario loader accepts [machine]
        assert load_machine_config(path, 2).heartbeat_timeout == 0.5


class TestLockstep:
    def test_paper_ten_cycles_equal_the_library_run(self, procs, tmp_path):
        path = _scenario(tmp_path)
        port = _port()
        _machine(procs, tmp_path, path, port, "--lockstep", "--cycles", "10", "--pause", "0.02")
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        report = run_control(
            sc, cfg, store, batches=10, report=tmp_path / "r.json", log=lambda _: None,
            timeout=BOUND,
        )  # fmt: skip
        assert [c["status"] for c in report.cycles] == ["learned"] * 10
        # `cascade-ilc run` runs Solution 2 of this scenario with simulate (compiled); handed
        # the machine's disturbances it must give the same SAE (50) batch by batch
        ref = simulate(make_controller(sc, "solution2"), sc.plant, _disturbances(sc, range(1, 11)))
        np.testing.assert_allclose(_history(store, "solution2"), ref.sae, rtol=1e-9)
        np.testing.assert_allclose([c["sae"] for c in report.cycles], ref.sae, rtol=1e-9)
        data = json.loads((tmp_path / "r.json").read_text())
        assert len(data["cycles"]) == 10 and (tmp_path / "r.png").stat().st_size > 0

    def test_three_stage_equals_the_library_run(self, procs, tmp_path):
        path = _scenario(tmp_path, base="three_stage.toml")  # T = 200: its CSV has 201 columns
        port = _port()
        _machine(procs, tmp_path, path, port, "--lockstep", "--cycles", "4", "--pause", "0.02")
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        report = run_control(sc, cfg, store, batches=4, log=lambda _: None, timeout=BOUND)
        # the scenario has constraints: `run` simulates its step-by-step controller
        ctrl = make_controller(sc, "solution2")
        ref = simulate(ctrl, CascadePlant(sc.plant), _disturbances(sc, range(1, 5)))
        np.testing.assert_allclose([c["sae"] for c in report.cycles], ref.sae, rtol=1e-9)
        # the store's history is the SAE of the memory, smoothed by the learning filter
        with LearningStore(store, readonly=True) as st:
            np.testing.assert_allclose(st.state("solution2").memory.y, ctrl.memory.y, rtol=1e-9)

    def test_supervisor_acts_as_in_the_library(self, procs, tmp_path):
        # the scenario's [supervisor] watches live control as it watches simulate(): the same
        # actions at the same batches, recorded in the store, and the same SAE afterwards
        table = "[supervisor]\npolicy = 'freeze'\nwindow = 1\nwarn = 1.0001\nact = 1.0002\n"
        path = _scenario(tmp_path, T=30, extra=table)
        port = _port()
        _machine(procs, tmp_path, path, port, "--lockstep", "--cycles", "12", "--pause", "0.02")
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        report = run_control(sc, cfg, store, batches=12, log=lambda _: None, timeout=BOUND)
        assert [c["status"] for c in report.cycles] == ["learned"] * 12
        ref = simulate(
            make_controller(sc, "solution2"), CascadePlant(sc.plant),
            _disturbances(sc, range(1, 13)), supervisor=Supervisor(sc.supervisor),
        )  # fmt: skip
        expected = [(a.kind, a.k) for a in ref.supervisor_actions]
        # with these thresholds and the machine's noise it freezes at batch 10 (measured with
        # simulate); a run with no action would make the comparison below vacuous
        assert [kind for kind, _ in expected] == ["freeze"]
        with LearningStore(store, readonly=True) as st:
            got = [(e.kind, e.k) for e in st.events("solution2", kinds=["warn", "freeze"])]
        assert got == expected
        np.testing.assert_allclose(_history(store, "solution2"), ref.sae, rtol=1e-9)


class TestRealTime:
    def test_twenty_ms_period_misses_counted_and_heartbeat_watchdog(self, procs, tmp_path):
        from asyncua import Client, ua

        path = _scenario(tmp_path, T=30, machine=MACHINE + "safe_u = 1.5\n")
        port = _port()
        _machine(procs, tmp_path, path, port, "--period", "0.02", "--pause", "0.05")
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        report = run_control(sc, cfg, store, cycles=3, log=lambda _: None, timeout=BOUND)
        # the test asserts that misses are counted and reported, not that there are none
        assert len(report.cycles) == 3
        with LearningStore(store, readonly=True) as st:
            timing = st.events("solution2", kinds=["timing"])
            aborted = st.events("solution2", kinds=["aborted"])
            assert st.batches("solution2") == sum(c["status"] == "learned" for c in report.cycles)
        assert len(timing) == len(report.cycles)
        for e, c in zip(timing, report.cycles, strict=True):
            assert e.detail["missing"] == c["missing"] >= 0 and e.detail["late"] >= 0
            assert e.detail["samples"] == c["samples"]
            assert e.detail["misses"] == c["missing"] + c["late"] and e.detail["unit"] == "ms"
            assert e.detail["p50"] == c["latency_ms"]["p50"]  # the dashboard reads these
            if c["status"] == "learned":  # every sample's input was in time
                assert c["missing"] == 0 and c["samples"] == sc.T + 1
                lat = c["latency_ms"]
                assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
        assert len(aborted) == sum(c["status"] == "aborted" for c in report.cycles)

        # the controller is gone: the machine waits. A client that beats until a cycle runs,
        # then falls silent: the machine applies the safe input and faults the cycle.
        async def watch():
            async with Client(f"opc.tcp://127.0.0.1:{port}", timeout=5) as client:
                names = ("heartbeat", "state", "u", "flag", "t_applied")
                node = {n: client.get_node(f"ns=2;s={n}") for n in names}
                for beat in range(500):  # alive until a cycle runs (bounded: 500 x 20 ms)
                    await node["heartbeat"].write_value(ua.Variant(beat, ua.VariantType.Int64))
                    if await node["state"].read_value() == "running":
                        break
                    await asyncio.sleep(0.02)
                for _ in range(300):  # then silent: at most 300 x 20 ms
                    if await node["state"].read_value() == "faulted":
                        return [await node[n].read_value() for n in ("u", "flag", "t_applied")]
                    await asyncio.sleep(0.02)
                return None

        got = asyncio.run(watch())
        assert got is not None, "the machine never faulted the cycle"
        u, flag, t_applied = got
        assert u == 1.5 and flag == 2  # the safe input, flagged FLAG_SAFE
        assert t_applied < sc.T  # ended before the last sample (0.5 s timeout, 0.6 s cycle)


class TestRestarts:
    def test_controller_killed_mid_cycle_resumes_from_the_store(self, procs, tmp_path):
        path = _scenario(tmp_path, T=100)
        port = _port()
        machine = _machine(procs, tmp_path, path, port, "--lockstep", "--pause", "0.05")
        store = tmp_path / "learn.db"
        args = ["control", str(path), "--endpoint", f"opc.tcp://127.0.0.1:{port}",
                "--store", str(store), "--batches", "4"]  # fmt: skip
        first = Proc(args, tmp_path / "control_1.log")
        procs.append(first)
        machine.wait_for(r"cycle 3: running")
        time.sleep(0.1)  # into cycle 3 (about 0.3 s of lockstep samples)
        first.kill()
        assert "cycle 3: batch" not in first.text()
        sc, cfg = _config(path, port)
        lines: list[str] = []
        run_control(sc, cfg, store, batches=4, log=lines.append, timeout=BOUND)
        assert "continues after batch 2" in lines[0]
        learned = _learned_cycles(store, "solution2")
        assert 3 not in learned and len(learned) == 4  # the interrupted cycle is not learned
        # the uninterrupted library run over the same cycles, with the unlearned ones aborted
        cycles = range(1, max(learned) + 1)
        aborts = {c - 1: 50 for c in cycles if c not in learned}
        res = simulate(
            live_controller(sc, "solution2"),
            CascadePlant(sc.plant),
            _disturbances(sc, cycles),
            aborts=aborts,
        )
        np.testing.assert_allclose(_history(store, "solution2"), res.sae[~res.aborted], rtol=1e-9)

    def test_server_killed_mid_cycle_the_controller_reconnects(self, procs, tmp_path):
        path = _scenario(tmp_path, T=100)
        port = _port()
        machine = _machine(procs, tmp_path, path, port, "--lockstep", "--pause", "0.05")
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        lines: list[str] = []
        out: dict = {}

        def control():
            try:
                out["report"] = run_control(
                    sc, cfg, store, batches=3, log=lines.append, timeout=BOUND
                )
            except Exception as exc:  # reported below
                out["error"] = exc

        thread = threading.Thread(target=control)
        thread.start()
        try:
            machine.wait_for(r"cycle 2: running")
            time.sleep(0.1)
            machine.kill()
            _machine(procs, tmp_path, path, port, "--lockstep", "--pause", "0.05")
        finally:
            thread.join(BOUND)
        assert "error" not in out, out.get("error")
        report = out["report"]
        assert report.batches == 3 and report.reconnects >= 1
        with LearningStore(store, readonly=True) as st:
            aborted = st.events("solution2", kinds=["aborted"])
        assert any("connection lost" in e.detail["reason"] for e in aborted), aborted
        assert any(line.startswith("reconnected") for line in lines)


class TestFaults:
    def test_nan_and_out_of_range_readings_are_never_learned(self, procs, tmp_path):
        faults = '\n[faults]\naction = "abort"\n[faults.ranges]\ny1 = [-1000, 1000]\n'
        polling = 'transport = "polling"\n'  # read every 2 ms instead of a subscription
        path = _scenario(tmp_path, T=30, extra=faults, machine=MACHINE + polling)
        # the true process is a user's BatchPlant (here the scenario's CARMA chain, so that
        # the numbers are known), with two sensor glitches
        (tmp_path / "userplant.py").write_text(
            "from cascade_ilc.simulation import CascadePlant\n"
            "def make(scenario):\n    return CascadePlant(scenario.plant)\n"
        )
        port = _port()
        glitches = ["--glitch", "2:10:0=nan", "--glitch", "3:12:1=1e6"]
        _machine(procs, tmp_path, path, port, "--lockstep", "--cycles", "5", "--pause", "0.02",
                 *glitches, "--plant", "userplant:make")  # fmt: skip
        sc, cfg = _config(path, port)
        store = tmp_path / "learn.db"
        run_control(sc, cfg, store, batches=3, log=lambda _: None, timeout=BOUND)
        with LearningStore(store, readonly=True) as st:
            aborted = {
                e.detail["cycle"]: e.detail for e in st.events("solution2", kinds=["aborted"])
            }
            memory = st.state("solution2").memory
        assert sorted(aborted) == [2, 3] and not any(d["learned"] for d in aborted.values())
        assert _learned_cycles(store, "solution2") == [1, 4, 5]
        assert np.all(np.isfinite(memory.y)) and np.abs(memory.y).max() < 1000


SERVER = """
import asyncio, sys
from asyncua import Server, ua
async def main():
    s = Server(); await s.init(); s.set_endpoint(sys.argv[1])
    idx = await s.register_namespace("urn:test")
    m = await s.nodes.objects.add_object(idx, "M")
    kinds = dict(y0="Double", y1_alt="Double", cycle="Int64", state="String", t="Double",
                 t_applied="Int64", u="Double", flag="Int32", late="Int64", missing="Int64",
                 u_in="Double", u_index="Int64", heartbeat="Int64")
    for name, kind in kinds.items():
        v = ua.Variant("" if kind == "String" else 0, getattr(ua.VariantType, kind))
        await (await m.add_variable(ua.NodeId(name, idx), name, v)).set_writable()
    async with s:
        print("machine listening", flush=True)
        await asyncio.sleep(120)
asyncio.run(main())
"""


class TestConnect:
    def test_missing_node_and_wrong_type_are_named(self, procs, tmp_path):
        script = tmp_path / "server.py"
        script.write_text(SERVER)
        port = _port()
        log = tmp_path / "server.log"
        p = Proc([], log)
        p.p.kill()
        p.p.wait()
        p.p = subprocess.Popen(
            [sys.executable, str(script), f"opc.tcp://127.0.0.1:{port}"],
            stdout=p.out, stderr=subprocess.STDOUT,
        )  # fmt: skip
        procs.append(p)
        p.wait_for("machine listening")
        path = _scenario(tmp_path, T=20)
        sc, cfg = _config(path, port)
        with pytest.raises(MachineError, match=r"node y1 \(ns=2;s=y1\) cannot be used"):
            run_control(sc, cfg, tmp_path / "a.db", batches=1, log=lambda _: None, timeout=BOUND)
        path = _scenario(
            tmp_path, T=20, machine=MACHINE + '[machine.nodes]\ny1 = "ns=2;s=y1_alt"\n'
        )
        sc, cfg = _config(path, port)
        with pytest.raises(
            MachineError, match=r"node t \(ns=2;s=t\) has data type .* expected Int64"
        ):
            run_control(sc, cfg, tmp_path / "b.db", batches=1, log=lambda _: None, timeout=BOUND)

    def test_encrypted_connection_with_self_signed_certificates(self, procs, tmp_path, monkeypatch):
        for who in ("server", "client"):
            make_certificate(tmp_path / f"{who}.der", tmp_path / f"{who}.pem",
                             uri=f"urn:cascade-ilc:{who}")  # fmt: skip
        security = """
[machine.security]
policy = "Basic256Sha256"
mode = "SignAndEncrypt"
certificate = "client.der"
private_key = "client.pem"
server_certificate = "server.der"
server_private_key = "server.pem"
user = "operator"
password_env = "CASCADE_ILC_TEST_PASSWORD"
"""
        monkeypatch.setenv("CASCADE_ILC_TEST_PASSWORD", "s3cret")  # inherited by the server
        path = _scenario(tmp_path, T=20, machine=MACHINE + security)
        port = _port()
        _machine(procs, tmp_path, path, port, "--lockstep", "--cycles", "2", "--pause", "0.02")
        sc, cfg = _config(path, port)
        assert cfg.security.encrypted
        sign = replace(cfg, security=replace(cfg.security, mode="Sign"))
        for k, c in enumerate((sign, cfg), start=1):  # Sign, then SignAndEncrypt
            report = run_control(
                sc, c, tmp_path / "s.db", batches=k, log=lambda _: None, timeout=BOUND
            )
            assert [c["status"] for c in report.cycles] == ["learned"]
        assert math.isfinite(_history(tmp_path / "s.db", "solution2")[-1])
