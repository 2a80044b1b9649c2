"""Every subcommand's --help reads like a well-kept CLI's: one flag per boolean, choices listed, one default shown;
a wrong choice names the allowed ones."""

from __future__ import annotations

import argparse
import os
import re
import subprocess

import pytest

from tikf_services import cli
from tikf_services.config import boolean_flag, choices
from tikf_services.launch import TIKF


def models() -> dict:
    """The configuration model of each subcommand that has one (the services and the tools)."""
    from tikf_services.monitor import MonitorConfig
    from tikf_services.network_shaper import ShaperConfig
    from tikf_services.patient_estimator import EstimatorConfig
    from tikf_services.patient_robot import RobotConfig
    from tikf_services.router import RouterConfig
    from tikf_services.surgeon_console import ConsoleConfig
    from tikf_services.tools.demo import DemoConfig
    from tikf_services.tools.health import HealthConfig
    from tikf_services.tools.hosts import HostsConfig
    from tikf_services.tools.replay import ReplayConfig
    from tikf_services.tools.report import ReportConfig
    from tikf_services.tools.soak import SoakConfig

    return {"demo": DemoConfig, "soak": SoakConfig, "hosts": HostsConfig, "replay": ReplayConfig,
            "report": ReportConfig, "health": HealthConfig, "router": RouterConfig, "surgeon-console": ConsoleConfig,
            "network-shaper": ShaperConfig, "patient-robot": RobotConfig, "patient-estimator": EstimatorConfig,
            "monitor": MonitorConfig}


def commands() -> list[tuple[str, ...]]:
    """Every subcommand as its argv (certs' two actions each), from cli.py's lists."""
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    names = [n for n in sub.choices if n != "certs"]
    return [(n,) for n in names] + [("certs", "make-certs"), ("certs", "write-configs")]


def help_of(argv, capsys) -> str:
    """What `tikf <argv> --help` prints (the real entry point, in this process)."""
    with pytest.raises(SystemExit) as e:
        cli.main([*argv, "--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


def entries(text: str) -> list[str]:
    """The help's argument entries, each joined onto one line (flags, metavar and help text)."""
    out: list[str] = []
    for line in text.split("\n\n", 1)[1].splitlines():  # after the usage
        if re.match(r"^  \S", line):
            out.append(line.strip())
        elif re.match(r"^ {3,}\S", line) and out:
            out[-1] += " " + line.strip()
    return out


def test_every_subcommand_with_a_model_is_covered():
    """The list of models here holds every subcommand that has one, so that a new command is checked too."""
    argparse_only = {"reproduce", "results", "sysid", "synth", "bench", "certs", "convert", "sweep",
                     "learn", "leaderboard"}  # no model
    assert set(models()) == {a[0] for a in commands()} - argparse_only


@pytest.mark.parametrize("argv", commands(), ids=" ".join)
def test_help_shows_one_default_and_one_flag_per_boolean(argv, capsys):
    """No argument's help says "(default" twice, nor "(default: None)"; the quadruple --secure/--no-secure/
    --insecure/--no-insecure is gone; each boolean of the command's model has exactly one flag, its choices."""
    text = help_of(argv, capsys)
    for entry in entries(text):
        assert len(re.findall(r"\(default\b", entry)) <= 1, entry
        assert "default: None" not in entry and "default: []" not in entry, entry
    assert not re.search(r"--secure\b|--no-secure\b|--no-insecure\b", text)
    model = models().get(argv[0])
    if model is None:
        return
    usage = text.split("\n\n", 1)[0]
    for name, f in model.model_fields.items():
        if f.annotation is bool:
            flag = boolean_flag(model, name)
            other = ("--" + flag[5:]) if flag.startswith("--no-") else "--no-" + flag[2:]
            assert f"[{flag}]" in usage and other not in text, (name, flag)
        allowed = choices(f.annotation)
        if allowed:
            assert "{" + ",".join(allowed) + "}" in text, (name, allowed)


@pytest.mark.parametrize("argv", [a for a in commands() if a[0] in ("reproduce", "results", "sysid")], ids=" ".join)
def test_the_offline_commands_list_their_choices_and_defaults(argv, capsys):
    """Every choice of reproduce, results and sysid is listed, and an option with a default shows it once."""
    text = " ".join(entries(help_of(argv, capsys)))
    assert "--schedule {packet,paper}" in text or argv[0] == "sysid"
    assert "{narx,arx,tf,ss}" in text or "narx, arx, tf, ss" in text
    assert "(default: tikf-out" in text


def test_the_parser_names_the_families_of_the_library():
    """The offline parser's family choices (named there to keep `tikf --help` fast) are tikf.sysid's."""
    from tikf.sysid.common import EXPORTABLE, FAMILIES
    from tikf_services.tools import trials

    assert (trials.FAMILIES, trials.EXPORTABLE) == (FAMILIES, EXPORTABLE)


@pytest.mark.parametrize("args, env, needle", [
    (["demo", "--profile", "x"], {}, "tikf demo: error: --profile: 'x' is not one of paper, two-way"),
    (["demo", "--filter", "kalman"], {}, "--filter: 'kalman' is not one of tikf, paper, zoh"),
    (["patient-estimator", "--print-config"], {"TIKF_FILTER": "x"},
     "environment TIKF_FILTER: 'x' is not one of tikf, paper, zoh"),
    (["surgeon-console", "--arm", "middle", "--print-config"], {}, "--arm: 'middle' is not one of left, right"),
    (["monitor", "--log-level", "loud", "--print-config"], {}, "--log-level: 'loud' is not one of debug, info,"),
    (["hosts", "sideways"], {}, "ACTION: 'sideways' is not one of up, down, run, wait"),
])
def test_a_wrong_choice_names_the_allowed_ones(args, env, needle):
    """A wrong choice, from a flag or a variable, exits 2 with one line naming its source and the choices."""
    p = subprocess.run([*TIKF, *args], capture_output=True, text=True, env={**os.environ, **env}, timeout=120)
    assert p.returncode == 2 and needle in p.stderr, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_a_wrong_offline_choice_names_the_allowed_ones():
    """`tikf reproduce --profile x` (argparse) exits 2 naming the flag and both choices."""
    p = subprocess.run([*TIKF, "reproduce", "--profile", "x"], capture_output=True, text=True, timeout=120)
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 2 and "--profile" in last and "paper" in last and "two-way" in last, p.stderr


def test_insecure_is_one_flag_and_secure_the_default():
    """A tool is secure unless --insecure; --secure and --no-insecure are no flags of it any more."""
    from tikf_services.config import add_flags, resolve
    from tikf_services.tools.demo import DemoConfig

    p = argparse.ArgumentParser()
    add_flags(p, DemoConfig)
    assert resolve(DemoConfig, p.parse_args([])).secure is True
    assert resolve(DemoConfig, p.parse_args(["--insecure"])).secure is False
    for gone in ("--secure", "--no-insecure", "--no-secure"):
        with pytest.raises(SystemExit):
            p.parse_args([gone])
