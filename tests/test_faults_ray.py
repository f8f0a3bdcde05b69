"""--ray ADDRESS where what listens is not Ray (issue 44, row 3): one line within 30 s, and a SIGTERM
while the driver waits on it ends it within 5 s."""

import http.server
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from benchmark import runner

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


pytest.importorskip("grpc")


@pytest.fixture
def http_port():
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_port
    server.shutdown()


def test_an_http_server_at_the_ray_address_is_one_line_within_30_s(http_port):
    begin = time.time()
    with pytest.raises(SystemExit) as e:
        runner.ray_address(f"127.0.0.1:{http_port}")
    assert time.time() - begin < 30
    message = str(e.value.code)
    assert message.startswith(f"error: --ray: what answers at 127.0.0.1:{http_port} is not a Ray cluster (")
    assert "\n" not in message


def test_a_sigterm_while_the_driver_waits_on_a_server_that_never_answers_ends_it_within_5_s(tmp_path):
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(8)
    port = silent.getsockname()[1]
    cmd = [sys.executable, "benchmark/reproduce.py", "fig6", "--budget", "smoke", "--ray", f"127.0.0.1:{port}"]
    cmd += ["--results-dir", str(tmp_path / "results"), "--report", str(tmp_path / "R.md")]
    driver = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        silent.settimeout(60)
        held = silent.accept()[0]  # the driver has reached the address
        time.sleep(2)  # and waits on it
        driver.send_signal(signal.SIGTERM)
        begin = time.time()
        out, _ = driver.communicate(timeout=30)
        assert time.time() - begin < 5, out
        assert driver.returncode == 128 + signal.SIGTERM, out
        assert "Traceback" not in out
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
        silent.close()
    held.close()
