"""An outside Zenoh client, given only the README, follows a running demo."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest
from procs import wait_listening
from support import ROOT

from tikf_services import wire
from tikf_services.launch import TIKF, free_port


def readme_client() -> str:
    """The README's outside-client program (the python block after the ``outside-client`` marker)."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- outside-client -->\n```python\n(.*?)```", text, re.S)
    assert m, "README: no outside-client program"
    return m.group(1)


@pytest.mark.parametrize("secure", [False, True], ids=["insecure", "secure"])
def test_the_readme_client_decodes_every_stream_of_a_demo_it_reaches_on_the_listen_endpoint(tmp_path, secure):
    """`tikf demo --listen` serves a fixed endpoint (in its summary) on which the README's program, with only zenoh
    and msgpack (and, secured, the monitor role's Zenoh file), receives each stream with its tikf encoding and
    decodes it, the rows named by the announcement, and prints both instruments' position and orientation now."""
    client = tmp_path / "outside.py"
    client.write_text(readme_client())
    port = free_port()
    proto = "tls" if secure else "tcp"
    demo = subprocess.Popen([*TIKF, "demo", *([] if secure else ["--insecure"]), "--listen", f"127.0.0.1:{port}",
                             "--duration-s", "6", "--out", str(tmp_path / "demo"),
                             # (live against offline is the demo tests' matter; a 6-s trial varies more)
                             "--agree-pp", "5", "--agree-rel", "1"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        wait_listening(f"tcp/127.0.0.1:{port}", demo, timeout_s=60)  # the user starts the client once the demo is up
        where = str(tmp_path / "demo" / "certs" / "monitor.json5") if secure else f"tcp/127.0.0.1:{port}"
        out = subprocess.run([sys.executable, str(client), where, "90"], capture_output=True, text=True, timeout=120)
        summary, _ = demo.communicate(timeout=120)
    finally:
        if demo.poll() is None:
            demo.kill()
    assert out.returncode == 0, out.stderr
    assert demo.returncode == 0, summary
    assert f"router: {proto}/127.0.0.1:{port}" in summary
    lines = {ln.split()[0]: ln for ln in out.stdout.splitlines() if " application/" in ln}
    for stream in (wire.MTM_RAW, wire.MTM_NET, wire.PSM_RAW, wire.PSM_NET, wire.ESTIMATE, wire.CONTROL, wire.TRUTH):
        cls = wire.message_of(stream)
        assert stream in lines and wire.encoding(cls) in lines[stream], (stream, out.stdout)
    assert any(k.startswith("stats/") and f"tikf.ServiceStats/v{wire.VERSION}" in v and "'seq'" in v
               for k, v in lines.items())
    pos = re.search(r"psm_right.pos \(m\): \[(.*)\]", out.stdout)
    assert pos and all(abs(float(x)) < 1.0 for x in pos.group(1).split(","))
    for side in ("right", "left"):
        now = re.search(rf"^{side} now: position \(m\) \[(.*)\], orientation \(w, x, y, z\) \[(.*)\]$", out.stdout,
                        re.M)
        assert now, out.stdout
        p, q = ([float(x) for x in g.split(",")] for g in now.groups())
        assert len(p) == 3 and all(abs(x) < 1.0 for x in p) and abs(sum(x * x for x in q) - 1.0) < 1e-5
