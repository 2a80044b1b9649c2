"""Service plumbing without a network: configuration precedence and errors, the launcher's config files, the
fixed-rate loop on a fake clock."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from tikf.errors import ConfigError
from tikf_services.config import add_flags, resolve
from tikf_services.network_shaper import ShaperConfig
from tikf_services.patient_estimator import EstimatorConfig
from tikf_services.runtime import run_fixed_rate


def _args(model, argv):
    p = argparse.ArgumentParser()
    add_flags(p, model)
    return p.parse_args(argv)


def test_precedence_defaults_file_env_flags(tmp_path):
    """A flag beats an environment variable, which beats the config file, which beats the default."""
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"delay_ms": 1, "jitter_ms": 2, "loss": 0.3}))
    cfg = resolve(ShaperConfig, _args(ShaperConfig, ["--config", str(f), "--delay-ms", "9"]),
                  env={"TIKF_JITTER_MS": "4", "TIKF_CONNECT": "tcp/198.18.0.1:7447,tcp/198.18.0.2:7447"})
    assert (cfg.delay_ms, cfg.jitter_ms, cfg.loss) == (9, 4, 0.3)
    assert cfg.connect == ["tcp/198.18.0.1:7447", "tcp/198.18.0.2:7447"]
    toml = tmp_path / "c.toml"
    toml.write_text('filter = "paper"\nwatchdog_ms = 250\n')
    assert resolve(EstimatorConfig, _args(EstimatorConfig, ["--config", str(toml)]), env={}).filter == "paper"


@pytest.mark.parametrize("argv, env, needle", [
    (["--loss", "2"], {}, "--loss"),
    (["--delay-ms", "abc"], {}, "--delay-ms"),
    ([], {"TIKF_LOSS": "-1"}, "TIKF_LOSS"),
    (["--profile", "both"], {}, "--profile"),
])
def test_bad_values_name_their_source(argv, env, needle):
    """A wrong value is a ConfigError naming the flag or variable it came from."""
    with pytest.raises(ConfigError, match=needle):
        resolve(ShaperConfig, _args(ShaperConfig, argv), env=env)


def test_bad_config_file(tmp_path):
    """An unreadable, malformed, non-table or unknown-key config file, or a bad value in one, is named in the
    error."""
    bad = tmp_path / "bad.json"
    bad.write_text("{nope")
    with pytest.raises(ConfigError, match="bad.json"):
        resolve(ShaperConfig, config_file=str(bad), env={})
    bad.write_text(json.dumps({"delay": 3}))
    with pytest.raises(ConfigError, match="unknown setting 'delay'"):
        resolve(ShaperConfig, config_file=str(bad), env={})
    bad.write_text(json.dumps([1, 2]))
    with pytest.raises(ConfigError, match="bad.json: expected a table"):
        resolve(ShaperConfig, config_file=str(bad), env={})
    bad.write_text(json.dumps({"loss": 3}))
    with pytest.raises(ConfigError, match=r"^--config .*bad.json: Input should be less than or equal to 1"):
        resolve(ShaperConfig, config_file=str(bad), env={})
    with pytest.raises(ConfigError, match="missing.toml: cannot read"):
        resolve(ShaperConfig, config_file=str(tmp_path / "missing.toml"), env={})
    (tmp_path / "bad.toml").write_text("loss = \n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        resolve(ShaperConfig, config_file=str(tmp_path / "bad.toml"), env={})


def test_booleans_lists_and_positional_fields(tmp_path):
    """A boolean comes as its one flag (the opposite of its default) or a true/false-like variable, lists
    comma-separated, a positional field (a tool's action) from the command line, a wrong choice names the allowed
    ones; a tool's alias flag (--duration) sets its field."""
    from tikf_services.monitor import MonitorConfig
    from tikf_services.tools.demo import DemoConfig
    from tikf_services.tools.hosts import HostsConfig

    cfg = resolve(MonitorConfig, _args(MonitorConfig, ["--no-display", "--expect-services", "a, b,"]), env={})
    assert cfg.display is False and cfg.expect_services == ["a", "b"]
    assert resolve(MonitorConfig, _args(MonitorConfig, []), env={"TIKF_DISPLAY": "off"}).display is False
    with pytest.raises(ConfigError, match="environment TIKF_DISPLAY: .*valid boolean"):
        resolve(MonitorConfig, _args(MonitorConfig, []), env={"TIKF_DISPLAY": "maybe"})
    assert resolve(DemoConfig, _args(DemoConfig, ["--duration", "5", "--json"])).model_dump(
        include={"duration_s", "json_out"}) == {"duration_s": 5.0, "json_out": True}
    hosts = resolve(HostsConfig, _args(HostsConfig, ["wait", "--names", "x,y"]))
    assert (hosts.action, hosts.names) == ("wait", ["x", "y"])
    with pytest.raises(ConfigError, match=r"^ACTION: 'sideways' is not one of up, down, run, wait$"):
        resolve(HostsConfig, _args(HostsConfig, ["sideways"]))


def test_tools_ignore_the_environment_and_direct_models_take_only_their_values(tmp_path, monkeypatch):
    """A tool's configuration (demo) reads flags and its file, not TIKF_ variables (they are its children's); a
    model built directly takes only the values given, whatever the environment holds."""
    from tikf_services.config import ServiceConfig
    from tikf_services.tools.demo import DemoConfig

    f = tmp_path / "demo.toml"
    f.write_text('loss = 0.1\nsession = "fromfile"\n')
    env = {"TIKF_LOSS": "0.9", "TIKF_SESSION": "fromenv"}
    cfg = resolve(DemoConfig, _args(DemoConfig, ["--config", str(f)]), env=env)
    assert (cfg.loss, cfg.session) == (0.1, "fromfile")
    monkeypatch.setenv("TIKF_SESSION", "fromenv")
    direct = ServiceConfig(connect=["tcp/127.0.0.1:1"])
    assert direct.session == "demo" and direct.model_fields_set == {"connect"}
    assert resolve(ServiceConfig).session == "fromenv"


def test_a_written_config_reads_back_with_the_same_fields_set(tmp_path):
    """The file the launcher gives a child holds the fields the tool set; read back by the child it gives the
    same configuration and the same explicitly-set fields (which decide whether a Zenoh file's endpoints stand)."""
    from tikf_services.launch import write_config

    cfg = ShaperConfig(session="s1", connect=["tcp/127.0.0.1:7000"], delay_ms=3, cpus=[0])
    path = write_config(cfg, tmp_path / "shaper.config.json")
    assert json.loads(path.read_text()) == {"session": "s1", "connect": ["tcp/127.0.0.1:7000"], "delay_ms": 3.0,
                                            "cpus": [0]}
    back = resolve(ShaperConfig, config_file=str(path), env={})
    assert back == cfg and back.model_fields_set == cfg.model_fields_set


def test_the_launcher_unsets_only_the_variables_of_the_fields_it_sets(monkeypatch):
    """A child's TIKF_ variable for a field the tool set is removed (the tool's choice wins, as its flags did);
    the variables of other fields still reach the child."""
    from tikf_services.launch import unset_environment

    monkeypatch.setenv("TIKF_SESSION", "elsewhere")
    monkeypatch.setenv("tikf_connect", "tcp/10.0.0.1:7447")
    monkeypatch.setenv("TIKF_LOG_LEVEL", "debug")
    assert unset_environment(ShaperConfig(session="a", connect=["tcp/127.0.0.1:1"])) == [
        "env", "-u", "TIKF_SESSION", "-u", "tikf_connect"]
    assert unset_environment(ShaperConfig(delay_ms=1)) == []


def test_a_child_configuration_with_a_bad_value_names_the_child_and_field():
    """A tool that makes a child's configuration out of range gets one ConfigError naming the child and field."""
    from tikf_services.config import build

    with pytest.raises(ConfigError, match=r"^patient-estimator configuration: watchdog_ms: .*60000"):
        build(EstimatorConfig, "patient-estimator configuration", watchdog_ms=70_000)


class FakeClock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t

    def sleep_until(self, due):
        self.t = max(self.t, due)


def test_fixed_rate_loop_has_no_drift():
    """Ticks are scheduled on absolute times t0 + k·period: work inside a tick does not accumulate drift."""
    clk = FakeClock()
    seen = []

    def tick(k, due, late):
        seen.append((k, due, late))
        clk.t += 7_000_000  # 7 ms of work in a 33 ms period

    run_fixed_rate(33_333_333, tick, lambda: False, clock=clk, sleep_until=clk.sleep_until, t0_ns=0, max_ticks=300)
    assert [d for _, d, _ in seen] == [k * 33_333_333 for k in range(300)]
    assert all(late == 0 for _, _, late in seen)


def test_fixed_rate_loop_skips_after_a_stall():
    """After a stall longer than a period the loop skips to the current period (counted), no burst."""
    clk = FakeClock()
    ks = []

    def tick(k, due, late):
        ks.append(k)
        if k == 5:
            clk.t += 100_000_000  # a 100 ms stall

    res = run_fixed_rate(10_000_000, tick, lambda: False, clock=clk, sleep_until=clk.sleep_until, t0_ns=0,
                         max_ticks=10)
    assert ks == [0, 1, 2, 3, 4, 5, 15, 16, 17, 18]
    assert res["skipped"] == 9


def test_set_realtime_applies_sched_fifo_or_says_how_to_fix_it(monkeypatch):
    """``--rt-priority`` puts the calling thread under SCHED_FIFO where permitted; refused, it is a clear error
    naming the flag and the fix; 0 changes nothing."""
    import os
    import threading

    from tikf.errors import TikfError
    from tikf_services.runtime import set_realtime

    assert set_realtime(0) == "normal scheduling"
    if os.geteuid() == 0:
        seen = {}

        def worker():  # a thread of its own, so that the test process keeps its normal policy
            seen["msg"] = set_realtime(5)
            seen["policy"] = os.sched_getscheduler(0)

        t = threading.Thread(target=worker)
        t.start()
        t.join()
        assert seen == {"msg": "SCHED_FIFO priority 5", "policy": os.SCHED_FIFO}
        assert os.sched_getscheduler(0) == os.SCHED_OTHER

    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(TikfError, match=r"--rt-priority 7: cannot switch to SCHED_FIFO .*CAP_SYS_NICE"):
        set_realtime(7)



def test_cpus_pins_the_service_and_the_threads_it_starts_or_names_the_bad_cpu():
    """``--cpus`` pins the calling thread and the threads it starts afterwards (as Zenoh's are); a CPU the
    process may not use is a clear error naming the flag and the machine's CPUs, and changes nothing."""
    import os
    import threading

    from tikf.errors import TikfError
    from tikf_services.runtime import set_affinity

    allowed = sorted(os.sched_getaffinity(0))
    assert set_affinity([]) == "any CPU"
    seen = {}

    def worker():  # a thread of its own, so that the test process keeps its affinity
        seen["msg"] = set_affinity([allowed[-1]])
        child = threading.Thread(target=lambda: seen.setdefault("child", os.sched_getaffinity(0)))
        child.start()
        child.join()
        seen["self"] = os.sched_getaffinity(0)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == {"msg": f"CPUs {allowed[-1]}", "self": {allowed[-1]}, "child": {allowed[-1]}}
    assert sorted(os.sched_getaffinity(0)) == allowed
    bad = (os.cpu_count() or 1) + 3
    with pytest.raises(TikfError, match=rf"--cpus {allowed[0]},{bad}: CPU {bad} is not available to this process "
                                        r"\(this machine has CPUs 0–"):
        set_affinity([allowed[0], bad])
    assert sorted(os.sched_getaffinity(0)) == allowed, "a refused pinning changed the affinity"


def test_fixed_rate_catches_up_after_a_short_stall_and_skips_after_a_long_one():
    """With ``catch_up_ns``, ticks delayed by a stall shorter than it all run (late, told so); a longer stall
    skips ahead and counts the skipped ticks."""
    for stall, want_skipped in ((3_500, 0), (12_500, 11)):
        t = {"now": 0}
        seen = []

        def tick(k, due, late, t=t, seen=seen, stall=stall):
            seen.append((k, late))
            if k == 2:
                t["now"] += stall  # tick 2 takes this long

        def sleep_until(due, t=t):
            t["now"] = max(t["now"], due)

        res = run_fixed_rate(1_000, tick, lambda: False, clock=lambda t=t: t["now"], sleep_until=sleep_until,
                             t0_ns=0, max_ticks=10, catch_up_ns=5_000)
        assert res["skipped"] == want_skipped
        ks = [k for k, _ in seen]
        if want_skipped == 0:
            assert ks == list(range(10)) and seen[3][1] == 2_500 and seen[4][1] == 1_500
        else:
            assert ks[:3] == [0, 1, 2] and ks[3] == 14 and len(ks) == 10  # 14.5 periods in: sample 14


def test_wake_lateness_learns_the_mean_lateness_within_its_bounds():
    """The shaper's early-wake estimate follows how late timed waits return (to their mean), never goes below
    zero (waits that return early) nor above its cap (a long stall)."""
    from tikf_services.runtime import WakeLateness

    w = WakeLateness(cap_ns=500_000)
    rng = np.random.default_rng(0)
    for late in rng.normal(180_000, 30_000, 400):
        w.observe(int(late))
    assert 150_000 < w.ns < 210_000
    for _ in range(100):
        w.observe(-50_000)
    assert w.ns == 0
    for _ in range(100):
        w.observe(10_000_000)
    assert w.ns == 500_000
    off = WakeLateness(cap_ns=0)
    off.observe(200_000)
    assert off.ns == 0, "--wake-early-us 0 must keep sleeping until the release"


def test_the_zenoh_config_retries_a_lost_router_within_reconnect_max_ms(tmp_path):
    """A service's Zenoh config retries the router from 100 ms up to ``reconnect_max_ms`` (default 500), also over a
    Zenoh file, and the flag sets it."""
    import json

    from tikf_services.config import ServiceConfig, to_zenoh

    retry = json.loads(to_zenoh(ServiceConfig()).get_json("connect/retry"))
    assert retry == {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}
    f = tmp_path / "z.json5"
    f.write_text('{connect: {retry: {period_init_ms: 1000, period_max_ms: 4000, period_increase_factor: 2}}}')
    cfg = resolve(ShaperConfig, _args(ShaperConfig, ["--zenoh-config", str(f), "--reconnect-max-ms", "50"]), env={})
    assert json.loads(to_zenoh(cfg).get_json("connect/retry"))["period_max_ms"] == 50
