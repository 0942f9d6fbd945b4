"""benchmarks/collect.py: generated sections are copied once, headings stay within level 6."""

import importlib.util
from pathlib import Path

_spec = importlib.util.spec_from_file_location(
    "collect", Path(__file__).resolve().parents[1] / "benchmarks" / "collect.py")
collect = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(collect)


def test_nested_sections_are_copied_once_and_headings_capped_at_level_6():
    text = ("intro\n<!-- outer:begin -->\n# Table\n<!-- inner:start -->\n| a |\n"
            "<!-- inner:end -->\n<!-- outer:end -->\n<!-- deep:begin -->\n##### Deep\n"
            "<!-- deep:end -->\n<!-- old -->\n## Old style\n<!-- /old -->\n")
    found = collect.sections(text)
    assert [n for n, _ in found] == ["outer", "deep", "old"]
    assert found[0][1].startswith("#### Table") and "| a |" in found[0][1]
    assert found[1][1] == "###### Deep"
    assert found[2][1] == "##### Old style"
