"""Property: a randomly corrupted copy of every shipped config makes ``npgmv`` exit 0 or 2 with
``npgmv: error:`` lines, never a traceback (issue 12).

Corruptions (fixed seeds, 30 per config): on the text, delete / duplicate / swap a line, truncate
the file, insert random bytes, overwrite a character with YAML syntax; on the data, delete a key,
replace a value by another type, an out-of-range or non-finite number or a garbage string, or a
block by a scalar. Every corrupted file goes through ``npgmv check`` in this process; two go
through ``npgmv run`` (tiny duration) in a subprocess.
"""

from __future__ import annotations

import copy
import os
import random
import subprocess
import sys
import traceback
import zlib
from pathlib import Path

import pytest
import yaml

from experiments import cli

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(
    [*ROOT.glob("configs/*.yaml"), *ROOT.glob("examples/*.yaml"), *ROOT.glob("examples/*/*.yaml")]
)
PER_CONFIG = int(os.environ.get("NPGMV_CORRUPTIONS", "30"))

_GARBAGE = ["", "abc", "1e", "[", "{a: 1", "nan", "-", "∞", "0x", "None", "True", "@@", "é" * 3]
_NUMBERS = [-1, 0, -1.0e300, 1.0e300, float("nan"), float("inf"), -float("inf"), 10**30, 0.5]
_SYNTAX = [":", "[", "]", "{", "}", "&", "*", "!", "\t", "'", '"', "#", "-", ",", "|", ">", "%"]


def _paths(data, loc=()):
    """Every (path, value) in a plain data tree."""
    yield loc, data
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _paths(v, loc + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _paths(v, loc + (i,))


def _set(data, loc, value):
    cur = data
    for k in loc[:-1]:
        cur = cur[k]
    if value is _DELETE:
        del cur[loc[-1]]
    else:
        cur[loc[-1]] = value


_DELETE = object()


def _other_value(rng: random.Random, old):
    kind = rng.choice(["type", "number", "garbage"])
    if kind == "number":
        return rng.choice(_NUMBERS)
    if kind == "garbage":
        return rng.choice(_GARBAGE)
    options = ["text", 1.5, 7, True, None, [1, 2], {"x": 1}, [], {}]
    return rng.choice([o for o in options if type(o) is not type(old)])


def corrupt(text: str, rng: random.Random) -> tuple[str | bytes, str]:
    """A corrupted copy of a YAML text and a description of what was done."""
    lines = text.splitlines(keepends=True)
    how = rng.choice(
        ["del_line", "dup_line", "swap_lines", "truncate", "bytes", "syntax"]
        + ["del_key", "value", "value", "value", "block"]
    )
    if how in ("del_key", "value", "block"):
        data = yaml.safe_load(text)
        items = [(p, v) for p, v in _paths(data) if p]
        if how == "del_key":
            items = [(p, v) for p, v in items if isinstance(p[-1], str)]
        elif how == "block":
            items = [(p, v) for p, v in items if isinstance(v, (dict, list))]
        else:
            items = [(p, v) for p, v in items if not isinstance(v, (dict, list))]
        loc, old = rng.choice(items)
        new = copy.deepcopy(data)
        value = _DELETE if how == "del_key" else _other_value(rng, old)
        _set(new, loc, value)
        what = "delete" if value is _DELETE else f"set to {value!r}"
        return yaml.safe_dump(new, sort_keys=False), f"{how}: {loc} {what}"
    i = rng.randrange(len(lines))
    if how == "del_line":
        return "".join(lines[:i] + lines[i + 1 :]), f"delete line {i + 1}"
    if how == "dup_line":
        return "".join(lines[: i + 1] + lines[i:]), f"duplicate line {i + 1}"
    if how == "swap_lines":
        j = rng.randrange(len(lines))
        lines[i], lines[j] = lines[j], lines[i]
        return "".join(lines), f"swap lines {i + 1} and {j + 1}"
    raw = text.encode()
    k = rng.randrange(len(raw))
    if how == "truncate":
        return raw[:k], f"truncate at byte {k}"
    if how == "bytes":
        junk = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        return raw[:k] + junk + raw[k:], f"insert {junk!r} at byte {k}"
    ch = rng.choice(_SYNTAX)
    return raw[:k] + ch.encode() + raw[k + 1 :], f"overwrite byte {k} with {ch!r}"


def _write(path: Path, content) -> None:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")


def _check(path: Path, capsys) -> tuple[int, str]:
    try:
        code = cli.main(["check", str(path)])
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, err


def test_there_are_shipped_configs():
    assert len(SHIPPED) >= 5, SHIPPED


@pytest.mark.parametrize("config", SHIPPED, ids=lambda p: p.name)
def test_random_corruptions_never_traceback_through_check(config, tmp_path, capsys):
    text = config.read_text(encoding="utf-8")
    rng = random.Random(zlib.crc32(config.name.encode()))
    failures, codes = [], {0: 0, 2: 0}
    for n in range(PER_CONFIG):
        content, what = corrupt(text, rng)
        path = tmp_path / f"c{n:02d}.yaml"
        _write(path, content)
        try:
            code, err = _check(path, capsys)
        except Exception:  # noqa: BLE001 - the property under test
            failures.append(f"{what}: {traceback.format_exc(limit=3)}")
            continue
        if code not in codes:
            failures.append(f"{what}: exit {code}: {err[-500:]}")
            continue
        codes[code] += 1
        if code == 2:
            bad = [ln for ln in err.strip().splitlines() if not ln.startswith("npgmv: error: ")]
            if bad or not err.strip():
                failures.append(f"{what}: stderr {err[-500:]!r}")
    assert not failures, "\n".join(failures)
    assert codes[2] >= PER_CONFIG // 3  # the corruptions do break things


@pytest.mark.slow
def test_corrupted_configs_through_run_in_a_subprocess(tmp_path):
    """Two corruptions that still validate and two that do not, through the real ``npgmv run``
    (a 0.3 s scenario, the nominal plant): exit 0 or 2, never a traceback."""
    d = yaml.safe_load((ROOT / "configs" / "robot_arm_smooth.yaml").read_text())
    d["scenario"]["duration"] = 0.3
    d["scenario"]["reference"]["waypoints"] = [[[0.0, 0.0], [0.1, 20.0]], [[0.0, 0.0]]]
    d["output"].update(figures=False)
    base = yaml.safe_dump(d, sort_keys=False)
    rng = random.Random(12)
    picked = {0: [], 2: []}
    checked = tmp_path / "probe.yaml"
    for _ in range(200):  # pick by what `check` says, so both outcomes are exercised
        content, what = corrupt(base, rng)
        _write(checked, content)
        try:
            code = cli.main(["check", str(checked)])
        except SystemExit as e:
            code = e.code
        if code in picked and len(picked[code]) < 2:
            picked[code].append((content, what))
        if all(len(v) == 2 for v in picked.values()):
            break
    runs = [c for v in picked.values() for c in v]
    assert len(runs) == 4
    for n, (content, what) in enumerate(runs):
        path = tmp_path / f"run{n}.yaml"
        _write(path, content)
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "experiments.cli",
                "run",
                str(path),
                "--out",
                str(tmp_path / f"o{n}"),
            ],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=900,
        )
        assert r.returncode in (0, 2), f"{what}: {r.stderr[-3000:]}"
        assert "Traceback" not in r.stderr, f"{what}: {r.stderr[-3000:]}"


def _edited(tmp_path, edit) -> Path:
    d = yaml.safe_load((ROOT / "configs" / "robot_arm.yaml").read_text())
    edit(d)
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def test_profile_entry_of_another_type_exits_2(tmp_path, capsys):
    path = _edited(tmp_path, lambda d: d["controllers"]["npgmv"]["profile"][1].__setitem__(1, None))
    code, err = _check(path, capsys)
    assert code == 2 and "controllers.npgmv.profile[1]" in err


def test_unknown_key_with_a_quote_exits_2(tmp_path, capsys):
    path = _edited(tmp_path, lambda d: d["plant"]["params"].__setitem__("l'1", 1.0))
    code, err = _check(path, capsys)
    assert code == 2 and "unknown key" in err
