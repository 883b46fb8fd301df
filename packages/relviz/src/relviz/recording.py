"""Rerun recording streams with deterministic identities, and where they go (file, web viewer, native viewer).

A recording's id is derived from the digest of its input files and the options that shape it, and the
wall-clock ``log_time`` timeline and the start-time property are switched off, so two runs of the same
command give recordings with the same id and the same contents (Rerun's row and chunk ids, and the
blueprint's ids, are still random: compare contents, see :mod:`relviz.readback`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import socket
import sys
import time
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import rerun as rr

from relsim.files import replace_file
from relvox.argtypes import output_file
from relvox.options import option

#: How long a spawned viewer may take to accept everything logged [s].
_FLUSH_SECONDS = 120.0


@dataclass(frozen=True)
class Output:
    """Where a recording goes: exactly one of ``save``, ``serve_web`` and ``spawn``.

    Attributes:
        save: write an .rrd file (no display needed); written as ``<name>.tmp`` and renamed when complete.
        serve_web: serve the web viewer over HTTP (``web_port``) and the data over gRPC (``grpc_port``) until
            interrupted, for a browser on this or (through an SSH tunnel) another machine.
        spawn: stream to a native viewer on this machine (needs a display): one already listening on
            ``grpc_port`` is reused, else one is started.
        server_memory_limit: how much the gRPC server of ``serve_web`` buffers for late viewers.
    """

    save: Path | None = None
    serve_web: bool = False
    spawn: bool = False
    web_port: int = option(9090, help="HTTP port of --serve-web", minimum=1, maximum=65535)
    grpc_port: int = option(
        9876,
        help="data port of --serve-web, and the viewer's port for --spawn (a viewer already there is reused)",
        minimum=1,
        maximum=65535,
    )
    server_memory_limit: str = "25%"

    def __post_init__(self) -> None:
        chosen = (self.save is not None) + self.serve_web + self.spawn
        if chosen != 1:
            raise ValueError("choose exactly one output: --save FILE.rrd, --serve-web or --spawn")
        if self.save is not None and Path(self.save).suffix != ".rrd":
            raise ValueError(f"--save {self.save}: the file name must end in .rrd")


def file_digest(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def recording_id(kind: str, files: Sequence[Path], options: dict[str, Any]) -> str:
    """``<kind>-<24 hex>``: a digest of the input files' bytes and of ``options`` (JSON-serialisable)."""
    digest = hashlib.sha256(kind.encode())
    for path in files:
        digest.update(file_digest(Path(path)).encode())
    digest.update(json.dumps(options, sort_keys=True, default=str).encode())
    return f"{kind}-{digest.hexdigest()[:24]}"


def viewer_executable() -> str:
    """The Rerun viewer binary of the installed rerun-sdk wheel (or ``rerun`` on PATH)."""
    try:
        import rerun_cli

        bundled = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if bundled.is_file():
            return str(bundled)
    except ImportError:  # pragma: no cover - the wheel always ships it
        pass
    found = shutil.which("rerun")
    if found is None:
        raise ValueError("no Rerun viewer found: install rerun-sdk (it ships the viewer binary)")
    return found


def has_display() -> bool:
    """Whether a native window can open here (always on macOS and Windows; on Linux an X11 or Wayland display)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _listening(port: int, *, seconds: float) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port`` within ``seconds``."""
    deadline = time.monotonic() + seconds
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return True
        except OSError:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.2)


def web_url(host: str, web_port: int, grpc_port: int) -> str:
    """The address that opens the web viewer on ``host`` connected to the gRPC server there."""
    proxy = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"


class Recording:
    """A context manager around one :class:`rerun.RecordingStream` and its sink.

    ``with Recording("relviz-pairs", rid, output, blueprint, name=...) as stream: stream.log(...)``. On a
    clean exit the data is flushed, a saved file is moved into place, and a web server keeps serving
    until Ctrl-C; on an error the temporary file is removed.
    """

    def __init__(self, application: str, rid: str, output: Output, blueprint: Any, *, name: str) -> None:
        self.application, self.rid, self.output, self.blueprint, self.name = application, rid, output, blueprint, name
        self.stream: rr.RecordingStream | None = None
        self._temporary: Path | None = None

    def __enter__(self) -> rr.RecordingStream:
        output = self.output
        if output.spawn and not has_display():
            raise ValueError(
                "--spawn needs a display (DISPLAY and WAYLAND_DISPLAY are unset): use --save FILE.rrd or --serve-web"
            )
        stream = rr.RecordingStream(self.application, recording_id=self.rid, send_properties=False)
        stream.set_log_time_enabled(False)
        if output.save is not None:
            target = output_file(Path(output.save), flag="--save")  # missing folders are made
            self._temporary = target.with_name(target.name + ".tmp")
            self._temporary.unlink(missing_ok=True)
            stream.save(self._temporary, default_blueprint=self.blueprint)
        elif output.spawn:
            rr.spawn(
                port=output.grpc_port, executable_path=viewer_executable(), default_blueprint=self.blueprint, recording=stream
            )
            if not _listening(output.grpc_port, seconds=5.0):
                stream.disconnect()
                raise ValueError(
                    f"the native viewer did not start (nothing listens on port {output.grpc_port}; no usable display?): "
                    "use --save FILE.rrd or --serve-web"
                )
        else:
            uri = stream.serve_grpc(
                grpc_port=output.grpc_port, default_blueprint=self.blueprint, server_memory_limit=output.server_memory_limit
            )
            rr.serve_web_viewer(web_port=output.web_port, open_browser=False, connect_to=uri)
            print(f"relviz: serving the web viewer: {web_url('localhost', output.web_port, output.grpc_port)}", flush=True)
            print(
                f"relviz: from another machine: ssh -L {output.web_port}:localhost:{output.web_port} "
                f"-L {output.grpc_port}:localhost:{output.grpc_port} <this host>, then open the address above there",
                flush=True,
            )
        stream.send_recording_name(self.name)
        self.stream = stream
        return stream

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None) -> None:
        stream = self.stream
        if stream is None:
            return
        try:
            stream.flush(timeout_sec=_FLUSH_SECONDS if self.output.spawn else 1e38)
            if kind is None and self.output.serve_web:
                try:  # the message inside: a Ctrl-C right after it is the ordinary way to stop too
                    print("relviz: all data is logged; press Ctrl-C to stop serving", flush=True)
                    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # a background job, as shells start them
                        print(f"relviz: this process ignores Ctrl-C (SIGINT); stop it with `kill {os.getpid()}`", flush=True)
                    while True:
                        time.sleep(3600)
                except KeyboardInterrupt:
                    pass
        finally:
            stream.disconnect()
            if self._temporary is not None:
                if kind is None:
                    assert self.output.save is not None, "a temporary file is made only for --save"
                    replace_file(self._temporary, Path(self.output.save))
                else:
                    self._temporary.unlink(missing_ok=True)
