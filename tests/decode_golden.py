"""Golden decoder outputs of the committed captures, and a comparison that says what differs.

A golden record (tests/golden/decode_<name>.json) keeps, for the samples a capture decodes to
(CAN and TCM2, in order): their number and sha256; a 16-bit digest of each sample, so that a
difference is found at the first sample that differs; 32-bit digests of each field over
blocks of 256 samples, so that the fields that differ are named; and the decoders' counters
and rejects as they are. Record again with ``python tests/decode_golden.py`` (only when a
change of the decoded values is intended, and say why in the commit).
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOLDEN_DIR = Path(__file__).with_name("golden")
BLOCK = 256


def _h(obj, n: int) -> str:
    return hashlib.sha256(json.dumps(obj).encode()).hexdigest()[:n]


def sample_rows(samples) -> list:
    return [(type(s).__name__, s.to_dict()) for s in samples]


def record(samples, can_counters, tcm2_counters, can_state: dict) -> dict:
    """The golden record of decoded samples and the decoders' counters (drivers.base.Counters)."""
    rows = sample_rows(samples)
    names = sorted({f"{kind}.{k}" for kind, d in rows for k in d})
    blocks = []
    for b in range(0, len(rows), BLOCK):
        fields: dict[str, list] = {}
        for kind, d in rows[b:b + BLOCK]:
            for k, v in d.items():
                fields.setdefault(f"{kind}.{k}", []).append(v)
        blocks.append(" ".join(_h(fields[f], 8) if f in fields else "-" for f in names))
    return {"samples": len(rows), "sha256": _h(rows, 64), "fields": names, "field_blocks": blocks,
            "per_sample": "".join(_h(r, 4) for r in rows),
            "can": {"counts": dict(can_counters.counts), "rejects": dict(can_counters.rejects), **can_state},
            "tcm2": {"counts": dict(tcm2_counters.counts), "rejects": dict(tcm2_counters.rejects)}}


def differences(got: dict, want: dict, samples) -> list[str]:
    """What differs between two records, first sample and fields first; [] when they agree."""
    out = []
    if got["sha256"] != want["sha256"]:
        out.append(f"samples: {got['samples']} decoded, {want['samples']} in the golden record")
        a, b = got["per_sample"], want["per_sample"]
        first = next((i // 4 for i in range(0, min(len(a), len(b)), 4) if a[i:i + 4] != b[i:i + 4]),
                     min(len(a), len(b)) // 4)
        rows = sample_rows(samples)
        if first < len(rows):
            kind, d = rows[first]
            out.append(f"first differing sample: #{first}, {kind} {json.dumps(d)}")
            if first:
                out.append(f"  (the one before it: {rows[first - 1][0]} {json.dumps(rows[first - 1][1])})")
        blk = first // BLOCK
        if blk < min(len(got["field_blocks"]), len(want["field_blocks"])):
            g = dict(zip(got["fields"], got["field_blocks"][blk].split()))
            w = dict(zip(want["fields"], want["field_blocks"][blk].split()))
            fields = sorted(f for f in set(g) | set(w) if g.get(f) != w.get(f))
            out.append(f"fields that differ in samples {blk * BLOCK}..{blk * BLOCK + BLOCK - 1}: {', '.join(fields)}")
    for dev in ("can", "tcm2"):
        for key in sorted(set(got[dev]) | set(want[dev])):
            gv, wv = got[dev].get(key), want[dev].get(key)
            if isinstance(gv, dict) and isinstance(wv, dict):
                diff = {k: (gv.get(k), wv.get(k)) for k in sorted(set(gv) | set(wv)) if gv.get(k) != wv.get(k)}
                if diff:
                    out.append(f"{dev} {key} (decoded, golden): {diff}")
            elif gv != wv:
                out.append(f"{dev} {key}: decoded {gv!r}, golden {wv!r}")
    return out


def golden(name: str) -> dict:
    return json.loads((GOLDEN_DIR / f"decode_{name}.json").read_text())


def check(name: str, samples, can_dec, tcm2) -> None:
    """Assert that the decoded samples and counters are the golden record's, saying what differs."""
    got = record(samples, can_dec.counters, tcm2.counters, can_state(can_dec))
    diff = differences(got, golden(name), samples)
    assert not diff, f"{name}: the decoders' output is not the golden record's:\n  " + "\n  ".join(diff)


def can_state(can_dec) -> dict:
    return {"last_error": can_dec.counters.last_error, "node_state": can_dec.node_state,
            "node_lost": can_dec.node_lost, "depth_zero_m": can_dec.depth_zero_m,
            "depth_zero_established": can_dec.depth_zero_established}


DATASETS = ("survey_15s", "faults_20s", "manoeuvre_20s", "broad_05", "broad_14")


def dataset(name: str):
    """(configuration, capture directory) of a dataset name; None when the BROAD data is absent."""
    from gateway.contract.config import load_config
    if name.startswith("broad_"):
        broad = REPO.parent / "shared" / "data" / "broad"
        dirs = sorted(broad.glob(name[6:] + "_*")) if broad.is_dir() else []
        return (load_config(REPO / "fixtures" / "broad-rig.toml"), dirs[0]) if dirs else None
    return load_config(), REPO / "fixtures" / name


def decode_live(cfg, d: Path):
    """The live path: frame by frame (CanDecoder.feed_frame / feed), TCM2 line by line."""
    from drivers.can_decoder import CanDecoder
    from drivers.tcm2 import Tcm2Parser
    from tools.replay import merged_records
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out = []
    for t, fid, data, msg in merged_records(d / "can.log", d / "tcm2.log"):
        if fid is not None:
            out += can.feed_frame(t, fid, data)
        elif msg is not None:
            out += can.feed(msg)
        else:
            s = tcm.feed(t, data)
            if s is not None:
                out.append(s)
    out += can.flush()
    return out, can, tcm


def main() -> int:
    import logging
    logging.getLogger("drivers").setLevel(logging.ERROR)
    GOLDEN_DIR.mkdir(exist_ok=True)
    for name in sys.argv[1:] or DATASETS:
        ds = dataset(name)
        if ds is None:
            print(f"{name}: no data, skipped")
            continue
        out, can, tcm = decode_live(*ds)
        rec = record(out, can.counters, tcm.counters, can_state(can))
        text = json.dumps({k: v for k, v in rec.items() if k != "per_sample"}, indent=1)
        # the long digest string last
        text = text[:-2] + ',\n "per_sample": ' + json.dumps(rec["per_sample"]) + "\n}\n"
        (GOLDEN_DIR / f"decode_{name}.json").write_text(text)
        print(f"{name}: {rec['samples']} samples, sha256 {rec['sha256']}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
