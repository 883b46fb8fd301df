"""A full disk and a read-only one, for real: tiny tmpfs mounts in a private mount namespace (``unshare``;
skipped where the system allows none). Every write ends in one message, and no good file is changed."""

import json
import shutil
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys, warnings
    from pathlib import Path
    from relsim.files import check_writable, check_writable_folder, replace_when_complete
    from relsim.batches import write_batches
    from relsim.datasets.format import PAIR_FORMAT, DatasetRecoveredWarning
    from relsim.datasets.reader import DatasetReader

    full, roomy, readonly, source = (Path(p) for p in sys.argv[1:5])
    with DatasetReader(source) as reader:
        metadata = {k: v for k, v in reader.metadata.items() if k != "schema_version"}
        encoded = dict(reader.iter_raw())
    batches = [range(i, i + 3) for i in range(0, 12, 3)]

    def compute(todo):
        for batch in todo:
            yield [(i, encoded[i]) for i in batch], {}

    def attempt(name, action):
        try:
            action()
            print(json.dumps([name, "ok", ""]))
        except ValueError as error:
            print(json.dumps([name, "ValueError", str(error)]))

    def write(path, **options):
        write_batches(path, format=PAIR_FORMAT, metadata=metadata, batches=batches, compute=compute, **options)

    attempt("dataset", lambda: write(full / "new.mcap"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetRecoveredWarning)
        with DatasetReader(full / "new.mcap") as partial:
            print(json.dumps(["partial", len(partial), partial.recovered]))
    (full / "new.mcap").unlink()
    write(roomy / "good.mcap")
    good = (roomy / "good.mcap").read_bytes()
    (roomy / "embeddings.npz").write_bytes(b"old")
    (roomy / "checkpoint.pt").write_bytes(b"old")
    filler = roomy / "filler"
    filler.write_bytes(b"x" * 256_000)  # all but about 16 KiB of the disk
    attempt("force", lambda: write(roomy / "good.mcap", force=True))
    print(json.dumps(["unchanged", (roomy / "good.mcap").read_bytes() == good]))
    print(json.dumps(["leftovers", sorted(p.name for p in roomy.iterdir() if ".resume" in p.name)]))

    def replace():
        with replace_when_complete(roomy / "embeddings.npz") as stream:
            stream.write(b"y" * 10_000_000)

    attempt("replace", replace)
    print(json.dumps(["unchanged", (roomy / "embeddings.npz").read_bytes() == b"old"]))
    print(json.dumps(["leftovers", sorted(p.name for p in roomy.iterdir() if p.name.endswith(".tmp"))]))
    import torch
    from relembed.config import PRESETS
    from relembed.checkpoint import new_run, save_checkpoint

    run = new_run(dataclasses.replace(PRESETS["cpu-small"], grid=35), fingerprint="")
    attempt("checkpoint", lambda: save_checkpoint(run, roomy / "checkpoint.pt"))
    print(json.dumps(["unchanged", (roomy / "checkpoint.pt").read_bytes() == b"old"]))
    attempt("read-only dataset", lambda: write(readonly / "x.mcap"))
    attempt("read-only run folder", lambda: check_writable_folder(readonly / "run", flag="--out"))
    attempt("read-only output", lambda: check_writable(readonly / "e.npz", flag="--out"))
    """
)


def namespace_prefix() -> list[str] | None:
    """The unshare command that gives a private mount namespace here, or None."""
    if shutil.which("unshare") is None:
        return None
    for prefix in (["unshare", "--mount"], ["unshare", "--user", "--map-root-user", "--mount"]):
        probe = subprocess.run(
            [*prefix, "sh", "-c", "mount -t tmpfs -o size=4k tmpfs /mnt 2>/dev/null || mount -t tmpfs -o size=4k tmpfs /tmp"],
            capture_output=True,
        )
        if probe.returncode == 0:
            return prefix
    return None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="tmpfs mounts in a mount namespace are Linux only")
def test_full_and_read_only_disks_give_messages_and_keep_good_files(tmp_path, reference):
    prefix = namespace_prefix()
    if prefix is None:
        pytest.skip("no private mount namespace here (unshare is missing or not permitted), so no small filesystem")
    source = tmp_path / "source.mcap"
    source.write_bytes(reference.data)
    folders = [tmp_path / name for name in ("full", "roomy", "readonly")]
    for folder in folders:
        folder.mkdir()
    (tmp_path / "script.py").write_text(SCRIPT)
    mounts = (
        f"mount -t tmpfs -o size=24k tmpfs {folders[0]} && mount -t tmpfs -o size=320k tmpfs {folders[1]} && "
        f"mount -t tmpfs -o ro,size=16k tmpfs {folders[2]} && "
        f'exec "{sys.executable}" {tmp_path / "script.py"} {" ".join(map(str, folders))} {source}'
    )
    result = subprocess.run([*prefix, "sh", "-c", mounts], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0 and "Traceback" not in result.stderr, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    outcomes = {line[0]: line[1:] for line in lines if line[0] not in ("unchanged", "partial", "leftovers")}
    for name in ("dataset", "force", "replace", "checkpoint"):
        kind, message = outcomes[name]
        assert kind == "ValueError" and "No space left on device" in message, (name, message)
    assert "rerun with --resume" in outcomes["dataset"][1]
    partial = next(line for line in lines if line[0] == "partial")
    assert partial[1] < 12 and partial[2]  # the synced batches survive, read as an unfinished recording
    assert [line[1] for line in lines if line[0] == "unchanged"] == [True, True, True]
    assert [line[1] for line in lines if line[0] == "leftovers"] == [[], []]  # no partial rewrite, no temporary file
    for name in ("read-only dataset", "read-only run folder", "read-only output"):
        kind, message = outcomes[name]
        assert kind == "ValueError" and "Read-only file system" in message, (name, message)
