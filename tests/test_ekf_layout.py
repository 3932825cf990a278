"""ekf/kernels/layout.py: each array's fields declared once, and what is derived from them
(the CSV header, the VehicleState mapping, the cache key's sources)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ekf import conversion as cv
from ekf.estimator import STATE_COLUMNS, Estimator
from ekf.kernels import layout as lay
from gateway.contract import kernel_cache as kc
from gateway.contract.config import load_config
from gateway.contract.schema import DepthSample, MotionPakSample, ThrustSample

REPO = Path(__file__).resolve().parents[1]


def test_layouts_are_contiguous_and_sized():
    for layout, size in ((lay.NOMINAL, 44), (lay.ERROR, 43), (lay.ROW, 27), (lay.PARAMS, lay.PAR_SIZE),
                         (lay.CARRY, lay.CARRY_SIZE), (lay.WORK, lay.WORK_SIZE), (lay.MEM, lay.MEM_SIZE)):
        at = 0
        for f in layout.fields.values():
            assert f.offset == at, (layout.title, f.name)
            at += f.size
        assert at == layout.size == size
    # the error state is the nominal one with q's four numbers as a 3-vector
    assert lay.NOM_SIZE == lay.ERR_SIZE + 1
    assert [f.name for f in lay.NOMINAL.fields.values()] == [f.name for f in lay.ERROR.fields.values()] \
        [:3] + ["quaternion"] + [f.name for f in lay.ERROR.fields.values()][4:]


def test_state_columns_are_the_row_layout_and_the_csv_header():
    assert ",".join(STATE_COLUMNS) == ("t,x,y,z,qw,qx,qy,qz,roll_deg,pitch_deg,yaw_deg,u,v,w,p,q,r,temp_c,"
                                       "sd_x,sd_y,sd_z,sd_roll_deg,sd_pitch_deg,sd_yaw_deg,sd_u,sd_v,sd_w")
    assert len(lay.ROW.units()) == lay.ROW_SIZE


def test_vehicle_state_maps_every_row_field():
    est = Estimator(load_config(), on_state=lambda row: None)
    est.row = tuple(float(k) + 0.5 for k in range(lay.ROW_SIZE))
    est.ekf.P[np.diag_indices(lay.ERR_SIZE)] = np.arange(1.0, lay.ERR_SIZE + 1)
    st = est.vehicle_state()
    r = np.array(est.row)   # the message's units are the row's: SI, angles in radians
    assert st.t_s == r[lay.ROW_T] and st.temperature_c == r[lay.ROW_TEMPERATURE]
    for name, field in (("position_ned_m", "position"), ("quaternion_wxyz", "quaternion"), ("euler_rad", "euler"),
                        ("velocity_body_m_s", "velocity"), ("rate_body_rad_s", "rate"),
                        ("sd_position_m", "sd_position"), ("sd_euler_rad", "sd_euler"),
                        ("sd_velocity_body_m_s", "sd_velocity")):
        assert list(getattr(st, name)) == r[lay.ROW[field].slice].tolist(), name
    assert st.sd_rate_body_rad_s == [math.sqrt(lay.ERR_RATE + 1.0 + k) for k in range(3)]


def test_site_field_has_one_home():
    par = np.zeros(lay.PAR_SIZE)
    lay.set_site_field(par, [20.0, -1.5, 44.0])
    got = lay.site_field(par)
    assert got.tolist() == [20.0, -1.5, 44.0] and par[lay.PAR_SITE_FIELD + 1] == -1.5
    got[0] = 0.0
    assert par[lay.PAR_SITE_FIELD] == 20.0   # a copy


def test_the_cache_key_covers_every_kernel_module():
    """Every module that defines compiled code (it imports gateway.contract.kernel_cache first) is a
    source of the cache key: numba checks only a function's own file."""
    kernels = {str(p.relative_to(REPO)) for d in ("ekf", "drivers") for p in (REPO / d).rglob("*.py")
               if "import gateway.contract.kernel_cache" in p.read_text() or "from ekf.kernels.layout import" in p.read_text()
               and "@jit" in p.read_text()}
    assert kernels <= set(kc.KERNEL_SOURCES), kernels - set(kc.KERNEL_SOURCES)


def test_rows_are_si_and_the_edge_converts_the_angles_only():
    row = np.arange(lay.ROW_SIZE, dtype=float) * 0.1
    row[lay.ROW_YAW] = -math.pi / 2
    deg = lay.row_in_degrees(row)
    angles = set(lay.ROW_ANGLE_COLUMNS.tolist())
    assert angles == {*range(lay.ROW_EULER, lay.ROW_EULER + 3), *range(lay.ROW_SD_EULER, lay.ROW_SD_EULER + 3)}
    assert deg[lay.ROW_YAW] == 270.0 and deg[lay.ROW_EULER] == row[lay.ROW_EULER] * lay.DEG_PER_RAD
    assert deg[lay.ROW_SD_EULER + 2] == row[lay.ROW_SD_EULER + 2] * lay.DEG_PER_RAD
    others = [k for k in range(lay.ROW_SIZE) if k not in angles]
    assert np.array_equal(deg[others], row[others]) and row[lay.ROW_YAW] == -math.pi / 2   # a copy
    assert np.array_equal(lay.row_in_degrees(np.stack([row, row])), np.stack([deg, deg]))


def test_sample_row_header_then_each_kinds_values():
    assert [(f.name, f.offset) for f in lay.SAMPLE.fields.values()] == \
        [("t", 0), ("kind", 1), ("flags", 2), ("ref", 3), ("values", lay.SAMPLE_VALUES)]
    kinds = (lay.IMU_SAMPLE, lay.DEPTH_SAMPLE, lay.THRUST_SAMPLE)
    for k in kinds:   # each kind's values overlay the row's tail, contiguous from SAMPLE_VALUES
        at = lay.SAMPLE_VALUES
        for f in k.fields.values():
            assert f.offset == at, (k.title, f.name)
            at += f.size
        assert k.start == lay.SAMPLE_VALUES and at == k.size <= lay.SAMPLE_WIDTH
    assert max(k.size for k in kinds) == lay.SAMPLE_WIDTH == lay.SAMPLE.size
    assert lay.IMU_SAMPLE.units() == ["rad/s"] * 3 + ["m/s^2"] * 3 + ["degC"]
    assert cv.HELD["out"].size == lay.SAMPLE_WIDTH   # the loop's stop hands Python a whole row


def test_sample_objects_land_where_their_kinds_layout_says():
    est = Estimator(load_config(), on_state=lambda row: None)
    mp = MotionPakSample(t_s=1.25, seq=3, rate_body_rad_s=[0.1, -0.2, 0.3], specific_force_body_m_s2=[1.5, -2.5, -9.7],
                         temperature_c=21.5, vref_v=2.5, gyro_clipped=[False, True, False],
                         accel_clipped=[False] * 3, valid=True, partial=False)
    row = est._row_of(mp)
    assert (row[lay.SAMPLE_T], row[lay.SAMPLE_KIND]) == (1.25, lay.KIND_IMU)
    assert row[lay.IMU_SAMPLE.slice("gyro")].tolist() == [0.1, -0.2, 0.3]
    assert row[lay.IMU_SAMPLE.slice("specific_force")].tolist() == [1.5, -2.5, -9.7]
    assert row[lay.SAMPLE_TEMPERATURE] == 21.5
    flags = int(row[lay.SAMPLE_FLAGS])
    assert flags & cv.CONV_TEMP and flags >> cv.CONV_GYRO_CLIP_SHIFT & 7 == 0b010
    depth = est._row_of(DepthSample(t_s=2.0, seq=1, depth_m=3.75, pressure_pa=0.0, excitation_v=10.0, valid=True,
                                    clipped=True))
    assert depth[lay.SAMPLE_DEPTH] == 3.75 and depth[lay.SAMPLE_FLAGS] == lay.DEPTH_VALID | lay.DEPTH_CLIPPED
    assert not depth[lay.SAMPLE_DEPTH + 1:].any()
    thrust = est._row_of(ThrustSample(t_s=3.0, seq=2, demand_pct=[10, -20, 30, 0, 5],
                                      force_n=[4.0, -8.0, 12.0, 0.0, 2.0], enabled=True, emergency_stop=False))
    assert thrust[lay.THRUST_SAMPLE.slice("force")].tolist() == [4.0, -8.0, 12.0, 0.0, 2.0]
    assert thrust[lay.SAMPLE_FLAGS] == lay.THRUST_ON and thrust[lay.SAMPLE_KIND] == lay.KIND_THRUST
    stopped = est._row_of(ThrustSample(t_s=3.0, seq=2, demand_pct=[0] * 5, force_n=[1.0] * 5, enabled=True,
                                       emergency_stop=True))
    assert stopped[lay.SAMPLE_FLAGS] == 0
