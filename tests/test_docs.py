"""The contract in docs/ and the README name every key, message field, command and option there is."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import msgspec
import pytest

from margsuit.server import cli
from margsuit.server.transport import messages

ROOT = Path(__file__).resolve().parent.parent


def text(name: str) -> str:
    return (ROOT / name).read_text()


def every_message_type() -> list[type[msgspec.Struct]]:
    kinds = [*messages.STREAMS.values(), *messages.CONTROL_STREAMS.values()]
    for kind in list(kinds):
        for field in msgspec.structs.fields(kind):
            for inner in re.findall(r"\b([A-Z]\w+)\b", str(field.type)):
                nested = getattr(messages, inner, None)
                if isinstance(nested, type) and issubclass(nested, msgspec.Struct) and nested not in kinds:
                    kinds.append(nested)
    return kinds


def test_docs_bus_names_every_key_and_every_field_of_every_message():
    bus = text("docs/bus.md")
    for stream in messages.STREAMS:
        assert f"margsuit/<suit>/{stream}" in bus, stream
    for name in messages.CONTROL_STREAMS:
        assert f"margsuit/@control/{name}" in bus, name
    for kind in every_message_type():
        assert f"`{kind.__name__}`" in bus, kind.__name__
        section = bus.split(f"`{kind.__name__}`", 1)[1]
        for field in msgspec.structs.fields(kind):
            assert f"`{field.name}`" in section, f"{kind.__name__}.{field.name}"


def command_parsers(monkeypatch) -> dict[str, argparse.ArgumentParser]:
    monkeypatch.setattr(sys, "argv", ["margsuit"])
    parser = cli.build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(subparsers.choices)


@pytest.mark.parametrize("document", ["docs/command-line.md", "README.md"])
def test_every_command_and_option_is_documented(monkeypatch, document):
    written = text(document)
    for name, parser in command_parsers(monkeypatch).items():
        assert f"margsuit {name}" in written, f"{document}: command {name}"
        for action in parser._actions:
            options = [o for o in action.option_strings if o not in ("-h", "--help")]
            # documented under one of its names (-o or --output), as a whole word
            if options:
                assert any(re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", written) for o in options), f"{document}: {name} {options}"
