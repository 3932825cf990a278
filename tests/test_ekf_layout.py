"""ekf/kernels/layout.py: each array's fields declared once, and what is derived from them
(the CSV header, the VehicleState mapping, the cache key's sources)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ekf.estimator import STATE_COLUMNS, Estimator
from ekf.kernels import layout as lay
from gateway.contract import kernel_cache as kc
from gateway.contract.config import load_config

REPO = Path(__file__).resolve().parents[1]


def test_layouts_are_contiguous_and_sized():
    for layout, size in ((lay.NOMINAL, 43), (lay.ERROR, 42), (lay.ROW, 27), (lay.PARAMS, lay.PAR_SIZE),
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
    r = lay.row_in_degrees(est.row)   # the message's angles are degrees, yaw 0..360
    assert r[lay.ROW_YAW] < 360.0 and r[lay.ROW_EULER] == est.row[lay.ROW_EULER] * lay.DEG_PER_RAD
    assert st.t_s == r[lay.ROW_T] and st.temperature_c == r[lay.ROW_TEMPERATURE]
    for name, field in (("position_ned_m", "position"), ("quaternion_wxyz", "quaternion"), ("euler_deg", "euler"),
                        ("velocity_body_m_s", "velocity"), ("rate_body_rad_s", "rate"),
                        ("sd_position_m", "sd_position"), ("sd_euler_deg", "sd_euler"),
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
