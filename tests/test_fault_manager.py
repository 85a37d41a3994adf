"""The fault catalogue and its debounce: edges in time, never one sample."""

from __future__ import annotations

import pytest

from airbrake_diag.diagnostics.faults import FaultManager, load_catalogue
from airbrake_diag.errors import ConfigError
from airbrake_diag.vehicle import config_dir

NS = 1_000_000_000


@pytest.fixture()
def manager():
    cat = load_catalogue(config_dir() / "faults.toml")
    return FaultManager(cat, ("front_left", "front_right"))


def test_catalogue_has_every_required_fault_with_a_valid_dtc():
    cat = load_catalogue(config_dir() / "faults.toml")
    required = {"LEAK", "PUSHROD_OUT_OF_ADJUSTMENT", "RESTRICTED_FLOW", "SLOW_APPLY",
                "SLOW_RELEASE", "LOW_SUPPLY_PRESSURE", "SENSOR_STALE", "SENSOR_OUT_OF_RANGE",
                "SENSOR_STUCK", "MODEL_MISMATCH"}
    assert required <= set(cat)
    spns = set()
    for fd in cat.values():
        for idx in (0, 1, 5):
            spn = fd.spn_for(idx)
            assert 0 < spn < 1 << 19  # fits a DM1 DTC
            if fd.per_chamber:
                assert 520192 <= spn <= 524287  # proprietary range
                spns.add((spn, fd.fmi))
    # no two per-chamber faults share an SPN/FMI pair across chambers 0, 1, 5
    assert len(spns) == 3 * sum(fd.per_chamber for fd in cat.values())


def test_a_single_sample_never_raises(manager):
    assert manager.observe_time(0, "LOW_SUPPLY_PRESSURE", None, True) is None
    assert manager.observe_time(NS // 10, "LOW_SUPPLY_PRESSURE", None, False) is None
    # 2 s of condition needed (configs/faults.toml)
    for k in range(20):
        assert manager.observe_time(NS + k * NS // 10, "LOW_SUPPLY_PRESSURE", None, True) is None
    edge = manager.observe_time(3 * NS, "LOW_SUPPLY_PRESSURE", None, True)
    assert edge is not None and edge.raised and edge.spn == 46 and edge.fmi == 18
    assert [a.code for a in manager.active()] == ["LOW_SUPPLY_PRESSURE"]


def test_clear_needs_its_own_debounce(manager):
    for t in (0, 3 * NS):
        manager.observe_time(t, "SENSOR_STALE", "front_right", True)
    assert manager.active()[0].spn == 520197 + 16  # chamber index 1
    assert manager.observe_time(3 * NS + NS // 2, "SENSOR_STALE", "front_right", False) is None
    edge = manager.observe_time(4 * NS + NS // 2, "SENSOR_STALE", "front_right", False)
    assert edge is not None and not edge.raised
    assert manager.active() == []


def test_application_evidence(manager):
    code = "PUSHROD_OUT_OF_ADJUSTMENT"
    assert manager.observe_application(1, code, "front_left", True) is None
    edge = manager.observe_application(2, code, "front_left", True)
    assert edge.raised and edge.severity == "red"
    # one passing application does not clear it, three do
    assert manager.observe_application(3, code, "front_left", False) is None
    assert manager.observe_application(4, code, "front_left", True) is None  # streak reset
    for t in (5, 6):
        assert manager.observe_application(t, code, "front_left", False) is None
    assert not manager.observe_application(7, code, "front_left", False).raised
    # raised again later: occurrence count 2
    manager.observe_application(8, code, "front_left", True)
    manager.observe_application(9, code, "front_left", True)
    assert manager.active()[0].occurrences == 2


def test_bad_catalogue_is_a_config_error(tmp_path):
    bad = tmp_path / "faults.toml"
    bad.write_text('[[fault]]\ncode = "X"\nper_chamber = false\nseverity = "purple"\n'
                   'evidence = "time"\ndescription = "x"\nfmi = 1\nspn = 46\n')
    with pytest.raises(ConfigError, match="severity"):
        load_catalogue(bad)
