"""The one machine probe, code-version probe and doc-section writer (diffusearch.provenance)."""

from __future__ import annotations

import re

from diffusearch.provenance import code_version, machine_line, write_section


def test_write_section_replaces_the_block_and_keeps_the_text_around_it(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("# Title\n\nbefore\n\n<!-- speed:begin -->\nold table\nold line\n"
                   "<!-- speed:end -->\n\nafter\n<!-- other:begin -->\nkept\n<!-- other:end -->\n")
    write_section(doc, "speed", "new table\n\n")
    assert doc.read_text() == ("# Title\n\nbefore\n\n<!-- speed:begin -->\nnew table\n"
                               "<!-- speed:end -->\n\nafter\n<!-- other:begin -->\nkept\n"
                               "<!-- other:end -->\n")
    write_section(doc, "speed", "newer")  # idempotent on its own output: one block, replaced
    text = doc.read_text()
    assert text.count("<!-- speed:begin -->") == 1 and "new table" not in text
    assert "newer" in text and text.startswith("# Title\n\nbefore\n") and "kept" in text


def test_write_section_appends_when_the_block_is_absent(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("# Title\n\ntext\n\n\n")
    write_section(doc, "speed", "table")
    assert doc.read_text() == "# Title\n\ntext\n\n<!-- speed:begin -->\ntable\n<!-- speed:end -->\n"


def test_write_section_does_not_take_another_sections_markers(tmp_path):
    doc = tmp_path / "doc.md"
    doc.write_text("<!-- speed_ab:begin -->\nab\n<!-- speed_ab:end -->\n")
    write_section(doc, "speed", "table")
    text = doc.read_text()
    assert "<!-- speed_ab:begin -->\nab\n<!-- speed_ab:end -->" in text
    assert text.endswith("<!-- speed:begin -->\ntable\n<!-- speed:end -->\n")


def test_write_section_creates_a_missing_file_and_folder(tmp_path):
    doc = tmp_path / "new" / "doc.md"
    write_section(str(doc), "speed", "table\n")  # a str path works too
    assert doc.read_text() == "<!-- speed:begin -->\ntable\n<!-- speed:end -->\n"


def test_machine_line_names_cpus_and_memory():
    line = machine_line()
    assert re.fullmatch(r"\d+ CPU \(.+\), \d+ GB, no GPU", line), line


def test_code_version_is_a_commit_or_unknown():
    v = code_version()
    assert isinstance(v, str) and v
    assert v == "unknown" or re.fullmatch(r"[0-9a-f]{4,40}(\+dirty)?", v), v


def test_write_section_start_markers_and_heading_on_append(tmp_path):
    """The one writer also serves ``<!-- name:start -->`` blocks; a heading goes before an
    appended block only."""
    doc = tmp_path / "d.md"
    doc.write_text("# T\n\n<!-- bench:start -->\nold\n<!-- bench:end -->\nafter\n")
    write_section(doc, "bench", "new", opening="start", heading="## never")
    assert doc.read_text() == "# T\n\n<!-- bench:start -->\nnew\n<!-- bench:end -->\nafter\n"
    write_section(doc, "loader", "x", opening="start", heading="## Loader timing")
    assert doc.read_text().endswith("## Loader timing\n\n<!-- loader:start -->\nx\n<!-- loader:end -->\n")
