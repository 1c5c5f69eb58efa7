"""Hostile config files (issue 12, item 8): every one is a ``ConfigError`` with a line (``npgmv``
exits 2, no traceback), never a YAML reader traceback or a 30-second alias expansion."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from experiments import cli
from experiments.config import ConfigError, load_config, load_yaml
from experiments.config.loader import MAX_DEPTH, MAX_NODES

ROOT = Path(__file__).resolve().parents[1]


def _bomb(levels: int = 9, width: int = 9) -> str:
    """``a: &a [x, ...]``, ``b: &b [*a, *a, ...]``, ...: width**levels values from ~1 KB."""
    lines = ["a: &a [" + ", ".join(["x"] * width) + "]"]
    names = "abcdefghijklmnopqrstuvwxyz"
    for prev, cur in zip(names, names[1:levels], strict=False):
        lines.append(f"{cur}: &{cur} [" + ", ".join([f"*{prev}"] * width) + "]")
    return "\n".join(lines) + "\n"


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    err = capsys.readouterr().err
    return e.value.code, err


def test_binary_bytes_file_exits_2_with_the_offset(tmp_path, capsys):
    """The reproducer ``00 01 02 ff``: not UTF-8 (0xff), reported at its offset."""
    path = tmp_path / "bin.yaml"
    path.write_bytes(bytes([0x00, 0x01, 0x02, 0xFF]))
    code, err = _cli(["check", str(path)], capsys)
    assert code == 2 and "Traceback" not in err
    assert "expected a UTF-8 text file, got undecodable bytes at offset 3" in err
    # valid UTF-8 holding characters YAML forbids: the YAML reader's error, not its traceback
    path.write_bytes(b"seed: 1\n\x00\x01\x02")
    code, err = _cli(["check", str(path)], capsys)
    assert code == 2 and "Traceback" not in err
    assert "invalid YAML: unacceptable character #x0000 at offset 8" in err


def test_alias_bomb_is_refused_at_once():
    """Nine levels of nine aliases (9**9 ~ 3.9e8 values) are refused before any expansion: the
    expanded size is counted over the distinct nodes (memoised), in milliseconds."""
    text = _bomb(9, 9)
    assert len(text) < 1000
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=f"expands to more than {MAX_NODES} values") as e:
        load_yaml(text, "bomb.yaml")
    assert time.perf_counter() - t0 < 1.0
    assert str(e.value).startswith("bomb.yaml:1: ")


def test_aliases_within_the_budget_still_work():
    """Sharing a block with an anchor and aliases stays allowed (and is expanded)."""
    data, pos = load_yaml("w: &w {kp: 1.0, kd: [2, 3]}\na: *w\nb: [*w, *w]\n")
    assert data["a"] == data["b"][0] == data["b"][1] == {"kp": 1.0, "kd": [2, 3]}
    assert data["a"] is not data["w"]  # independent copies: editing one leaves the others
    assert pos[("b", 1)] == 1  # an alias reports the line of the block it names
    small_bomb = _bomb(4, 9)  # 9**4 = 6561 values: under the cap
    data, _ = load_yaml(small_bomb)
    assert len(data["d"]) == 9 and len(data["d"][0][0][0]) == 9


@pytest.mark.parametrize(
    ("text", "line", "message"),
    [
        ("a: !!int abc\n", 1, "a: invalid YAML: cannot read 'abc' as int"),
        ("a: 1\nb: !!float x\n", 2, "b: invalid YAML: cannot read 'x' as float"),
        ("a: " + "1" * 5000 + "\n", 1, "a: invalid YAML: cannot read '1111"),
        ("a:\n  b: !!binary aGVsbG8=\n", 2, "a.b: unsupported YAML tag !!binary"),
        ("a: !!set {x, y}\n", 1, "a: unsupported YAML tag !!set"),
        ("a: !!omap [x: 1]\n", 1, "a: unsupported YAML tag !!omap"),
        ("a: !!python/object:os.system x\n", 1, "a: unsupported YAML tag !!python/object"),
        ("a: !!timestamp 2001-12-14\n", 1, "a: unsupported YAML tag !!timestamp"),
        ("a: &x [1, *x]\n", 1, "a[1]: recursive YAML alias"),
        ("a: {<<: 3}\n", 1, "invalid YAML: while constructing a mapping"),
        ("a:\t1\n", 1, "invalid YAML: "),
        ("a: [1, 2\nb: 3\n", 2, "invalid YAML: "),
        ("? [1, 2]\n: 3\n", 1, "mapping keys must be scalars"),
    ],
)
def test_reader_errors_are_config_errors_with_a_line(text, line, message):
    with pytest.raises(ConfigError) as e:
        load_yaml(text, "f.yaml")
    got = str(e.value)
    assert got.startswith(f"f.yaml:{line}: ") and message in got, got


def test_deep_nesting_is_refused():
    for depth in (MAX_DEPTH + 1, 5000):  # ours, and past Python's recursion limit in PyYAML
        text = "a: " + "[" * depth + "]" * depth + "\n"
        with pytest.raises(ConfigError, match="nested too deeply"):
            load_yaml(text, "deep.yaml")
    data, _ = load_yaml("a: " + "[" * 20 + "]" * 20 + "\n")
    assert data["a"] == [[[[[[[[[[[[[[[[[[[[]]]]]]]]]]]]]]]]]]]]


def test_dates_stay_strings_and_the_schema_names_them(tmp_path):
    """An unquoted date is the string it looks like (not a ``datetime`` the schema would meet
    in a float field); the schema then says what it expected."""
    data, _ = load_yaml("a: 2024-01-31\nb: 2001-13-45\n")
    assert data == {"a": "2024-01-31", "b": "2001-13-45"}
    src = (ROOT / "configs" / "robot_arm.yaml").read_text()
    path = tmp_path / "date.yaml"
    path.write_text(src.replace("seed: 0", "seed: 2024-01-31", 1))
    with pytest.raises(ConfigError, match=r"date\.yaml:\d+: seed: expected int"):
        load_config(path)
