"""Flags made from config dataclasses (relvox.options): round trip, presets, --config files, one-line errors."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from relvox.options import add_options, config_flags, option, parse_config, read_config, write_config


@dataclass(frozen=True)
class Inner:
    rate: float = option(0.5, help="a rate", minimum=0, maximum=1)
    size: tuple[int, int] = option((2, 3), help="a size", minimum=1)
    hidden: int = 7  # no help: not a flag, but in the JSON config

    def __post_init__(self) -> None:
        if self.hidden < 0:
            raise ValueError(f"hidden must be >= 0, got {self.hidden}")


@dataclass(frozen=True)
class Outer:
    mode_name: Literal["fast", "slow"] = option("fast", help="the mode")
    count: int = option(3, help="a count", minimum=1, aliases=("--number",))
    verbose: bool = option(False, help="say more")
    kinds: tuple[str, ...] = option(("a", "b"), help="kinds", choices=("a", "b", "c"))
    where: Path | None = option(None, help="a path")
    seeds: tuple[int, ...] = option(
        (0, 1), help="seeds 0..N-1", parse=lambda text: tuple(range(int(text))), show=lambda seeds: [str(len(seeds))]
    )
    inner: Inner = field(default_factory=Inner)


PRESETS = {"big": Outer(count=30, inner=Inner(rate=0.9))}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="demo", exit_on_error=False)
    parser.add_argument("--preset", choices=sorted(PRESETS))
    add_options(parser, Outer)
    return parser


def _parse(*argv: str) -> Outer:
    args = _parser().parse_args(list(argv))
    return parse_config(Outer, args, base=PRESETS[args.preset] if args.preset else None)


def test_flags_round_trip_a_config():
    config = Outer(
        mode_name="slow", count=9, verbose=True, kinds=("c",), where=Path("x/y"), seeds=(0, 1, 2), inner=Inner(0.25, (4, 5))
    )
    words = config_flags(config)
    assert words[:4] == ["--mode-name", "slow", "--count", "9"] and "--verbose" in words
    assert _parse(*words) == config
    assert _parse() == Outer()
    assert _parse(*config_flags(Outer())) == Outer()
    assert "--no-verbose" in config_flags(Outer())


def test_an_explicit_flag_overrides_a_preset_and_a_config_file(tmp_path):
    assert _parse("--preset", "big") == PRESETS["big"]
    assert _parse("--preset", "big", "--rate", "0.1", "--number", "4") == Outer(count=4, inner=Inner(rate=0.1))
    path = tmp_path / "config.json"
    write_config(Outer(count=5, inner=Inner(hidden=11)), path)
    assert read_config(Outer, path) == Outer(count=5, inner=Inner(hidden=11))
    assert _parse("--config", str(path), "--verbose") == Outer(count=5, verbose=True, inner=Inner(hidden=11))


def test_help_shows_the_defaults():
    text = _parser().format_help()
    assert "the mode (default fast)" in text and "--verbose, --no-verbose" in text and "a size (default 2 3)" in text
    assert "--count COUNT, --number COUNT" in text and "--hidden" not in text


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("count"), "missing key count"),
        (lambda d: d["inner"].pop("hidden"), "missing key inner.hidden"),
        (lambda d: d.update(extra=1), "unknown key extra"),
        (lambda d: d.update(count="3"), "count must be an integer, got '3'"),
        (lambda d: d.update(verbose=1), "verbose must be true or false"),
        (lambda d: d["inner"].update(size=[1]), "inner.size must be a list of 2 values"),
        (lambda d: d.update(mode_name="medium"), 'mode_name must be one of "fast", "slow"'),
        (lambda d: d["inner"].update(hidden=-1), "hidden must be >= 0"),
    ],
)
def test_a_bad_config_file_is_refused_in_one_line(tmp_path, edit, message):
    data = json.loads(json.dumps(dataclasses.asdict(Outer())))
    edit(data)
    path = tmp_path / "config.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="^--config .*config.json: ") as caught:
        read_config(Outer, path)
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_a_file_that_is_not_json_is_refused(tmp_path):
    path = tmp_path / "config.json"
    path.write_text("scenes: 3\n")
    with pytest.raises(ValueError, match="not a JSON file"):
        read_config(Outer, path)
    path.write_text("[1, 2]")
    with pytest.raises(ValueError, match="must be a JSON object"):
        read_config(Outer, path)
    with pytest.raises(ValueError, match="cannot read it"):
        read_config(Outer, tmp_path / "none.json")


def test_a_bad_value_is_refused_with_one_line(tmp_path):
    script = tmp_path / "cli.py"
    script.write_text(
        textwrap.dedent(
            """
            import argparse
            from dataclasses import dataclass
            from relvox.options import add_options, option

            @dataclass(frozen=True)
            class Config:
                rate: float = option(0.5, help="a rate", minimum=0, maximum=1)

            parser = argparse.ArgumentParser(prog="demo")
            add_options(parser, Config)
            parser.parse_args()
            """
        )
    )
    result = subprocess.run([sys.executable, str(script), "--rate", "2"], capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines()[-1] == "demo: error: argument --rate: must be <= 1, got 2"
    with pytest.raises(argparse.ArgumentError, match="invalid choice"):
        _parser().parse_args(["--mode-name", "medium"])


def test_a_required_field_must_be_given():
    @dataclass(frozen=True)
    class Needs:
        name: str = option(help="a name")

    parser = argparse.ArgumentParser()
    add_options(parser, Needs)
    with pytest.raises(ValueError, match=r"give --name \(or --config FILE\)"):
        parse_config(Needs, parser.parse_args([]))
    assert parse_config(Needs, parser.parse_args(["--name", "x"])) == Needs("x")


@dataclass(frozen=True)
class Plan:
    steps: dict[str, tuple[int, ...]] = field(default_factory=lambda: {"a": (1, 2)})
    names: tuple[str, ...] = option((), help="names")


def test_a_dict_of_typed_values_and_a_config_inside_another_file_are_read(tmp_path):
    path = tmp_path / "plan.json"
    write_config(Plan(steps={"b": (3,)}), path)
    assert read_config(Plan, path) == Plan(steps={"b": (3,)})  # the lists read back as tuples
    path.write_text(json.dumps({"steps": {"b": ["3"]}, "names": []}))
    with pytest.raises(ValueError, match=r"steps\.b\[0\] must be an integer, got '3'"):
        read_config(Plan, path)
    path.write_text(json.dumps({"result": 1, "config": {"steps": {}, "names": ["x"]}}))
    assert read_config(Plan, path, unwrap=lambda data: data["config"]) == Plan(steps={}, names=("x",))
    parser = argparse.ArgumentParser()
    add_options(parser, Plan)
    assert "names" in parser.format_help() and "(default" not in parser.format_help()  # no default of an empty tuple
