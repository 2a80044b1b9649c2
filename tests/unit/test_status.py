"""The startup and live status lines: what is waited for, said once — in place on a terminal, a line per change
elsewhere."""

from __future__ import annotations

import io
import subprocess

from tikf_services.launch import TIKF
from tikf_services.status import CLEAR, COMPILING, StatusLine, services_line, waiting_for


def test_not_a_terminal_prints_a_line_only_when_the_state_changes():
    """Without a terminal, a status shown again and again is one line; each change is a new line."""
    out = io.StringIO()
    line = StatusLine(out, tty=False)
    for text in ["waiting for a, b"] * 50 + ["waiting for b"] * 50:
        line.show(text)
    line.end("ready")
    assert out.getvalue() == "waiting for a, b\nwaiting for b\nready\n"


def test_a_terminal_gets_one_line_rewritten_in_place():
    """On a terminal each change rewrites the line (carriage return, clear to its end) without a newline, an
    unchanged status writes nothing, and ending it closes the line."""
    out = io.StringIO()
    line = StatusLine(out, tty=True)
    assert line.show("waiting for a, b") and not line.show("waiting for a, b")
    line.show("waiting for b")
    line.end()
    assert out.getvalue() == f"{CLEAR}waiting for a, b{CLEAR}waiting for b\n"
    line.show("again")
    line.end("ready")
    assert out.getvalue().endswith(f"{CLEAR}again{CLEAR}ready\n")


def test_the_lines_name_what_is_waited_for():
    """The services still starting are named in order with what is known of them; the monitor's idle line tells
    starting (never seen) from down (gone) and says when all are ready."""
    assert waiting_for(["patient-estimator", "surgeon-console"], {"patient-estimator": COMPILING}) == \
        "patient-estimator (compiling its kernels), surgeon-console"
    alive = {"monitor": True, "network-shaper": False, "patient-estimator": False, "surgeon-console": False}
    assert services_line(alive, seen=["monitor", "network-shaper"]) == \
        "waiting for patient-estimator, surgeon-console; down: network-shaper; 1/4 ready"
    assert services_line(dict.fromkeys(alive, True)) == "all 4 services ready; waiting for a trial"


def test_the_monitor_idle_line_and_the_demo_startup_line(tmp_path):
    """The monitor, idle, names the services still starting; the demo names them too, the estimator noted as
    compiling once its log says so."""
    from tikf_services.monitor.service import _live_line
    from tikf_services.tools.demo import startup_line

    snap = {"trial": None, "alive": {"monitor": True, "patient-estimator": False, "surgeon-console": False}}
    assert _live_line(snap, seen=["monitor"]) == "[idle] waiting for patient-estimator, surgeon-console; 1/3 ready"
    (tmp_path / "patient-estimator.log").write_text(f"... INFO patient-estimator: {COMPILING} (filter tikf)\n")
    (tmp_path / "monitor.log").write_text("")
    assert startup_line(["patient-estimator", "monitor", "surgeon-console"], tmp_path) == \
        "tikf demo: waiting for patient-estimator (compiling its kernels), monitor, surgeon-console"


def test_waiting_reports_the_missing_services_as_they_come(monkeypatch):
    """wait_for_services hands ``progress`` the services still missing, in the order asked, at each poll."""
    from tikf_services import runtime

    polls = iter([set(), {"b"}, {"a", "b"}])
    monkeypatch.setattr(runtime, "alive_services", lambda session, name: next(polls))
    seen = []
    runtime.wait_for_services(None, "s", ["a", "b"], 10, progress=seen.append)
    assert seen == [["a", "b"], ["a"]]


def test_the_estimator_says_it_compiles_its_kernels():
    """A patient-estimator logs that it is compiling its kernels before it opens its session (what the demo's
    line reads), and how long that took."""
    p = subprocess.run([*TIKF, "patient-estimator", "--connect", "tcp/127.0.0.1:9", "--connect-timeout-s", "0"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert f"patient-estimator: {COMPILING}" in p.stderr and "kernels ready in" in p.stderr
