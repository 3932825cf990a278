"""The project's DBC (gateway/contract/kambara-can.dbc) is the ICD's (../shared/spec/kambara-can.dbc):
same frames, ids, DLC and signal layout. Skipped only when the shared spec is absent."""
from __future__ import annotations

import cantools
import pytest

from gateway.contract import icd
from conftest import SHARED

SPEC_DBC = SHARED / "spec" / "kambara-can.dbc"


def _layout(db):
    out = {}
    for m in db.messages:
        out[m.frame_id] = {
            "name": m.name, "length": m.length, "extended": m.is_extended_frame,
            "signals": {s.name: (s.start, s.length, s.byte_order, s.is_signed, float(s.scale), float(s.offset))
                        for s in m.signals},
        }
    return out


@pytest.mark.skipif(not SPEC_DBC.exists(), reason="../shared/spec/kambara-can.dbc not present")
def test_project_dbc_matches_the_icd_spec():
    ours = _layout(icd.database())
    spec = _layout(cantools.database.load_file(str(SPEC_DBC)))
    assert sorted(ours) == sorted(spec)
    for fid in spec:
        assert ours[fid]["name"] == spec[fid]["name"], hex(fid)
        assert ours[fid]["length"] == spec[fid]["length"], hex(fid)
        assert ours[fid]["extended"] == spec[fid]["extended"], hex(fid)
        assert ours[fid]["signals"] == spec[fid]["signals"], hex(fid)


def test_icd_constants_match_the_dbc():
    db = icd.database()
    ids = {m.name: m.frame_id for m in db.messages}
    assert ids == {"MP_GYRO": icd.MP_GYRO, "MP_ACCEL": icd.MP_ACCEL, "MP_AUX": icd.MP_AUX, "DEPTH": icd.DEPTH,
                   "THRUST_CMD": icd.THRUST_CMD, "ADC1_HEARTBEAT": icd.ADC1_HEARTBEAT}
    assert db.get_message_by_frame_id(icd.ADC1_HEARTBEAT).length == 1
    assert all(db.get_message_by_frame_id(i).length == 8 for i in (icd.MP_GYRO, icd.MP_ACCEL, icd.MP_AUX,
                                                                    icd.DEPTH, icd.THRUST_CMD))
