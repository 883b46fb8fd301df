"""Processes and concurrency: workers die with their parent, two runs never write one dataset, a forced
rewrite keeps the old file until the new one is complete, the batching is the same on every machine."""

import errno
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from relsim.batches import write_batches
from relsim.cli import build_parser
from relsim.config import CPU_BATCHES, RecordConfig, default_worlds
from relsim.datasets.check import check_dataset
from relsim.datasets.format import PAIR_FORMAT
from relsim.files import write_lock
from relvox.options import given_options

FAST_FLAGS = ["--no-adaptive", "--move-time", "0.1", "--hold-time", "0.1", "--no-progress"]


def children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the process table from /proc (Linux)")
def test_workers_exit_when_the_parent_is_killed(tmp_path):
    out = tmp_path / "orphans.mcap"
    command = [sys.executable, "-m", "relsim", "record", str(out), "--scenes", "400", "--worlds", "1", "--workers", "2"]
    process = subprocess.Popen([*command, *FAST_FLAGS], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    started: set[int] = set()
    try:
        deadline = time.monotonic() + 240
        # Wait until both workers have simulated (so they are set up, mid-run, holding the result pipe).
        while time.monotonic() < deadline and process.poll() is None:
            started.update(children(process.pid))
            if len(started) >= 2 and out.exists() and out.stat().st_size > 20_000:
                break
            time.sleep(0.2)
        assert process.poll() is None, process.stderr.read().decode()
        started.update(children(process.pid))  # the workers and multiprocessing's resource tracker
        assert len(started) >= 2
        process.kill()  # SIGKILL: the parent runs no cleanup at all
        process.wait()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(alive(pid) for pid in started):
            time.sleep(0.2)
        assert not [pid for pid in started if alive(pid)]
    finally:
        process.stderr.close()
        for pid in started:  # only if the test failed: do not leave them running
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_second_run_on_the_same_dataset_is_refused(tmp_path, reference):
    path = tmp_path / "locked.mcap"
    reference.write(path)
    with write_lock(path):  # as a concurrent `relsim record --resume` holds it
        with pytest.raises(ValueError, match=rf"another run \(process {os.getpid()}\) is writing"):
            reference.write(path, resume=True)
    assert not path.with_name(path.name + ".lock").exists()
    assert reference.write(path, resume=True).computed == 0 and check_dataset(path).ok


def test_force_keeps_the_old_file_until_the_new_one_is_complete(tmp_path, reference):
    path = tmp_path / "forced.mcap"
    reference.write(path)

    def failing(todo):
        yield from reference.compute(todo[:2])
        raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError):
        write_batches(
            path, format=PAIR_FORMAT, metadata=reference.metadata, batches=reference.batches, compute=failing, force=True
        )
    assert path.read_bytes() == reference.data  # the old file is untouched
    assert reference.write(path, force=True).computed == 12
    assert path.read_bytes() == reference.data and not list(tmp_path.glob("*.resume*"))


def test_an_interrupted_force_of_other_settings_is_finished_by_resume(tmp_path, reference):
    """Once neither settings could --resume after a killed --force: each refusal blamed the other file."""
    path = tmp_path / "forced.mcap"
    old = {**reference.metadata, "config": reference.metadata["config"].replace('"seed": 4', '"seed": 5')}
    assert old != reference.metadata
    write_batches(path, format=PAIR_FORMAT, metadata=old, batches=reference.batches, compute=reference.compute)
    before = path.read_bytes()
    done = []

    def failing(todo):
        for output in reference.compute(todo[:2]):
            done.append(output)
            yield output
        raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError):  # the new settings, --force, killed after two batches
        write_batches(
            path, format=PAIR_FORMAT, metadata=reference.metadata, batches=reference.batches, compute=failing, force=True
        )
    assert path.read_bytes() == before and [p.name for p in tmp_path.glob("*.resume*")] == ["forced.mcap.resume1"]
    with pytest.raises(
        ValueError, match=r"forced.mcap.resume1 \(an interrupted --force or resume of .*seed is 4 in the file, 5 now"
    ):
        write_batches(path, format=PAIR_FORMAT, metadata=old, batches=reference.batches, compute=reference.compute, resume=True)
    result = reference.write(path, resume=True)  # the forced run's settings: it is continued
    assert result.computed == 12 - 6 and path.read_bytes() == reference.data and not list(tmp_path.glob("*.resume*"))


def test_the_default_batching_does_not_depend_on_the_machine():
    """The worlds are in the config (the file's identity): --workers and the core count must not change them."""
    parser = build_parser()
    first = parser.parse_args(["record", "x.mcap", "--scenes", "60", "--workers", "1"])
    second = parser.parse_args(["record", "x.mcap", "--scenes", "60", "--workers", "7"])
    assert "worlds" not in given_options(RecordConfig, first) and "worlds" not in given_options(RecordConfig, second)
    assert default_worlds(60, "cpu") == -(-60 // CPU_BATCHES) == 4  # 15 batches, whatever the machine
    assert default_worlds(10**6, "cpu") == 1024 and default_worlds(60, "cuda:0") == 8192


def test_the_next_batch_is_computed_while_one_is_written(tmp_path, reference, monkeypatch):
    """The writer runs one batch behind on its own thread: the first batch's sync can only end once the
    second batch has been asked for (a serial writer would wait here for 10 s and fail)."""
    from relsim.datasets.writer import DatasetWriter

    second_asked = threading.Event()
    seen_by_first_sync = []
    plain_sync = DatasetWriter.sync

    def slow_sync(self):
        if threading.current_thread().name == "relsim-writer" and not seen_by_first_sync:  # not the header's sync
            seen_by_first_sync.append(second_asked.wait(timeout=10))
        plain_sync(self)

    def compute(todo):
        for number, output in enumerate(reference.compute(todo)):
            if number == 1:
                second_asked.set()
            yield output

    monkeypatch.setattr(DatasetWriter, "sync", slow_sync)
    path = tmp_path / "overlap.mcap"
    write_batches(path, format=PAIR_FORMAT, metadata=reference.metadata, batches=reference.batches, compute=compute)
    assert seen_by_first_sync == [True]
    assert path.read_bytes() == reference.data  # the same bytes as the serial writer made


def test_a_write_error_on_the_writer_thread_stops_the_run(tmp_path, reference, monkeypatch):
    from relsim.datasets.writer import DatasetWriter

    computed = []
    plain_sync = DatasetWriter.sync

    def failing_sync(self):
        if threading.current_thread().name == "relsim-writer":  # the batches' syncs; the header's works
            with self._guard():  # as a full disk fails inside the writer
                raise OSError(errno.ENOSPC, "No space left on device")
        plain_sync(self)

    def compute(todo):
        for output in reference.compute(todo):
            computed.append(output)
            yield output

    monkeypatch.setattr(DatasetWriter, "sync", failing_sync)
    with pytest.raises(ValueError, match="No space left on device; the batches written before are kept: .* rerun with --resume"):
        write_batches(
            tmp_path / "full.mcap", format=PAIR_FORMAT, metadata=reference.metadata, batches=reference.batches, compute=compute
        )
    assert len(computed) < len(reference.batches)  # it stopped; it did not compute every batch first
    assert all(t.name != "relsim-writer" for t in threading.enumerate())  # the writer thread has ended


@pytest.mark.skipif(sys.platform == "win32", reason="a SIGINT sent to this process")
def test_a_second_interrupt_while_the_writer_finishes_leaves_whole_batches(tmp_path, reference, monkeypatch):
    """Ctrl-C twice: the first stops the run, the second comes while the writer thread still writes the
    batches it was given. The file must not be closed under it: it holds whole batches, and resumes."""
    from relsim.datasets.writer import DatasetWriter

    plain_write = DatasetWriter.write_encoded

    def slow_write(self, index, data):
        time.sleep(0.1)  # a slow disk: the writer is busy when the interrupts come
        plain_write(self, index, data)

    def interrupted(todo):
        for number, output in enumerate(reference.compute(todo)):
            if number == 2:  # two batches handed over: one being written, one waiting
                threading.Timer(0.15, signal.raise_signal, (signal.SIGINT,)).start()
                raise KeyboardInterrupt
            yield output

    monkeypatch.setattr(DatasetWriter, "write_encoded", slow_write)
    path = tmp_path / "interrupted.mcap"
    with pytest.raises(KeyboardInterrupt):
        write_batches(path, format=PAIR_FORMAT, metadata=reference.metadata, batches=reference.batches, compute=interrupted)
    assert all(t.name != "relsim-writer" for t in threading.enumerate())
    monkeypatch.setattr(DatasetWriter, "write_encoded", plain_write)
    report = check_dataset(path)
    assert report.scenes == 6 and not report.damaged  # the two batches it was given, whole
    assert reference.write(path, resume=True).computed == 6 and path.read_bytes() == reference.data
