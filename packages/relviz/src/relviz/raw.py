"""The raw route: a relsim MCAP file as Rerun itself reads it (``rerun mcap convert``), checked.

Rerun's importer reflects the protobuf schema (one message row per scene, the metadata record) and draws
no geometry. ``rerun mcap convert`` (0.41) exits 0 when it loaded nothing and hangs on a damaged chunk, so
the file is checked first, the converter runs under a timeout in its own process group, and its output
must hold exactly the file's scenes (docs/design/viewer.md).
"""

from __future__ import annotations

import os
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

from relsim.datasets.check import check_dataset
from relsim.files import replace_file
from relviz.pairs import open_pairs
from relviz.readback import read_recording
from relviz.recording import recording_id, viewer_executable
from relvox.argtypes import output_file

APPLICATION = "relviz-raw"
#: How long ``rerun mcap convert`` may run before it is stopped [s] (``relviz raw --timeout``).
CONVERT_TIMEOUT = 120.0


def scene_component(message_name: str) -> str:
    """The Rerun component Rerun's MCAP importer logs a scene message under (``relsim.v2.PairScene:message``)."""
    return f"{message_name}:message"


@dataclass(frozen=True)
class ConvertResult:
    """A finished conversion: the output file and the scenes it holds."""

    path: Path
    scenes: int


def run_bounded(command: list[str], *, timeout: float) -> subprocess.CompletedProcess:
    """Run ``command`` in its own process group; on timeout kill the whole group and raise ValueError."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.communicate()
        raise ValueError(f"`{' '.join(command[:3])}` did not finish within {timeout:g} s and was stopped") from None
    return subprocess.CompletedProcess(command, process.returncode, stdout, stderr)


def convert_mcap(path: Path, out: Path, *, timeout: float = CONVERT_TIMEOUT) -> ConvertResult:
    """Convert a relsim dataset to ``out`` (.rrd) with Rerun's own importer, and check the result."""
    path, out = Path(path), Path(out)
    with open_pairs(path, allow_damaged=False) as reader:
        expected = len(reader)
        component = scene_component(reader.format.message_name_of(reader.schema_version) or reader.format.message_name)
    report = check_dataset(path)  # every record, CRCs included: the converter must never see a damaged chunk
    if not report.ok:
        raise ValueError(f"{path} is damaged: {'; '.join(report.problems[:2])} (`relsim check {path}` lists it all)")
    if expected == 0:
        raise ValueError(f"{path} holds no scenes: nothing to convert")
    temporary = output_file(out, flag="--save").with_name(out.name + ".tmp")  # missing folders are made
    temporary.unlink(missing_ok=True)
    rid = recording_id("raw", [path], {})
    command = [
        viewer_executable(),
        "mcap",
        "convert",
        str(path),
        "-o",
        str(temporary),
        "--application-id",
        APPLICATION,
        "--recording-id",
        rid,
    ]
    try:
        result = run_bounded(command, timeout=timeout)
        if result.returncode != 0:
            tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
            raise ValueError(f"rerun mcap convert failed (exit {result.returncode}): {' | '.join(tail)}")
        if not temporary.is_file() or temporary.stat().st_size == 0:
            raise ValueError("rerun mcap convert exited 0 but wrote nothing")
        contents = read_recording(temporary)
        scenes = len(contents.rows("/relsim/scenes", component))
        if scenes != expected:
            raise ValueError(f"rerun mcap convert exited 0 but loaded {scenes} of the {expected} scenes of {path}")
        replace_file(temporary, out)
    finally:
        temporary.unlink(missing_ok=True)
    return ConvertResult(out, scenes)
