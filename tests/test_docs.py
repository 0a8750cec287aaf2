"""The documents a newcomer reads: the generated settings section, relative links, the README's length."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
README_MAX_LINES = 150
# [text](target) and ![alt](target); the target ends at whitespace or ')' (an optional "title" follows a space)
_LINK_RE = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_FENCE_RE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)
_CODE_RE = re.compile(r"`[^`\n]*`")


def _gen_module() -> Any:
    spec = importlib.util.spec_from_file_location("gen_operations_doc", ROOT / "tools" / "gen_operations_doc.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def relative_links(text: str) -> list[str]:
    """Link targets of a Markdown text that point into the repository (no URL scheme, no pure #anchor)."""
    text = _CODE_RE.sub("", _FENCE_RE.sub("", text))
    out = []
    for target in _LINK_RE.findall(text):
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0].split("?", 1)[0])
    return out


def test_operations_settings_section_is_generated() -> None:
    gen = _gen_module()
    assert gen.check(), "docs/operations.md is out of date: run .venv/bin/python tools/gen_operations_doc.py"
    assert gen.main(["--check"]) == 0


def test_operations_check_detects_drift(tmp_path: Path) -> None:
    gen = _gen_module()
    doc = tmp_path / "operations.md"
    current = (ROOT / "docs" / "operations.md").read_text(encoding="utf-8")
    doc.write_text(current.replace("`MMP_PORT`", "`MMP_PORTX`", 1), encoding="utf-8")
    assert not gen.check(doc)
    assert gen.main(["--check", "--path", str(doc)]) == 1
    assert gen.main(["--path", str(doc)]) == 0
    assert doc.read_text(encoding="utf-8") == current
    with pytest.raises(ValueError, match="markers"):
        gen.update("no markers here")


def test_every_setting_is_in_operations_doc() -> None:
    from service.settings import Settings

    text = (ROOT / "docs" / "operations.md").read_text(encoding="utf-8")
    for name in Settings.model_fields:
        assert f"| `MMP_{name.upper()}` |" in text, name


def test_metrics_table_matches_the_service() -> None:
    """Every family ``service.metrics.ServiceMetrics`` exports has a row in operations.md §Metrics, and no other."""
    from service.metrics import ServiceMetrics

    exported = set()
    for line in ServiceMetrics().render().splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split()
            exported.add(name + "_total" if kind == "counter" and not name.endswith("_total") else name)
    text = (ROOT / "docs" / "operations.md").read_text(encoding="utf-8")
    section = text.split("\n## Metrics\n", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"^\| `(mmp_\w+)` \|", section, re.M))
    assert exported, "no metrics rendered"
    assert documented == exported


@pytest.mark.parametrize("doc", [ROOT / "README.md", *DOCS], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(doc: Path) -> None:
    missing = [t for t in relative_links(doc.read_text(encoding="utf-8")) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(ROOT)}: links to missing files: {missing}"


def test_link_parser() -> None:
    text = ("[a](docs/x.md) ![b](img.png \"t\") [c](https://e.org/y) [d](#top) [e](f.md#sec) `[g](code.md)`\n"
            "```\n[h](fenced.md)\n```\n")
    assert relative_links(text) == ["docs/x.md", "img.png", "f.md"]


def test_readme_is_short() -> None:
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"
