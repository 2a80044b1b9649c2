"""The ``tikf`` command: one parser whose ``--help`` lists every subcommand. The offline commands (reproduce,
sysid, synth, bench) are parsed here; a service or a tool gets its own arguments (``tikf <name> --help``),
parsed by its module's ``main`` — :func:`service_main` (a service) or :func:`tool_main` (demo, soak, hosts,
report) over its configuration model, which then calls the module's ``run(config)``.

Errors a user can cause (bad files, bad flags) print one line ``tikf: error: …`` and exit 2, no traceback."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from tikf import __version__
from tikf.errors import TikfError
from tikf_services.config import Settings, add_flags, resolve
from tikf_services.runtime import setup_logging


def parse_config(prog: str, model: type[Settings], argv=None, description: str = ""):
    """The flags, environment and ``--config`` file of ``prog`` resolved into ``model``; returns ``(config,
    print_config)``. A wrong flag exits 2 (argparse); a wrong value is a ConfigError naming its source."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_flags(p, model)
    p.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    args = p.parse_args(argv)
    return resolve(model, args), args.print_config


def _config_main(name: str, model, start, argv, description: str, interrupted: str | None) -> int:
    try:
        cfg, print_config = parse_config(f"tikf {name}", model, argv, description)
        if print_config:
            print(cfg.model_dump_json(indent=1))
            return 0
        return int(start(cfg) or 0)
    except TikfError as e:
        print(f"tikf {name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if interrupted:
            print(f"tikf {name}: {interrupted}", file=sys.stderr)
        return 130


def service_main(name: str, model, run, argv=None, description: str = "") -> int:
    """A service's ``main``: parse flags/env/config file into ``model``; ``--print-config`` prints it; otherwise
    log at its ``log_level`` and ``run(cfg)``."""
    def start(cfg):
        setup_logging(cfg.log_level)
        return run(cfg)

    return _config_main(name, model, start, argv, description, None)


def tool_main(name: str, model, run, argv=None, description: str = "", interrupted: str = "interrupted") -> int:
    """A tool's ``main`` (demo, soak, hosts, report): as :func:`service_main`, without logging set up; Ctrl-C
    stops it with ``interrupted`` on stderr and exit 130, also where SIGINT was ignored (a shell's background
    job inherits that) — so that a tool's ``finally`` stops its children."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)
    return _config_main(name, model, run, argv, description, interrupted)


# name: (module with a main(argv), one line of help)
DELEGATED = {
    "demo": ("tikf_services.tools.demo", "the whole pipeline on this machine, live beside offline"),
    "hosts": ("tikf_services.tools.hosts", "the pipeline across four network-namespace hosts (root)"),
    "soak": ("tikf_services.tools.soak", "looped trials through the real pipeline: memory, latency, accounting"),
    "replay": ("tikf_services.tools.replay", "republish an MCAP recording into a live pipeline"),
    "report": ("tikf_services.tools.report", "recompute the monitor's report from an MCAP recording"),
    "health": ("tikf_services.tools.health", "whether services are ready (their liveliness): a healthcheck"),
    "certs": ("tikf_services.security", "make certificates and secured Zenoh configs (make-certs, write-configs)"),
    "router": ("tikf_services.router", "service: the Zenoh router"),
    "surgeon-console": ("tikf_services.surgeon_console", "service: the master's samples and trial announcements"),
    "network-shaper": ("tikf_services.network_shaper", "service: delay, jitter and loss on each packet, per link"),
    "patient-robot": ("tikf_services.patient_robot", "service: executes the newest command received, reports back"),
    "patient-estimator": ("tikf_services.patient_estimator", "service: the delay-aware filter in real time"),
    "monitor": ("tikf_services.monitor", "service: live accuracy, report, dashboard, recording"),
}


def build_parser() -> argparse.ArgumentParser:
    from tikf_services.tools.offline import add_commands

    p = argparse.ArgumentParser(prog="tikf", description="Delay-aware estimation of a telesurgical robot arm "
                                "across an impaired network.")
    p.add_argument("--version", action="version", version=f"tikf {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND",
                           help="every subcommand (each has --help)")
    add_commands(sub)
    for name, (_, help_) in DELEGATED.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in DELEGATED:
        return importlib.import_module(DELEGATED[argv[0]][0]).main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except TikfError as e:
        print(f"tikf: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tikf: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
