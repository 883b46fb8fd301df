"""A screenshot of a saved recording, taken by the Rerun viewer in headless mode (no display needed).

The viewer still needs a Vulkan driver: a GPU's (NVIDIA ships one with its driver) or Mesa's software
rasterizer (Debian: ``apt-get install mesa-vulkan-drivers``). relviz starts ``rerun --headless`` itself
(its own process group, killed when this process dies, and always stopped at the end), drives it with
Rerun's ``ViewerClient``: open the file, wait until it is loaded, move the time cursor, take the PNG.
(``rerun FILE --screenshot-to`` alone shoots while the file is still streaming in.)
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import glob
import os
import signal
import socket
import subprocess
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relsim.files import check_output_file, replace_when_complete
from relviz.recording import viewer_executable
from relvox.argtypes import output_file
from relvox.options import option


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT, e.g. 1600x1000, got {text!r}") from None
    if width < 64 or height < 64:
        raise argparse.ArgumentTypeError(f"must be at least 64x64, got {text}")
    return width, height


def _time_point(text: str) -> tuple[str, int]:
    name, _, value = text.partition("=")
    try:
        return name, int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be TIMELINE=INTEGER, e.g. action=40, got {text!r}") from None


@dataclass(frozen=True, kw_only=True)
class ScreenshotConfig:
    """How a screenshot is taken.

    Attributes:
        size: (width, height) of the window in points, each at least 64.
        at: (timeline, sequence value) for the time cursor; None: the end of the timeline the blueprint's
            time panel shows (for pairs: the last action of the last scene).
        timeout: seconds for the whole job, after which the viewer is stopped.
    """

    size: tuple[int, int] = option(
        (1600, 1000), help="window size in points", parse=_size, show=lambda size: [f"{size[0]}x{size[1]}"], metavar="WxH"
    )
    at: tuple[str, int] | None = option(
        None,
        help="time cursor, e.g. action=40",
        parse=_time_point,
        show=lambda at: [f"{at[0]}={at[1]}"],
        metavar="TIMELINE=VALUE",
        default_text="the end",
    )
    timeout: float = option(120.0, help="seconds for the whole job, after which the viewer is stopped", minimum=1)

    def __post_init__(self) -> None:
        if min(self.size) < 64:
            raise ValueError(f"size must be at least 64x64, got {self.size[0]}x{self.size[1]}")
        if self.timeout < 1:
            raise ValueError(f"timeout must be >= 1 s, got {self.timeout!r}")


_ICD_FOLDERS = ("/usr/share/vulkan/icd.d", "/usr/local/share/vulkan/icd.d", "/etc/vulkan/icd.d")
_PR_SET_PDEATHSIG = 1


def vulkan_missing() -> str | None:
    """Why the headless viewer cannot run here (no Vulkan loader or driver), or None if it can be tried."""
    if os.name != "posix" or os.uname().sysname != "Linux":
        return None  # macOS (Metal) and Windows (native drivers) need no check
    if ctypes.util.find_library("vulkan") is None:
        return "no Vulkan loader (libvulkan.so.1); on Debian: apt-get install mesa-vulkan-drivers"
    if not os.environ.get("VK_ICD_FILENAMES") and not any(glob.glob(f"{folder}/*.json") for folder in _ICD_FOLDERS):
        return "no Vulkan driver (no ICD in /usr/share/vulkan/icd.d); on Debian: apt-get install mesa-vulkan-drivers"
    return None


@dataclass
class Screenshot:
    """A saved screenshot: where, at which time, and what the viewer said about its views.

    Attributes:
        path: the PNG.
        timeline, time: the time cursor (None when the recording has no timeline).
        views: (name, view class) of every view the blueprint laid out.
        reports: "view: severity: summary" for every problem a view reported (empty when all drew).
    """

    path: Path
    timeline: str | None
    time: int | None
    views: list[tuple[str, str]] = field(default_factory=list)
    reports: list[str] = field(default_factory=list)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


try:  # loaded here, not in the forked child: the child only makes two system calls
    _LIBC = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True) if os.name == "posix" else None
except OSError:  # pragma: no cover
    _LIBC = None


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    os.setsid()
    if _LIBC is not None and hasattr(_LIBC, "prctl"):
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)  # Linux: the viewer dies with this process


def _stop(process: subprocess.Popen) -> None:
    if process.poll() is not None:
        return
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=5)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait(timeout=5)


@contextmanager
def headless_viewer(
    *, size: tuple[int, int] = ScreenshotConfig.size, timeout: float = 60.0, port: int | None = None
) -> Iterator[Any]:
    """A headless Rerun viewer on ``port`` (default a free one), as a connected ``ViewerClient``; stopped on exit.

    Raises:
        ValueError: no Vulkan, or the viewer exited or did not answer within ``timeout`` seconds.
    """
    from rerun.experimental import ViewerClient

    reason = vulkan_missing()
    if reason is not None:
        raise ValueError(f"the headless viewer needs Vulkan: {reason}")
    port = _free_port() if port is None else port
    command = [
        viewer_executable(),
        "--headless",
        "--port",
        str(port),
        "--hide-welcome-screen",
        "--window-size",
        f"{size[0]}x{size[1]}",
    ]
    deadline = time.monotonic() + timeout
    with tempfile.TemporaryFile("w+") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, preexec_fn=_die_with_parent)
        try:
            client = None
            while client is None:
                if process.poll() is not None:
                    log.seek(0)
                    text = log.read()
                    hint = " (no usable graphics adapter: install a Vulkan driver)" if "adapter" in text.lower() else ""
                    lines = " | ".join(text.strip().splitlines()[-3:])
                    raise ValueError(f"the headless viewer exited ({process.returncode}){hint}: {lines}")
                try:
                    client = ViewerClient(f"rerun+http://127.0.0.1:{port}/proxy")
                    client.get_state()
                except Exception:  # not listening yet (ConnectionError, or the bindings' own errors)
                    client = None
                    if time.monotonic() > deadline:
                        raise ValueError(f"the headless viewer did not answer within {timeout:g} s") from None
                    time.sleep(0.2)
            yield client
        finally:
            _stop(process)


def wait_loaded(client: Any, *, timeout: float) -> Any:
    """The viewer's state once nothing is loading any more and it holds a recording."""
    deadline = time.monotonic() + timeout
    while True:
        state = client.get_state()
        if not state.loading and state.recordings:
            return state
        if time.monotonic() > deadline:
            raise ValueError(f"the viewer did not finish loading within {timeout:g} s")
        time.sleep(0.2)


def _settled_screenshot(client: Any, *, timeout: float, pause: float = 0.5) -> bytes:
    """A screenshot once the picture stops changing: two in a row, ``pause`` seconds apart, alike. A
    fixed wait was too short on a loaded machine (the software renderer had not painted every view)."""
    deadline = time.monotonic() + timeout
    time.sleep(pause)
    previous = client.take_screenshot()
    while True:
        time.sleep(pause)
        png = client.take_screenshot()
        if png == previous or time.monotonic() > deadline:
            return png
        previous = png


def screenshot(recording: Path, out: Path, *, config: ScreenshotConfig | None = None) -> Screenshot:
    """Save a PNG of the viewer showing ``recording`` with its default blueprint.

    Args:
        config: the window size, time cursor and timeout (default :class:`ScreenshotConfig`'s).

    Raises:
        ValueError: no .rrd, no Vulkan, or the viewer failed or timed out.
    """
    config = config or ScreenshotConfig()
    size, at, timeout = config.size, config.at, config.timeout
    recording, out = Path(recording).resolve(), Path(out)
    if not recording.is_file():
        raise ValueError(f"{recording} does not exist")
    check_output_file(out, flag="out")
    with headless_viewer(size=size, timeout=timeout) as client:
        client.open(str(recording))
        state = wait_loaded(client, timeout=timeout)
        current = next((r for r in state.recordings if r.store_id == state.active_recording), state.recordings[0])
        timeline, value = at if at is not None else (current.current_timeline, None)
        if timeline is not None:
            if value is None:
                value = next((t.end for t in current.timelines if t.name == timeline), None)
            assert value is not None, "the viewer lists the timeline it shows"
            client.set_time(timeline, sequence=int(value), play_state="paused")
        png = _settled_screenshot(client, timeout=timeout)
        state = client.get_state()
    if not png:
        raise ValueError("the viewer returned an empty screenshot")
    with replace_when_complete(output_file(out, flag="out")) as stream:  # missing folders are made
        stream.write(png)
    views = [(v.name, v.view_class) for v in state.views]
    reports = [f"{v.name}: {r.severity}: {r.summary}" for v in state.views for r in v.reports]
    return Screenshot(out, timeline, None if value is None else int(value), views, reports)


def colour_pixels(png: Path, rgb: tuple[int, int, int], *, tolerance: int = 60) -> int:
    """How many pixels of ``png`` lie within ``tolerance`` (per channel, shading included) of ``rgb``."""
    from PIL import Image

    with Image.open(png) as image:
        pixels = np.asarray(image.convert("RGB"), dtype=np.int32)
    return int((np.abs(pixels - np.array(rgb)).max(axis=-1) <= tolerance).sum())
