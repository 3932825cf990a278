"""The vehicle configuration: loads, and every bad key is a clear error naming it."""
import tomllib

import numpy as np
import pytest

from gateway.contract.config import VEHICLES_DIR, ConfigError, from_dict, load_config


def nominal_tables():
    return tomllib.loads((VEHICLES_DIR / "kambara.toml").read_text())


def test_nominal_loads_with_the_models_md_parameters():
    c = load_config()
    assert c.vehicle.mass_kg == 118.0
    assert np.allclose(np.diag(c.vehicle.inertia_kg_m2), [14, 12, 16])
    assert np.allclose(np.diag(c.vehicle.added_mass), [60, 100, 120, 6, 8, 6])
    assert len(c.thrusters.unit) == 5
    # Canberra: 57 uT, inclination -66 deg (up), declination +12 deg.
    B = c.site.field_ned_ut
    assert np.isclose(np.linalg.norm(B), 57.0)
    assert B[2] < 0 and np.isclose(np.degrees(np.arctan2(B[1], B[0])), 12.0)


@pytest.mark.parametrize("section,key,value,match", [
    ("vehicle", "mass_kg", -3.0, r"vehicle.mass_kg = -3.0: out of range"),
    ("vehicle", "mass_kg", "heavy", r"vehicle.mass_kg = 'heavy': expected a number"),
    ("vehicle", "inertia_kg_m2", [[1, 0], [0, 1]], r"vehicle.inertia_kg_m2 .*expected shape"),
    ("site", "declination_deg", 400.0, r"site.declination_deg = 400.0"),
    ("mavlink", "system_id", 255, r"mavlink.system_id = 255"),
    ("zenoh", "mode", "broker", r"zenoh.mode = 'broker'"),
])
def test_bad_values_name_the_key_and_value(section, key, value, match):
    t = nominal_tables()
    t[section][key] = value
    with pytest.raises(ConfigError, match=match):
        from_dict(t)


def test_unknown_and_missing_keys():
    t = nominal_tables()
    t["vehicle"]["masss_kg"] = 1.0
    with pytest.raises(ConfigError, match=r"unknown key vehicle.masss_kg = 1.0"):
        from_dict(t)
    t = nominal_tables()
    del t["sensors"]["depth"]["position_m"]
    with pytest.raises(ConfigError, match=r"missing key sensors.depth.position_m"):
        from_dict(t)


def test_not_positive_definite_inertia_is_refused():
    t = nominal_tables()
    t["vehicle"]["inertia_kg_m2"] = [[14, 0, 0], [0, -12, 0], [0, 0, 16]]
    with pytest.raises(ConfigError, match="positive definite"):
        from_dict(t)


def test_extends_overrides_only_what_it_names(tmp_path):
    f = tmp_path / "unit7.toml"
    f.write_text('extends = "kambara"\n[calibration]\ngyro_bias_rad_s = [0.01, 0.0, -0.02]\n')
    c = load_config(f)
    assert np.allclose(c.calibration.gyro_bias_rad_s, [0.01, 0.0, -0.02])
    assert c.vehicle.mass_kg == 118.0
    f.write_text('extends = "kambara"\n[calibration]\ngyro_bias = [0.0, 0.0, 0.0]\n')
    with pytest.raises(ConfigError, match="unknown key calibration.gyro_bias"):
        load_config(f)


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="not found: .*nope.toml"):
        load_config(tmp_path / "nope.toml")
