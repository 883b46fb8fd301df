"""The raw route (rerun mcap convert, bounded and checked) and a headless screenshot of a replay."""

import os
import queue
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import urllib.request

import numpy as np
import pytest

from relviz import raw
from relviz.colors import ANCHOR, REFERRANT
from relviz.readback import read_recording
from relviz.screenshot import colour_pixels, headless_viewer, vulkan_missing, wait_loaded

# The session fixtures these tests share are built once, by one xdist worker (pyproject: --dist loadgroup).
pytestmark = pytest.mark.xdist_group("relviz-data")


def test_rerun_reads_the_protobuf_messages(pairs, tmp_path, relviz):
    out = tmp_path / "raw.rrd"
    code, text, _ = relviz("raw", pairs, "--save", out)
    assert code == 0 and "6 scenes" in text
    contents = read_recording(out)
    assert contents.application_id == "relviz-raw" and contents.recording_id.startswith("raw-")
    messages = contents.values("/relsim/scenes", raw.scene_component("relsim.v2.PairScene"))
    assert len(messages) == 6
    assert {"index", "anchor", "referrant", "effects"} <= set(messages[1][0]) and messages[1][0]["index"] == 1
    assert "/__mcap_metadata" in contents.entities


def test_the_converter_is_bounded_and_checked(pairs, tmp_path, monkeypatch, relviz):
    with pytest.raises(ValueError, match="did not finish within 0.5 s"):
        raw.run_bounded(["sleep", "30"], timeout=0.5)
    silent = tmp_path / "silent"
    silent.write_text("#!/bin/sh\nexit 0\n")  # what `rerun mcap convert` does when it loads nothing
    silent.chmod(silent.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setattr(raw, "viewer_executable", lambda: str(silent))
    out = tmp_path / "raw.rrd"
    code, _, err = relviz("raw", pairs, "--save", out)
    assert code == 2 and "exited 0 but wrote nothing" in err and not out.exists()
    (tmp_path / "cut.mcap").write_bytes(pairs.read_bytes()[:-200])
    code, _, err = relviz("raw", tmp_path / "cut.mcap", "--save", out)
    assert code == 2 and "damaged or incomplete" in err


needs_vulkan = pytest.mark.skipif(
    vulkan_missing() is not None, reason=f"the headless Rerun viewer needs Vulkan: {vulkan_missing()}"
)


@needs_vulkan
def test_a_screenshot_shows_the_pair(pairs, tmp_path, relviz):
    recording = tmp_path / "one.rrd"
    assert relviz("replay", pairs, "--scenes", "1", "--save", recording, "--no-progress")[0] == 0
    png = tmp_path / "one.png"
    code, text, _ = relviz("screenshot", recording, png, "--size", "1280x800", "--at", "action=4")
    assert code == 0 and "at action=4: 8 views" in text and "warning" not in text
    from PIL import Image

    with Image.open(png) as image:
        assert image.size == (1280, 800)
        pixels = np.asarray(image.convert("RGB"))
    assert pixels.std() > 10  # not blank
    # The anchor and the referrant (and their voxels) are drawn in their colours.
    assert colour_pixels(png, ANCHOR[:3], tolerance=50) > 1500
    assert colour_pixels(png, REFERRANT[:3], tolerance=50) > 1500


def test_serve_web_serves_until_interrupted(pairs):
    """`python -m relviz replay --serve-web`: the web viewer answers over HTTP; Ctrl-C ends it cleanly."""
    web, grpc = _free_port(), _free_port()
    # Ctrl-C as at a terminal: the child gets Python's SIGINT handler even where this test process was
    # started, or made by a library it ran, with SIGINT ignored (which a child inherits across exec, and with
    # it Python then installs no handler: seen in full-suite runs, where the child slept through SIGINT).
    start = "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); sys.argv[0] = 'relviz'; "
    start += "runpy.run_module('relviz', run_name='__main__')"
    argv = [sys.executable, "-c", start, "replay", str(pairs), "--scenes", "0", "--serve-web", "--no-progress"]
    # faulthandler: should the process hang, SIGABRT below prints every thread's stack into the report.
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    process = subprocess.Popen(
        [*argv, "--web-port", str(web), "--grpc-port", str(grpc)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2) as response:
                    assert response.status == 200 and b"web viewer" in response.read()
                break
            except OSError:
                assert process.poll() is None and time.monotonic() < deadline
                time.sleep(0.3)
        lines: queue.Queue = queue.Queue()
        reader = threading.Thread(target=lambda: [lines.put(line) for line in process.stdout], daemon=True)
        reader.start()
        out = ""
        while "press Ctrl-C" not in out:  # all data logged: from here on it only serves
            out += lines.get(timeout=max(deadline - time.monotonic(), 0.1))
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)  # well under a second, alone or beside busy processes
        reader.join(timeout=10)  # the pipe is at its end
        while not lines.empty():
            out += lines.get()
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGABRT)
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        process.stdout.close()
    assert process.returncode == 0
    assert f"http://localhost:{web}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc}%2Fproxy" in out and "logged 1 scenes" in out


def _free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@needs_vulkan
def test_spawn_streams_to_a_running_viewer(pairs, relviz, monkeypatch):
    """--spawn reuses a viewer listening on --grpc-port (here a headless one, so no window is needed)."""
    monkeypatch.setenv("DISPLAY", ":0")
    port = _free_port()
    with headless_viewer(port=port, timeout=60) as client:
        code, text, _ = relviz("replay", pairs, "--scenes", "0", "--spawn", "--grpc-port", port, "--no-progress")
        assert code == 0 and "logged 1 scenes" in text
        state = wait_loaded(client, timeout=30)
    assert [r.store_id.split(":")[1] for r in state.recordings] == ["relviz-pairs"]
    assert sorted(v.name for v in state.views) == sorted(
        ["scene", "pair voxels", "delta p [m]", "delta theta [rad]", "contact, moved / commanded", "action", "scene", "dataset"]
    )
