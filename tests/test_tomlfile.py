"""The shared TOML -> dataclass loader: keys, types, finiteness, ranges, and files that are no TOML at all."""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

import pytest

from tello_npe.tomlfile import dataclass_from_table, read_toml, table_values, within


class Bad(ValueError):
    pass


@dataclass(frozen=True)
class Window:
    after_s: float = field(default=0.0, metadata=within(0, 3600, "s"))


@dataclass(frozen=True)
class Thing:
    size: float = field(metadata=within(0.01, 5.0, "m"))
    count: int = field(default=1, metadata=within(1, None))
    margin: float = field(default=0.0, metadata=within(None, 2))
    rate: float = field(default=0.5, metadata=within(0, 1))
    yaw: float = field(default=0.0, metadata=within(-180, 180, "deg", degrees=True))
    heading: float | None = field(default=None, metadata=within(-180, 180, "deg", degrees=True))
    color: tuple[float, float, float] | None = field(default=None, metadata=within(0, 1))
    names: tuple[str, ...] = ()
    mode: str = field(default="stall", metadata={"choices": ("stall", "repeat")})
    on: bool = False
    window: Window | None = None
    parts: dict[str, Window] = field(default_factory=dict)
    raw: dict = field(default_factory=dict)
    items: list = field(default_factory=list)


def refusal(table: dict, where: str = "[thing] ") -> str:
    with pytest.raises(Bad) as e:
        dataclass_from_table(Thing, table, "t.toml", where, Bad)
    message = str(e.value)
    assert "\n" not in message
    return message


def test_a_good_table_reads_with_conversions():
    t = dataclass_from_table(Thing, {"size": 2, "count": 3, "yaw_deg": 90, "heading_deg": -45, "color": [1, 0, 0.5],
                                     "names": ["a", "b"], "mode": "repeat", "on": True, "window": {"after_s": 4},
                                     "parts": {"x": {}, "y": {"after_s": 1}}, "raw": {"k": "v"}, "items": [1]},
                             "t.toml", "[thing] ", Bad)
    assert t.size == 2.0 and isinstance(t.size, float) and t.count == 3
    assert t.yaw == pytest.approx(math.pi / 2) and t.heading == pytest.approx(-math.pi / 4)
    assert t.color == (1.0, 0.0, 0.5) and t.names == ("a", "b") and t.mode == "repeat" and t.on
    assert t.window == Window(4.0) and t.parts == {"x": Window(), "y": Window(1.0)}
    assert t.raw == {"k": "v"} and t.items == [1]
    assert dataclass_from_table(Thing, {"count": 7}, "t.toml", base=Thing(size=1.0)) == Thing(size=1.0, count=7)


def test_an_unknown_key_is_named_with_a_suggestion():
    assert refusal({"size": 1, "cuont": 2}) == "t.toml: [thing] unknown key 'cuont' (did you mean 'count'?)"
    assert refusal({"size": 1, "zzz": 2}) == "t.toml: [thing] unknown key 'zzz'"
    assert refusal({"size": 1, "yaw": 2}) == ("t.toml: [thing] key 'yaw': angles in config files are degrees, "
                                              "write 'yaw_deg'")


def test_an_unknown_key_is_named_before_a_missing_one():
    assert refusal({"sise": 1}) == "t.toml: [thing] unknown key 'sise' (did you mean 'size'?)"
    assert refusal({}) == "t.toml: [thing] key 'size' is missing"
    assert refusal({}, "") == "t.toml: key 'size' is missing"


@pytest.mark.parametrize("table, message", [
    ({"size": "1"}, "key 'size' must be a number, got '1'"),
    ({"size": True}, "key 'size' must be a number, got True"),
    ({"size": 1, "count": 2.0}, "key 'count' must be a whole number, got 2.0"),
    ({"size": 1, "count": False}, "key 'count' must be a whole number, got False"),
    ({"size": 1, "on": 1}, "key 'on' must be true or false, got 1"),
    ({"size": 1, "mode": 3}, "key 'mode' must be a string, got 3"),
    ({"size": 1, "mode": "melt"}, "key 'mode' must be one of stall, repeat, got 'melt'"),
    ({"size": 1, "color": [1, 0]}, "key 'color' must be 3 numbers within 0..1, got [1, 0]"),
    ({"size": 1, "color": "red"}, "key 'color' must be 3 numbers within 0..1, got 'red'"),
    ({"size": 1, "names": ["a", 2]}, "key 'names' must be a list of strings, got ['a', 2]"),
    ({"size": 1, "window": 3}, "key 'window' must be a table, got 3"),
    ({"size": 1, "raw": [1]}, "key 'raw' must be a table, got [1]"),
    ({"size": 1, "items": {}}, "key 'items' must be an array, got {}"),
    ({"size": 1, "parts": {"x": 2}}, "[thing.parts] key 'x' must be a table, got 2"),
])
def test_a_value_of_the_wrong_type_is_refused(table, message):
    assert refusal(table) == f"t.toml: [thing] {message}".replace("[thing] [thing.parts]", "[thing.parts]")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_a_number_that_is_not_finite_is_refused(value):
    assert refusal({"size": value}) == f"t.toml: [thing] key 'size' must be a finite number, got {value!r}"
    assert "must be 3 numbers within 0..1" in refusal({"size": 1, "color": [0, value, 0]})


@pytest.mark.parametrize("table, message", [
    ({"size": 0}, "key 'size' must be within 0.01..5 m, got 0"),
    ({"size": 5.5}, "key 'size' must be within 0.01..5 m, got 5.5"),
    ({"size": 1, "count": 0}, "key 'count' must be >= 1, got 0"),
    ({"size": 1, "margin": 3}, "key 'margin' must be <= 2, got 3"),
    ({"size": 1, "rate": 1.5}, "key 'rate' must be within 0..1, got 1.5"),
    ({"size": 1, "yaw_deg": 200}, "key 'yaw_deg' must be within -180..180 deg, got 200"),
    ({"size": 1, "color": [0, 1.2, 0]}, "key 'color' must be 3 numbers within 0..1, got [0, 1.2, 0]"),
])
def test_a_value_outside_its_range_is_refused(table, message):
    assert refusal(table) == f"t.toml: [thing] {message}"


def test_the_range_ends_are_allowed():
    assert dataclass_from_table(Thing, {"size": 0.01, "rate": 1, "yaw_deg": -180}, "t.toml").rate == 1.0
    assert dataclass_from_table(Thing, {"size": 5}, "t.toml").size == 5.0


def test_a_sub_table_is_named_by_its_path():
    assert refusal({"size": 1, "window": {"after_s": -1}}) == ("t.toml: [thing.window] key 'after_s' must be within "
                                                               "0..3600 s, got -1")
    assert refusal({"size": 1, "window": {"after": 1}}) == ("t.toml: [thing.window] unknown key 'after' (did you "
                                                            "mean 'after_s'?)")
    assert refusal({"size": 1, "parts": {"p": {"after_s": math.nan}}}) == (
        "t.toml: [thing.parts.p] key 'after_s' must be a finite number, got nan")
    assert refusal({"size": 1, "window": {"after_s": -1}}, "") == ("t.toml: [window] key 'after_s' must be within "
                                                                   "0..3600 s, got -1")


def test_without_metadata_the_types_alone_are_checked():
    @dataclass
    class Plain:
        x: float = 0.0
        n: int = 0

    assert table_values(Plain, {"x": -1e300, "n": -5}, "p.toml") == {"x": -1e300, "n": -5}


# ------------------------------------------------------------------ read_toml


def test_files_that_are_no_toml_give_one_line_with_the_path(tmp_path):
    cases = {
        "binary.toml": b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR",
        "latin1.toml": 'name = "Caf\xe9"\n'.encode("latin-1"),
        "deep.toml": b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n",
        "deep_tables.toml": b"a = " + b"{b = " * 3000 + b"1" + b"}" * 3000 + b"\n",
        "bad.toml": b"name = \n",
    }
    deep = "not valid TOML: nested too deeply"
    expected = {"binary.toml": "a binary file, not TOML", "latin1.toml": "not UTF-8 text (byte 0xe9 at offset 11)",
                "deep.toml": deep, "deep_tables.toml": deep, "bad.toml": "not valid TOML: "}
    for name, data in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(Bad) as e:
            read_toml(path, Bad)
        assert str(e.value).startswith(f"{path}: {expected[name]}") and "\n" not in str(e.value)
    with pytest.raises(Bad, match=f"^{tmp_path}: a directory, not a TOML file$"):
        read_toml(tmp_path, Bad)
    with pytest.raises(Bad, match="nope.toml: file not found$"):
        read_toml(tmp_path / "nope.toml", Bad)
    (tmp_path / "ok.toml").write_text('name = "Café"\n', encoding="utf-8")
    assert read_toml(tmp_path / "ok.toml", Bad) == {"name": "Café"}


# ------------------------------------------------------------------ every config kind


def _config_kinds():
    from sim import faults
    from sim.motive import MotiveFaults
    from tello_npe import arena
    from tello_npe.flight.fly import FlightSettings
    from tello_npe.flight.supervisor import SupervisorConfig

    kinds = [SupervisorConfig, FlightSettings, MotiveFaults, faults.TelloFaults, faults.Window, faults.VideoFreeze,
             faults.BatterySag, faults.DroneVariation, faults._ProfileFile, arena.WallSpec]
    kinds += [v for k, v in vars(arena).items() if k.startswith("_") and dataclasses.is_dataclass(v)]
    return kinds


def _numeric(typ) -> bool:
    args = [a for a in typing.get_args(typ) if a is not type(None)] or [typ]
    return any(a in (int, float) or (typing.get_origin(a) is tuple and typing.get_args(a)[0] in (int, float))
               for a in args)


@pytest.mark.parametrize("cls", _config_kinds(), ids=lambda c: c.__qualname__)
def test_every_number_of_every_config_kind_has_a_range_its_default_lies_in(cls):
    hints = typing.get_type_hints(cls)
    numbers = [f for f in dataclasses.fields(cls) if f.init and _numeric(hints[f.name])]
    assert numbers or cls.__name__ in ("_ArenaFile",), cls
    for f in numbers:
        assert "range" in f.metadata, f"{cls.__qualname__}.{f.name} has no range"
        lo, hi = f.metadata["range"]
        default = f.default
        if default is dataclasses.MISSING or default is None:
            continue
        for v in default if isinstance(default, tuple) else (default,):
            v = math.degrees(v) if f.metadata.get("degrees") else v
            assert (lo is None or lo <= v) and (hi is None or v <= hi), f"{cls.__qualname__}.{f.name} = {v}"
