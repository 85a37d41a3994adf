"""Strict vehicle-config validation (issue 11 item 2) and the whole-vehicle keys (issue 10).

Each bad config of issue 11's list (a quoted source address, addresses 300 / -5 / 4096,
nominal_rate_hz = inf and nan, reconnect_initial_s = -1, reconnect_max_s = nan, the misspelt
``long_strok`` that silently changed a Type-30 limit from 63.5 to 50.8 mm, duplicates, unknown
chamber types, long stroke on a type that has none) must be refused with one line naming the
file and the key's path; the new keys (packed contract slots, relay valves and feeds, wheel
positions, the baseline path) load as documented in docs/config.md; ``check-config`` prints
what was loaded and escapes what a config could use to drive the terminal.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from airbrake_diag.cli.check_config import printable
from airbrake_diag.cli.main import main
from airbrake_diag.errors import AirbrakeDiagError, ConfigError
from airbrake_diag.io.mcap_log import chamber_types_toml
from airbrake_diag.vehicle import (
    ChamberConfig,
    ConfigProblems,
    DiagnosticsOutputConfig,
    config_dir,
    load_vehicle,
)

IN3_M3 = 1.6387064e-5     # 1 cubic inch [m^3]
IN_MM = 25.4

BENCH = (config_dir() / "vehicle_bench.toml").read_text()

# A tractor-trailer in the packed contract: steer axle on the secondary delivery, drive axles
# behind a relay valve piloted by the primary delivery, trailer axles behind the trailer's
# relay valve on the control line. Four chambers per source address at most.
TRACTOR_TRAILER = '''
[vehicle]
name = "6x4 tractor with a tandem trailer"
model_config = "table1.toml"
dbc = "airbrake.dbc"
contract = "packed"

[bus]
interface = "socketcan"
channel = "can0"
bitrate = 250000

[inputs]
treadle_source_address = 0x11
supply_source_address = 0x11

[timing]
nominal_rate_hz = 100
packed_rate_hz = 50.0

[[relay_valves]]
id = "tractor_rear"
unit = "tractor"
pilot = "primary"
control_line_volume_m3 = 2.5e-4
control_line_delay_s = 0.017

[[relay_valves]]
id = "trailer"
unit = "trailer"
pilot = "trailer_control"
control_line_volume_m3 = 8.2e-4
control_line_delay_s = 0.06
crack_pressure_kpa = 34.5
params = "trailer_relay.toml"
'''
_WHEELS = [  # id, axle, side, unit, type, long stroke, address, slot, feed, circuit
    ("steer_left", 1, "left", "tractor", "16", False, 0x21, 0, "treadle", "secondary"),
    ("steer_right", 1, "right", "tractor", "16", False, 0x21, 1, "treadle", "secondary"),
    ("drive1_left", 2, "left", "tractor", "30", True, 0x22, 0, "tractor_rear", "primary"),
    ("drive1_right", 2, "right", "tractor", "30", True, 0x22, 1, "tractor_rear", "primary"),
    ("drive2_left", 3, "left", "tractor", "30", True, 0x22, 2, "tractor_rear", "primary"),
    ("drive2_right", 3, "right", "tractor", "30", True, 0x22, 3, "tractor_rear", "primary"),
    ("trailer1_left", 4, "left", "trailer", "30", False, 0x23, 0, "trailer", "primary"),
    ("trailer1_right", 4, "right", "trailer", "30", False, 0x23, 1, "trailer", "primary"),
    ("trailer2_left", 5, "left", "trailer", "30", False, 0x23, 2, "trailer", "primary"),
    ("trailer2_right", 5, "right", "trailer", "30", False, 0x23, 3, "trailer", "primary"),
]
for _id, _axle, _side, _unit, _type, _long, _sa, _slot, _feed, _circuit in _WHEELS:
    TRACTOR_TRAILER += f'''
[[chambers]]
id = "{_id}"
axle = {_axle}
side = "{_side}"
unit = "{_unit}"
type = "{_type}"
long_stroke = {"true" if _long else "false"}
source_address = 0x{_sa:02X}
slot = {_slot}
feed = "{_feed}"
circuit = "{_circuit}"
hose_volume_m3 = 1.2e-4
'''


def write_config(directory: Path, text: str, name: str = "v.toml") -> Path:
    """``text`` as a vehicle config in ``directory``, with the shipped files it names."""
    for f in ("table1.toml", "airbrake.dbc", "chamber_types.toml"):
        target = directory / f
        if not target.exists():
            target.write_text((config_dir() / f).read_text())
    path = directory / name
    path.write_text(text)
    return path


def bench_with(tmp_path: Path, old: str, new: str) -> Path:
    assert old in BENCH, old
    return write_config(tmp_path, BENCH.replace(old, new, 1))


def problems_of(path: Path) -> tuple[str, ...]:
    with pytest.raises(ConfigProblems) as info:
        load_vehicle(path)
    for line in info.value.problems:
        assert "\n" not in line and line.startswith(f"{path}: "), line
    return info.value.problems


def the_problem(path: Path) -> str:
    """The single problem of a config that has exactly one, as the CLI would print it."""
    problems = problems_of(path)
    assert len(problems) == 1, problems
    return problems[0]


# --------------------------------------------------------------------------- issue 11's list
@pytest.mark.parametrize("old, new, expected", [
    pytest.param("source_address = 0x21", 'source_address = "0x21"',
                 ["chambers[0].source_address: must be an integer", "'0x21'", "without quotes"],
                 id="quoted-address"),
    pytest.param("source_address = 0x21", "source_address = 300",
                 ["chambers[0].source_address: a J1939 source address is 0..253", "got 300"],
                 id="address-300"),
    pytest.param("treadle_source_address = 0x11", "treadle_source_address = -5",
                 ["inputs.treadle_source_address: a J1939 source address is 0..253",
                  "got -5"], id="address-minus-5"),
    pytest.param("supply_source_address = 0x12", "supply_source_address = 4096",
                 ["inputs.supply_source_address: a J1939 source address", "got 4096"],
                 id="address-4096"),
    pytest.param("dm1_source_address = 0x2B", "dm1_source_address = 254",
                 ["diagnostics.dm1_source_address: a J1939 source address", "254 is the null"],
                 id="dm1-null-address"),
    pytest.param("nominal_rate_hz = 1000.0", "nominal_rate_hz = inf",
                 ["timing.nominal_rate_hz: must be a finite number, got inf"], id="rate-inf"),
    pytest.param("nominal_rate_hz = 1000.0", "nominal_rate_hz = nan",
                 ["timing.nominal_rate_hz: must be a finite number, got nan"], id="rate-nan"),
    pytest.param("nominal_rate_hz = 1000.0", "nominal_rate_hz = 0",
                 ["timing.nominal_rate_hz: must be > 0"], id="rate-zero"),
    pytest.param("reconnect_initial_s = 0.2", "reconnect_initial_s = -1",
                 ["bus.reconnect_initial_s: must be > 0", "got -1"], id="backoff-negative"),
    pytest.param("reconnect_max_s = 5.0", "reconnect_max_s = nan",
                 ["bus.reconnect_max_s: must be a finite number, got nan"], id="cap-nan"),
    pytest.param("reconnect_max_s = 5.0", "reconnect_max_s = 0.1",
                 ["bus.reconnect_max_s: must be >= reconnect_initial_s (0.2), got 0.1"],
                 id="cap-below-initial"),
    pytest.param("long_stroke = false", "long_strok = true",
                 ["chambers[0].long_strok: unknown key (did you mean 'long_stroke'?)"],
                 id="misspelt-long-stroke"),
    pytest.param("[timing]", "[timng]",
                 ["timng: unknown key (did you mean 'timing'?)"], id="misspelt-section"),
    pytest.param("receive_queue_frames = 20000", "receive_queue_frames = 0",
                 ["bus.receive_queue_frames: must be >= 1"], id="queue-zero"),
    pytest.param("receive_queue_frames = 20000", "receive_queue_frames = 10_000_001",
                 ["bus.receive_queue_frames: must be <= 10000000"], id="queue-huge"),
    pytest.param("receive_queue_frames = 20000", "receive_queue_frames = true",
                 ["bus.receive_queue_frames: must be an integer, got true"], id="bool-not-int"),
    pytest.param("timeout_periods = 10", "timeout_periods = 0",
                 ["timing.timeout_periods: must be >= 1"], id="timeout-periods-zero"),
    pytest.param("timeout_periods = 10", "timeout_periods = 2.5",
                 ["timing.timeout_periods: must be an integer, got 2.5"], id="periods-float"),
    pytest.param("out_of_range_kpa = [-50.0, 1500.0]", "out_of_range_kpa = [1500.0, -50.0]",
                 ["timing.out_of_range_kpa: must be [low, high] with low < high"],
                 id="range-reversed"),
    pytest.param("out_of_range_kpa = [-50.0, 1500.0]", "out_of_range_kpa = [-50.0, inf]",
                 ["timing.out_of_range_kpa[1]: must be a finite number"], id="range-inf"),
    pytest.param("out_of_range_kpa = [-50.0, 1500.0]", "out_of_range_kpa = [1500.0]",
                 ["timing.out_of_range_kpa: must be a list of two numbers"], id="range-short"),
    pytest.param("max_pedal_force_n = 6000.0", "max_pedal_force_n = 1e9",
                 ["timing.max_pedal_force_n: must be <= 20000"], id="pedal-implausible"),
    pytest.param("max_plunger_mm = 80.0", "max_plunger_mm = -1",
                 ["timing.max_plunger_mm: must be > 0"], id="plunger-negative"),
    pytest.param("dm1_broadcast = false", "dm1_broadcast = 0",
                 ["diagnostics.dm1_broadcast: must be true or false, got 0"], id="int-not-bool"),
    pytest.param('type = "20"', "type = 20",
                 ['chambers[0].type: must be a string, got 20 (quote it: "20")'],
                 id="type-unquoted"),
    pytest.param('type = "20"', 'type = "22"',
                 ["chambers[0].type: unknown chamber type '22'", "9, 12, 16, 20, 24, 30, 36"],
                 id="unknown-type"),
    pytest.param('supply = "proprietary"', 'supply = "can"',
                 ["inputs.supply: input should be 'proprietary' or 'air1', got 'can'"],
                 id="unknown-supply"),
    pytest.param("air1_spn = 1087", "air1_spn = 1089", ["inputs.air1_spn:", "got 1089"],
                 id="air1-spn"),
    pytest.param('circuit = "primary"', 'circuit = "tertiary"', ["chambers[0].circuit:"],
                 id="unknown-circuit"),
    pytest.param('id = "front_left"', 'id = "front left/1"',
                 ["chambers[0].id: must be 1-48 letters, digits, '_' or '-'"], id="bad-id"),
    pytest.param("source_address = 0x21", "source_address = 0x11",
                 ["chambers[0].source_address: 0x11 is already inputs.treadle_source_address"],
                 id="chamber-on-treadle-address"),
    pytest.param("dm1_source_address = 0x2B", "dm1_source_address = 0x21",
                 ["diagnostics.dm1_source_address: 0x21 is a sensor's address"],
                 id="dm1-on-sensor-address"),
    pytest.param('interface = "socketcan"', 'interface = ""', ["bus.interface:"],
                 id="empty-interface"),
    pytest.param("bitrate = 500000", "bitrate = 5", ["bus.bitrate: must be >= 10000"],
                 id="bitrate"),
    pytest.param('name = "TAMU', 'nam = "TAMU', ["vehicle.nam: unknown key (did you mean "
                                                 "'name'?)"], id="misspelt-name"),
])
def test_bad_bench_value_is_one_line_naming_file_and_key(tmp_path, old, new, expected):
    message = problems_of(bench_with(tmp_path, old, new))[0]
    for part in expected:
        assert part in message, message


def test_misspelt_long_stroke_no_longer_changes_the_limit(tmp_path):
    """Issue 11: ``long_strok = true`` on a Type 30 was ignored and the limit became the
    standard 50.8 mm instead of the long-stroke 63.5 mm. Spelt right it is 63.5 mm."""
    good = load_vehicle(bench_with(tmp_path, 'type = "20"\nlong_stroke = false',
                                   'type = "30"\nlong_stroke = true'))
    assert good.chambers[0].stroke_limit_mm == 63.5
    with pytest.raises(ConfigError, match=r"long_strok: unknown key \(did you mean "
                                          r"'long_stroke'\?\)"):
        load_vehicle(bench_with(tmp_path, 'type = "20"\nlong_stroke = false',
                                'type = "30"\nlong_strok = true'))


@pytest.mark.parametrize("ctype", ["9", "36"])
def test_long_stroke_on_a_type_without_one_is_an_error(tmp_path, ctype):
    message = the_problem(bench_with(tmp_path, 'type = "20"\nlong_stroke = false',
                                     f'type = "{ctype}"\nlong_stroke = true'))
    assert f"chambers[0].long_stroke: Type {ctype} has no long-stroke variant" in message
    assert "393.47(e)" in message


SECOND_CHAMBER = '''
[[chambers]]
id = "{id}"
source_address = {sa}
type = "20"
'''


def test_duplicate_chamber_id_and_address(tmp_path):
    text = BENCH + SECOND_CHAMBER.format(id="front_left", sa="0x21")
    problems = problems_of(write_config(tmp_path, text))
    assert any("chambers[1].id: duplicate chamber id 'front_left' (also chambers[0])" in p
               for p in problems), problems
    assert any("chambers[1].source_address: source address 0x21 is used twice (also "
               "chambers[0])" in p for p in problems), problems
    # a distinct second chamber loads
    ok = load_vehicle(write_config(tmp_path, BENCH + SECOND_CHAMBER.format(id="front_right",
                                                                           sa="0x22")))
    assert [c.id for c in ok.chambers] == ["front_left", "front_right"]
    assert ok.chambers[1].position == "front_right"      # no axle/side: the id


def test_every_problem_is_listed_and_the_message_counts_the_rest(tmp_path):
    text = (BENCH.replace("nominal_rate_hz = 1000.0", "nominal_rate_hz = inf")
            .replace("source_address = 0x21", 'source_address = "0x21"')
            .replace("long_stroke = false", "long_strok = false"))
    path = write_config(tmp_path, text)
    with pytest.raises(ConfigProblems) as info:
        load_vehicle(path)
    problems = info.value.problems
    assert len(problems) == 3
    assert "long_strok: unknown key" in problems[0]             # unknown keys come first
    assert "and 2 more problems" in str(info.value) and "\n" not in str(info.value)


def test_chamber_types_file_is_strict_too(tmp_path):
    types = (config_dir() / "chamber_types.toml").read_text()
    (tmp_path / "chamber_types.toml").write_text(
        types.replace("area_m2 = 0.0129032", "area_m = 0.0129032"))
    with pytest.raises(ConfigProblems) as info:
        load_vehicle(write_config(tmp_path, BENCH))
    assert info.value.problems == (f"{tmp_path / 'chamber_types.toml'}: types.20.area_m: "
                                   f"unknown key (did you mean 'area_m2'?)",
                                   f"{tmp_path / 'chamber_types.toml'}: types.20.area_m2: "
                                   f"required key is missing")


def test_bad_toml_and_missing_file_are_one_line(tmp_path):
    with pytest.raises(ConfigError, match="invalid TOML") as info:
        load_vehicle(write_config(tmp_path, BENCH + "\n[bus\n"))
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="cannot read vehicle config"):
        load_vehicle(tmp_path / "missing.toml")
    (tmp_path / "latin1.toml").write_bytes(BENCH.encode() + b"# caf\xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_vehicle(tmp_path / "latin1.toml")


def test_missing_model_or_dbc_names_the_key(tmp_path):
    path = bench_with(tmp_path, 'dbc = "airbrake.dbc"', 'dbc = "nets/airbrake.dbc"')
    assert the_problem(path) == (f"{path}: vehicle.dbc: no such file: "
                                 f"{tmp_path / 'nets' / 'airbrake.dbc'} (relative to the config)")
    path = bench_with(tmp_path, 'model_config = "table1.toml"', 'model_config = "."')
    assert "vehicle.model_config: not a regular file" in the_problem(path)


def test_file_names_in_messages_are_escaped(tmp_path):
    """A config (or its file name) must not put terminal escapes into an error message."""
    path = bench_with(tmp_path, 'dbc = "airbrake.dbc"', 'dbc = "\\u001b[31mred.dbc"')
    message = problems_of(path)[0]
    assert "\x1b" not in message and "\\x1b[31mred.dbc" in message
    evil = tmp_path / "v\x1b]0;x\x07.toml"
    evil.write_text(BENCH.replace("nominal_rate_hz = 1000.0", "nominal_rate_hz = inf"))
    with pytest.raises(ConfigProblems) as info:
        load_vehicle(evil)
    assert "\x1b" not in str(info.value) and "v\\x1b]0;x\\x07.toml: timing" in str(info.value)


# --------------------------------------------------------------------------- chamber types
def test_chamber_types_limits_and_table_v():
    """49 CFR 393.47(e) limits and FMVSS 121 Table V, per type, read back in inches."""
    v = load_vehicle(None)
    types = {}
    import tomllib
    types = tomllib.loads((config_dir() / "chamber_types.toml").read_text())["types"]
    table = {  # type: standard limit, long-stroke limit [in], Table V full stroke [in], in^3
        "9": (1.375, None, (1.75, 2.10), 25), "12": (1.375, 1.75, (1.75, 2.10), 30),
        "16": (1.75, 2.0, (2.25, 2.70), 46), "20": (1.75, 2.0, (2.25, 2.70), 54),
        "24": (1.75, 2.0, (2.50, 3.20), 67), "30": (2.0, 2.5, (2.50, 3.20), 89),
        "36": (2.25, None, (3.00, 3.60), 135)}
    assert sorted(types, key=int) == list(table)
    for name, (std, long_, stroke, vol) in table.items():
        t = types[name]
        assert t["area_m2"] == pytest.approx(int(name) * 0.0254 ** 2, rel=1e-4)
        assert t["standard_limit_mm"] == pytest.approx(std * IN_MM)
        assert t.get("long_stroke_limit_mm") == (None if long_ is None else
                                                 pytest.approx(long_ * IN_MM))
        assert t["full_stroke_mm"] == pytest.approx([s * IN_MM for s in stroke])
        assert t["rated_volume_m3"] == pytest.approx(vol * IN3_M3, rel=1e-6)
    # the values the rest of the code base relies on
    assert (types["20"]["standard_limit_mm"], types["20"]["long_stroke_limit_mm"]) == (44.45,
                                                                                      50.8)
    assert (types["30"]["standard_limit_mm"], types["30"]["long_stroke_limit_mm"]) == (50.8,
                                                                                      63.5)
    c = v.chambers[0]
    assert (c.type, c.area_m2, c.stroke_limit_mm) == ("20", 0.0129032, 44.45)
    assert c.full_stroke_mm == (57.15, 68.58) and c.rated_volume_m3 == pytest.approx(
        54 * IN3_M3)


# --------------------------------------------------------------------------- the DM1 address
def test_dm1_default_address_is_the_on_board_diagnostic_unit(tmp_path):
    assert DiagnosticsOutputConfig().dm1_source_address == 0x2B
    assert load_vehicle(None).diagnostics.dm1_source_address == 0x2B
    start = BENCH.index("[diagnostics]")
    without = load_vehicle(write_config(tmp_path, BENCH[:start]))
    assert without.diagnostics == DiagnosticsOutputConfig(False, 0x2B)


# --------------------------------------------------------------------------- new keys
def test_tractor_trailer_in_the_packed_contract_loads(tmp_path):
    v = load_vehicle(write_config(tmp_path, TRACTOR_TRAILER))
    assert v.contract == "packed" and v.timing.packed_rate_hz == 50.0
    assert v.timing.nominal_rate_hz == 100.0 and isinstance(v.timing.nominal_rate_hz, float)
    rear, trailer = v.relay_valves
    assert (rear.id, rear.unit, rear.pilot, rear.crack_pressure_kpa) == (
        "tractor_rear", "tractor", "primary", 27.6)
    assert rear.params_path == os.path.abspath(tmp_path / "relay_valve.toml")
    assert (trailer.pilot, trailer.crack_pressure_kpa, trailer.control_line_delay_s) == (
        "trailer_control", 34.5, 0.06)
    assert trailer.params_path == os.path.abspath(tmp_path / "trailer_relay.toml")
    assert v.relay_valve("trailer") is trailer
    assert len(v.chambers) == 10
    by_key = v.chamber_by_sa_slot()
    assert by_key[(0x22, 3)].id == "drive2_right" and by_key[(0x21, 1)].id == "steer_right"
    drive = by_key[(0x22, 0)]
    assert drive.position == "axle 2 left" and drive.feed == "tractor_rear"
    assert (drive.type, drive.long_stroke, drive.stroke_limit_mm) == ("30", True, 63.5)
    assert drive.hose_volume_m3 == 1.2e-4 and drive.unit == "tractor"
    t2 = by_key[(0x23, 3)]
    assert (t2.position, t2.unit, t2.feed, t2.stroke_limit_mm) == ("axle 5 right", "trailer",
                                                                   "trailer", 50.8)
    steer = by_key[(0x21, 0)]
    assert (steer.circuit, steer.feed, steer.stroke_limit_mm) == ("secondary", "treadle",
                                                                  44.45)


def test_baseline_is_relative_to_the_config(tmp_path):
    """``[vehicle] baseline`` names a file beside the config (read by the baseline loader,
    io/baseline_file.py, not by the schema): the vehicle names it by its absolute path, and
    a missing file is an error naming that path."""
    sub = tmp_path / "fleet"
    sub.mkdir()
    path = write_config(sub, TRACTOR_TRAILER.replace(
        'contract = "packed"', 'contract = "packed"\nbaseline = "../baselines/truck42.json"'))
    expected = os.path.abspath(tmp_path / "baselines" / "truck42.json")
    try:
        v = load_vehicle(path)
    except AirbrakeDiagError as exc:
        assert expected in str(exc) and "\n" not in str(exc)
    else:
        assert v.baseline_path == expected


def test_new_keys_default_to_the_bench(tmp_path):
    text = BENCH.replace('contract = "bench"', "").replace('feed = "treadle"', "")
    text = "\n".join(line for line in text.splitlines() if not line.startswith("baseline"))
    v = load_vehicle(write_config(tmp_path, text.replace("axle = 1", "").replace(
        'side = "left"', "")))
    c = v.chambers[0]
    assert (v.contract, v.baseline_path, v.relay_valves, v.timing.packed_rate_hz) == (
        "bench", None, (), 100.0)
    assert (c.slot, c.axle, c.side, c.unit, c.feed, c.hose_volume_m3, c.position) == (
        None, None, None, "tractor", "treadle", None, "front_left")
    # the dataclass defaults keep older constructions working
    plain = ChamberConfig("x", 0x30, "primary", "20", False, 0.0129032, 44.45)
    assert (plain.slot, plain.feed, plain.unit, plain.position) == (None, "treadle",
                                                                    "tractor", "x")


def _tt(old: str, new: str, count: int = 1) -> str:
    assert old in TRACTOR_TRAILER, old
    return TRACTOR_TRAILER.replace(old, new, count)


@pytest.mark.parametrize("text, expected", [
    pytest.param(_tt("slot = 1\n", ""), "chambers[1].slot: required in the packed contract",
                 id="packed-needs-slot"),
    pytest.param(_tt("slot = 1\n", "slot = 0\n"),
                 "chambers[1].source_address: source address 0x21 slot 0 is used twice (also "
                 "chambers[0])", id="packed-slot-twice"),
    pytest.param(_tt("slot = 1\n", "slot = 4\n"), "chambers[1].slot: must be <= 3",
                 id="slot-range"),
    pytest.param(_tt('feed = "tractor_rear"', 'feed = "rear_relay"'),
                 "chambers[2].feed: no relay valve 'rear_relay' (configured: tractor_rear, "
                 "trailer; or 'treadle')", id="feed-unknown"),
    pytest.param(_tt('id = "trailer1_left"\naxle = 4\nside = "left"\nunit = "trailer"\n'
                     'type = "30"\nlong_stroke = false\nsource_address = 0x23\nslot = 0\n'
                     'feed = "trailer"',
                     'id = "trailer1_left"\naxle = 4\nside = "left"\nunit = "trailer"\n'
                     'type = "30"\nlong_stroke = false\nsource_address = 0x23\nslot = 0\n'
                     'feed = "treadle"'),
                 "chambers[6].feed: a trailer chamber is fed by the trailer's relay valve",
                 id="trailer-on-treadle"),
    pytest.param(_tt('feed = "tractor_rear"', 'feed = "trailer"'),
                 "chambers[2].feed: relay valve 'trailer' is on the trailer, the chamber on "
                 "the tractor", id="feed-other-unit"),
    pytest.param(_tt('pilot = "primary"', 'pilot = "trailer_control"'),
                 "relay_valves[0].pilot: a tractor relay valve cannot be piloted by "
                 "'trailer_control'", id="tractor-relay-on-control-line"),
    pytest.param(_tt('pilot = "primary"', 'pilot = "secondary"'),
                 "chambers[2].circuit: 'primary', but its relay valve 'tractor_rear' is "
                 "piloted by the secondary delivery", id="circuit-vs-pilot"),
    pytest.param(_tt('id = "trailer"\n', 'id = "tractor_rear"\n'),
                 "relay_valves[1].id: duplicate relay valve id 'tractor_rear'",
                 id="relay-id-twice"),
    pytest.param(_tt('id = "tractor_rear"\n', 'id = "treadle"\n'),
                 "relay_valves[0].id: 'treadle' is reserved", id="relay-called-treadle"),
    pytest.param(_tt("crack_pressure_kpa = 34.5", "crack_pressure_kpa = 150"),
                 "relay_valves[1].crack_pressure_kpa: must be <= 100", id="crack"),
    pytest.param(_tt("control_line_delay_s = 0.06", "control_line_delay_s = 0.3"),
                 "relay_valves[1].control_line_delay_s: must be <= 0.2", id="delay"),
    pytest.param(_tt("control_line_volume_m3 = 2.5e-4\n", ""),
                 "relay_valves[0].control_line_volume_m3: required key is missing",
                 id="relay-volume-missing"),
    pytest.param(_tt("control_line_volume_m3 = 2.5e-4", "control_line_volume_m3 = 0"),
                 "relay_valves[0].control_line_volume_m3: must be > 0", id="relay-volume-0"),
    pytest.param(_tt("hose_volume_m3 = 1.2e-4", "hose_volume_m3 = 0.02"),
                 "chambers[0].hose_volume_m3: must be < 0.01", id="hose-huge"),
    pytest.param(_tt("hose_volume_m3 = 1.2e-4", "hose_volume_m3 = nan"),
                 "chambers[0].hose_volume_m3: must be a finite number", id="hose-nan"),
    pytest.param(_tt("axle = 1\n", "axle = 0\n"), "chambers[0].axle: must be >= 1",
                 id="axle-0"),
    pytest.param(_tt("axle = 1\n", ""), "chambers[0]: give both axle and side",
                 id="side-without-axle"),
    pytest.param(_tt('axle = 1\nside = "right"', 'axle = 1\nside = "left"'),
                 "chambers[1]: wheel position axle 1 left is used twice (also chambers[0])",
                 id="position-twice"),
    pytest.param(_tt("axle = 4\n", "axle = 3\n"),
                 "chambers[6].axle: trailer axles continue the tractor's count (the "
                 "tractor's last is axle 3), got 3", id="trailer-axle-before-tractor"),
    pytest.param(_tt('contract = "packed"', 'contract = "bench"'),
                 "chambers[0].slot: not allowed in the bench contract", id="slot-in-bench"),
    pytest.param(_tt('contract = "packed"', 'contract = "pack"'),
                 "vehicle.contract: input should be 'bench' or 'packed', got 'pack'",
                 id="contract"),
    pytest.param(_tt("packed_rate_hz = 50.0", "packed_rate_hz = inf"),
                 "timing.packed_rate_hz: must be a finite number, got inf", id="packed-rate"),
    pytest.param(_tt('contract = "packed"', 'contract = "packed"\nbaseline = ""'),
                 "vehicle.baseline:", id="baseline-empty"),
    pytest.param(_tt('unit = "trailer"\npilot', 'unit = "dolly"\npilot'),
                 "relay_valves[1].unit: input should be 'tractor' or 'trailer'", id="unit"),
])
def test_bad_whole_vehicle_value(tmp_path, text, expected):
    problems = problems_of(write_config(tmp_path, text))
    assert any(expected in p for p in problems), problems


def test_log_chamber_types_load_under_the_strict_schema(tmp_path):
    """A log carries the chamber types as loaded (io.mcap_log.chamber_types_toml); replay
    rebuilds the vehicle from them, so they must pass the strict schema and give the same
    chambers: limits, areas, Table V full stroke and rated volume."""
    v = load_vehicle(write_config(tmp_path, TRACTOR_TRAILER))
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    (log_dir / "chamber_types.toml").write_text(chamber_types_toml(v))
    again = load_vehicle(write_config(log_dir, v.text))
    assert again.chambers == v.chambers
    assert again.chambers[2].full_stroke_mm == (63.5, 81.28)


# --------------------------------------------------------------------------- check-config
def test_check_config_prints_the_bench(capsys):
    assert main(["check-config"]) == 0
    out = capsys.readouterr().out
    for part in ("vehicle: TAMU air brake bench", "contract: bench", "treadle 0x11",
                 "proprietary from 0x12", "source address 0x2B", "chambers (1):",
                 "relay valves: none", "baseline: ", "table1.toml", "airbrake.dbc"):
        assert part in out, (part, out)
    row = next(line.split() for line in out.splitlines() if line.strip().startswith(
        "front_left"))
    assert row == ["front_left", "axle", "1", "left", "tractor", "20", "standard", "0.01290",
                   "44.45", "0x21", "primary", "treadle"]


@pytest.mark.parametrize("name", sorted(p.name for p in config_dir().glob("vehicle_*.toml")))
def test_every_shipped_vehicle_passes_check_config(name, capsys):
    assert main(["check-config", str(config_dir() / name), "--json"]) == 0, \
        capsys.readouterr().err
    data = json.loads(capsys.readouterr().out)
    positions = [c["position"] for c in data["chambers"]]
    assert len(set(positions)) == len(positions) and data["chambers"]


def test_check_config_json_of_a_tractor_trailer(tmp_path, capsys):
    path = write_config(tmp_path, TRACTOR_TRAILER)
    assert main(["check-config", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["contract"] == "packed" and data["inputs"]["treadle_source_address"] == "0x11"
    assert data["baseline"] is None
    assert [r["id"] for r in data["relay_valves"]] == ["tractor_rear", "trailer"]
    drive = data["chambers"][5]
    assert (drive["id"], drive["position"], drive["source_address"], drive["slot"],
            drive["stroke_limit_mm"], drive["feed"]) == ("drive2_right", "axle 3 right",
                                                         "0x22", 3, 63.5, "tractor_rear")


def test_check_config_text_of_a_tractor_trailer(tmp_path, capsys):
    assert main(["check-config", str(write_config(tmp_path, TRACTOR_TRAILER))]) == 0
    out = capsys.readouterr().out
    assert "contract: packed (50 Hz)" in out and "relay valves (2):" in out
    assert "0x23 slot 2" in out and "trailer_control" in out
    assert "baseline: none" in out


def test_check_config_bad_file_prints_each_problem_and_exits_2(tmp_path, capsys):
    text = (BENCH.replace("source_address = 0x21", "source_address = 300")
            .replace("nominal_rate_hz = 1000.0", "nominal_rate_hz = nan"))
    path = write_config(tmp_path, text)
    assert main(["check-config", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 2
    assert all(line.startswith(f"airbrake-diag check-config: error: {path}: ")
               for line in lines)
    assert any("chambers[0].source_address" in line for line in lines)
    assert any("timing.nominal_rate_hz" in line for line in lines)
    # not TOML at all: the one line main() prints
    (tmp_path / "broken.toml").write_text("[vehicle\n")
    assert main(["check-config", str(tmp_path / "broken.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid TOML" in err


def test_check_config_escapes_terminal_control_codes(tmp_path, capsys):
    evil = 'name = "bench\\u001b[2J\\u001b]0;pwned\\u0007 \\u009b31m\\u202e end"'
    path = bench_with(tmp_path, 'name = "TAMU air brake bench: front axle, one Type-20 '
                                'chamber"', evil)
    assert main(["check-config", str(path)]) == 0
    out = capsys.readouterr().out
    assert not any(ord(ch) < 0x20 and ch != "\n" or 0x7F <= ord(ch) <= 0x9F
                   or ch == "\u202e" for ch in out)
    assert "vehicle: bench\\x1b[2J\\x1b]0;pwned\\x07 \\x9b31m\\u202e end" in out
    # in JSON the same string is escaped by JSON itself and reads back exactly
    assert main(["check-config", str(path), "--json"]) == 0
    raw = capsys.readouterr().out
    assert "\x1b" not in raw and "\x9b" not in raw
    assert json.loads(raw)["vehicle"] == "bench\x1b[2J\x1b]0;pwned\x07 \x9b31m\u202e end"


def test_printable():
    assert printable("front_left axle 1") == "front_left axle 1"
    assert printable("a\x1b[31mb\x9bc\x7f\n\t") == "a\\x1b[31mb\\x9bc\\x7f\\n\\t"
    assert printable("Überlast café") == "Überlast café"
    assert printable(0x21) == "33"
