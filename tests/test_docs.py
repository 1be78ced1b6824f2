"""The generated reference pages match the code's tables, and the tables cover the code."""

from __future__ import annotations

import dataclasses

from scripts import docs
from world.model.record import RunRecord, field_reference
from world.model.scenario import CONFIG_TABLES, KEY_DOCS, OTHER_KEY_DEFAULTS


def test_the_generated_reference_pages_are_up_to_date() -> None:
    assert docs.stale_pages() == [], "run python -m scripts.docs"


def test_every_scenario_key_has_a_line_and_every_line_a_key() -> None:
    fields = {f"{t}.{f.name}" for t, cls in CONFIG_TABLES.items() for f in dataclasses.fields(cls)}
    assert fields - KEY_DOCS.keys() == set(), "keys without a line in KEY_DOCS"
    assert KEY_DOCS.keys() - fields == OTHER_KEY_DEFAULTS.keys()


def test_the_record_reference_names_every_field_of_the_record_once() -> None:
    names = [name for name, _, _ in field_reference()]
    assert sorted(names) == sorted(f.name for f in dataclasses.fields(RunRecord))


def test_a_stale_page_is_named_and_the_check_exits_1(tmp_path, monkeypatch, capsys) -> None:
    page = tmp_path / "page.md"
    page.write_text(f"intro\n{docs.BEGIN}\nold table\n{docs.END}\nrest\n")
    monkeypatch.setattr(docs, "PAGES", {page: lambda: "new table"})
    monkeypatch.setattr(docs, "ROOT", tmp_path)
    assert docs.main(["--check"]) == 1
    assert "stale: page.md" in capsys.readouterr().out
    assert docs.main([]) == 0
    assert page.read_text() == f"intro\n{docs.BEGIN}\nnew table\n{docs.END}\nrest\n"
    assert docs.main(["--check"]) == 0


def test_every_command_of_the_readme_and_docs_parses() -> None:
    commands = docs.doc_commands()
    assert len(commands) > 30  # the extractor finds the docs' commands
    assert docs.parse_errors(commands) == []


def test_a_renamed_flag_in_the_docs_is_caught() -> None:
    command = docs.Command("README.md", "scripts.launch", ("--no-such-flag",))
    assert "unrecognized arguments: --no-such-flag" in docs.parse_errors([command])[0]


def test_the_short_commands_of_the_readme_and_running_docs_run() -> None:
    commands = docs.doc_commands()
    assert len(docs.short_runs(commands)) >= 5
    assert docs.run_errors(commands) == []
