"""docs/zenoh.md names every published kind's key and fields (its tables are generated from
gateway/contract/schema.py: ``python -m tools.zenoh_doc --write`` after changing a kind)."""
from __future__ import annotations

import dataclasses

from conftest import REPO
from gateway.contract.schema import KINDS
from tools import zenoh_doc


def test_zenoh_doc_covers_every_kind_and_field():
    zenoh_doc.section()  # imports the modules that register their own kinds
    doc = (REPO / "docs" / "zenoh.md").read_text()
    for kind in KINDS.values():
        assert f"`{kind.KEY}`" in doc and kind.encoding() in doc, f"{kind.__name__}: run python -m tools.zenoh_doc --write"
        for f in dataclasses.fields(kind):
            assert f"`{f.name}`" in doc, f"{kind.__name__}.{f.name}: run python -m tools.zenoh_doc --write"
    for key in ("sensors/motionpak", "sensors/depth", "sensors/tcm2", "sensors/thrust", "health/<driver>",
                "alive/<driver>", "cmd/depth/zero"):
        assert f"`{key}`" in doc
