"""The field tables of docs/zenoh.md, generated from gateway/contract/schema.py (the source).

    python -m tools.zenoh_doc            # print the generated section
    python -m tools.zenoh_doc --write    # replace it in docs/zenoh.md

Each kind's fields come from its dataclass (type from the JSON Schema of
:func:`gateway.contract.schema.json_schema`, description from the comment on the field's line);
a packed kind's byte layout from :meth:`gateway.contract.schema.Message.layout`.
"""
from __future__ import annotations

import dataclasses
import inspect
import re
import sys
from pathlib import Path

from gateway.contract.schema import KINDS, Message, json_schema

DOC = Path(__file__).resolve().parents[1] / "docs" / "zenoh.md"
BEGIN, END = "<!-- fields:begin (python -m tools.zenoh_doc --write) -->", "<!-- fields:end -->"


def _comments(cls: type) -> dict[str, str]:
    """Field descriptions from the comments in the class's source and its bases' (a kind that
    only renames another, DelayedVehicleState, keeps its base's)."""
    out: dict[str, str] = {}
    for base in reversed(cls.__mro__[:-1]):
        if dataclasses.is_dataclass(base) and base is not Message:
            out.update({k: v for k, v in _own_comments(base).items() if v or k not in out})
    return out


def _own_comments(cls: type) -> dict[str, str]:
    out, last = {}, None
    for line in inspect.getsource(cls).splitlines():
        m = re.match(r"\s+(\w+): [^=#]+(?:=[^#]*)?(?:#\s*(.*))?$", line)
        if m and m.group(1) not in ("KIND", "VERSION", "KEY", "SHAPES"):
            last = m.group(1)
            out[last] = (m.group(2) or "").strip()
        elif last and re.match(r"\s+#\s*(.*)", line) and out.get(last):
            out[last] += " " + line.strip().lstrip("#").strip()
    return out


def _type(s: dict) -> str:
    if "anyOf" in s:
        kinds = [_type(k) for k in s["anyOf"]]
        return " or ".join(k for k in kinds if k != "null") + (" or null" if "null" in kinds else "")
    t = s.get("type", "any")
    if t == "array":
        return f"array of {_type(s['items'])}"
    if t == "object":
        return f"object of {_type(s.get('additionalProperties', {}))}"
    return t


# Units from the SI naming convention of the schema (longest suffix first).
_UNITS = [("_rad_s2", "rad/s^2"), ("_rad_s", "rad/s"), ("_rad", "rad"), ("_m_s2", "m/s^2"), ("_m_s", "m/s"),
          ("_kg_m3", "kg/m^3"), ("_deg", "deg"), ("_ut", "uT"), ("_pct", "%"), ("_pa", "Pa"), ("_c", "degC"), ("_v", "V"),
          ("_n", "N"), ("_m", "m"), ("_s", "s"), ("_hz", "Hz")]


def unit(name: str) -> str:
    return next((u for suffix, u in _UNITS if name.endswith(suffix)), "")


def table(cls: type[Message]) -> str:
    schema = json_schema(cls)
    notes = _comments(cls)
    rows = [f"#### `{cls.KEY}`: {cls.__name__} v{cls.VERSION}", "",
            f"Encoding `{cls.encoding()}`. {(cls.__doc__ or '').strip().splitlines()[0]}", "",
            "| field | type | unit | required | meaning |", "|---|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        req = "yes" if f.name in schema["required"] else "no"
        note = notes.get(f.name, "").replace("|", "\\|")  # a bar would end the table cell
        rows.append(f"| `{f.name}` | {_type(schema['properties'][f.name])} | {unit(f.name)} | {req} | {note} |")
    if cls.PACKED:
        lay = cls.layout()
        rows += ["", f"On the bus packed, `{cls.packed_encoding()}` (gateway/contract/packed.py): "
                 f"{lay.fixed.size} bytes before the texts, little-endian.", "",
                 "| where | field | form |", "|---|---|---|"]
        rows += [f"| {where} | `{name}` | {form} |" for where, name, form in lay.rows()]
    return "\n".join(rows)


def section() -> str:
    import gateway.contract.service_kinds  # noqa: F401  (registers the services' kinds)
    return "\n\n".join(table(k) for k in KINDS.values())


def main(argv: list[str]) -> int:
    text = section()
    if "--write" not in argv:
        print(text)
        return 0
    doc = DOC.read_text()
    i, j = doc.index(BEGIN), doc.index(END)
    DOC.write_text(doc[:i + len(BEGIN)] + "\n\n" + text + "\n\n" + doc[j:])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
