"""tools/reproduce_paper.py: a --quick run draws every Fig. 3 panel and writes the tables."""

from __future__ import annotations

import importlib.util
import struct
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tools" / "reproduce_paper.py"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def load_script() -> ModuleType:
    """Import tools/reproduce_paper.py as a module (tools/ is not a package)."""
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look the module up by name
    spec.loader.exec_module(mod)
    return mod


def png_size(path: Path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk (fails if it is not a PNG)."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def test_quick_run_writes_pngs_and_tables(tmp_path: Path) -> None:
    mod = load_script()
    out = tmp_path / "fig3"
    rc = mod.main(["--quick", "--out", str(out)])
    assert rc == 0
    for name in ("fig3a.png", "fig3a-calibrated.png", "fig3b.png", "fig3c.png"):
        p = out / name
        assert p.is_file() and p.stat().st_size > 10_000, name
        w, h = png_size(p)
        assert w > 800 and h > 300, (name, w, h)
        assert p.stat().st_size < 300_000, name
    md = (out / "fig3.md").read_text(encoding="utf-8")
    for title in ("Fig. 3(a), literal", "Fig. 3(a), calibrated", "Fig. 3(b)", "Fig. 3(c)"):
        assert f"## {title}" in md
    heads = [ln for ln in md.splitlines() if ln.startswith("| ") and "sample drop rate" in ln]
    assert len(heads) == 4
    for col in ("round loss rate", "cycle time p50", "settling time", "overshoot",
                "RMS position", "P1 status", "predicted eps_c", "knee"):
        assert all(col in h for h in heads), col
    # three values per panel in --quick: 4 x (header + rule + 3 rows)
    rows = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len(rows) == 4 * 5
    assert md.count("**What the simulation shows**") == 4
    assert md.count("**Verdict**") == 4
    assert (out / "fig3.json").is_file()
