"""The relvox command line."""

import subprocess
import sys

import numpy as np
import pytest

from relvox.argtypes import folders_removed_if_refused, output_file, output_folder
from relvox.cli import DemoConfig, build_parser, main


def test_demo_prints_what_it_did(capsys, tmp_path):
    out = tmp_path / "made" / "scene.npz"  # its folder is made
    assert main(["demo", "--objects", "3", "--seed", "2", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "scene: 3 objects" in text and "IoU" in text and "DiscreteRel" in text and "times:" in text
    saved = np.load(out)
    assert saved["truth"].shape == saved["sensed"].shape == (3, 100, 100, 50)


def test_demo_rejects_bad_input_without_a_traceback(capsys, tmp_path):
    assert main(["demo", "--objects", "50", "--out", str(tmp_path / "a" / "b" / "x.npz")]) == 2
    assert "could not place 50 objects" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # the folders made for --out are gone again
    (tmp_path / "file").write_text("")
    assert main(["demo", "--out", str(tmp_path / "file" / "x.npz")]) == 2
    assert "cannot make the folder" in capsys.readouterr().err
    result = subprocess.run([sys.executable, "-m", "relvox", "demo", "--noise", "-1"], capture_output=True, text=True)
    assert (
        result.returncode == 2 and "argument --noise: must be >= 0, got -1" in result.stderr and "Traceback" not in result.stderr
    )


def test_the_demo_flags_are_demo_config(flags_follow_config, capsys):
    parser = build_parser()
    words = flags_follow_config(parser, ["demo"], DemoConfig)
    assert words == "--objects 6 --seed 0 --noise 1.0 --cameras 5 --device cpu".split()
    for flag, value, message in (("--objects", "0", "must be >= 1"), ("--seed", "-1", "must be >= 0"), ("--noise", "x", "")):
        with pytest.raises(SystemExit):
            parser.parse_args(["demo", flag, value])
        assert f"argument {flag}: {message}" in capsys.readouterr().err.splitlines()[-1]


def test_a_refused_command_leaves_none_of_the_folders_it_made(tmp_path):
    kept = tmp_path / "kept"
    kept.mkdir()
    with pytest.raises(ValueError, match="refused"), folders_removed_if_refused():
        output_file(tmp_path / "a" / "b" / "c.npz", flag="--out")
        output_folder(tmp_path / "a" / "b" / "d" / "e", flag="--out-dir")
        output_folder(kept / "f", flag="--out-dir")
        output_folder(tmp_path / "g", flag="--out-dir")
        (tmp_path / "g" / "written").write_text("")
        raise ValueError("refused")
    # Folders there before, and those the command wrote into, stay; every other one it made is gone.
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")) == ["g", "g/written", "kept"]
    with folders_removed_if_refused():
        output_folder(tmp_path / "h" / "i", flag="--out-dir")
    assert (tmp_path / "h" / "i").is_dir()  # a command that succeeds keeps them
